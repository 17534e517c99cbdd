"""Load a trained `ulfloc` run from its config.yml, independent of the working directory.

nerfstudio's `eval_setup` resolves the checkpoint folder against the working directory and, on
torch >= 2.6, cannot unpickle its own checkpoints (numpy scalars in scheduler state). This loader
finds `nerfstudio_models/` beside config.yml and loads with `weights_only=False` (our own files).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import torch
import yaml
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipeline

from .dataparsers.base import DatasetError
from .model import UlflocModel
from .render.geometry import SimilarityTransform


@dataclass
class TrainedMap:
    config: TrainerConfig
    pipeline: VanillaPipeline
    step: int
    checkpoint: Path

    @property
    def model(self) -> UlflocModel:
        return self.pipeline.model  # type: ignore[return-value]

    @property
    def train_outputs(self) -> DataparserOutputs:
        return self.pipeline.datamanager.train_dataparser_outputs

    @property
    def frame(self) -> SimilarityTransform:
        """The dataset -> model transform of this run's dataparser normalisation."""
        return SimilarityTransform(self.train_outputs.dataparser_transform, self.train_outputs.dataparser_scale)

    def split_outputs(self, split: Literal["train", "test"]) -> DataparserOutputs:
        if split == "train":
            return self.train_outputs
        return self.pipeline.datamanager.dataparser.get_dataparser_outputs(split="test")


def load_map(
    config_path: Path, device: Optional[str] = None, data: Optional[Path] = None
) -> TrainedMap:
    """Builds the pipeline of a finished run and loads its newest checkpoint.

    Args:
        config_path: the run's config.yml.
        device: torch device (default: cuda when available).
        data: dataset folder, when it moved since training.
    """
    config_path = Path(config_path)
    if not config_path.is_file():
        raise DatasetError(f"{config_path}: no such config file")
    config: TrainerConfig = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    if data is not None:
        config.pipeline.datamanager.data = data
        config.pipeline.datamanager.dataparser.data = data
    ckpts = sorted((config_path.parent / "nerfstudio_models").glob("step-*.ckpt"))
    if not ckpts:
        raise DatasetError(f"{config_path.parent / 'nerfstudio_models'}: no checkpoint")
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    config.load_dir = ckpts[-1].parent
    pipeline = config.pipeline.setup(device=device, test_mode="inference")
    state = torch.load(ckpts[-1], map_location="cpu", weights_only=False)
    pipeline.load_pipeline(state["pipeline"], state["step"])
    pipeline.eval()
    return TrainedMap(config, pipeline, int(state["step"]), ckpts[-1])
