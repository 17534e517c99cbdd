"""Load a trained `ulfloc` run from its config.yml, independent of the working directory.

nerfstudio's `eval_setup` resolves the checkpoint folder against the working directory and, on
torch >= 2.6, cannot unpickle its own checkpoints (numpy scalars in scheduler state). This loader
finds `nerfstudio_models/` beside config.yml and loads with `weights_only=False` (our own files).
Every problem with the run's files is a `UserError` naming the file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import torch
import yaml
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipeline

from .common.errors import UserError
from .common.geometry import SimilarityTransform
from .model import UlflocModel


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


def read_config(config_path: Path, data: Optional[Path] = None) -> TrainerConfig:
    """A run's config.yml (with the dataset folder moved to `data`, if given)."""
    config_path = Path(config_path)
    if not config_path.is_file():
        what = "a folder, not a run's config.yml" if config_path.is_dir() else "no such config file"
        raise UserError(f"{config_path}: {what} (ns-train writes it into the run folder)")
    try:
        config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    except (yaml.YAMLError, UnicodeDecodeError, AttributeError, ImportError, TypeError) as e:
        raise UserError(f"{config_path}: not a nerfstudio config ({type(e).__name__}: {e})") from None
    if not isinstance(config, TrainerConfig):
        raise UserError(f"{config_path}: not a nerfstudio run config")
    if data is not None:
        config.pipeline.datamanager.data = data
        config.pipeline.datamanager.dataparser.data = data
    return config


def load_dataparser(config_path: Path, data: Optional[Path] = None):
    """The run's dataparser, ready for `get_dataparser_outputs` (no checkpoint, no model)."""
    config = read_config(config_path, data)
    return config.pipeline.datamanager.dataparser.setup()


def _check_frame(path: Path, outputs: DataparserOutputs) -> None:
    """The dataparser's normalisation must be the one the map was trained in (dataparser_transforms.json):
    otherwise the training data changed and every pose would come out in the wrong frame."""
    if not path.is_file():
        return
    saved = json.loads(path.read_text())
    T, s = np.array(saved["transform"]), float(saved["scale"])
    if not (np.allclose(T, outputs.dataparser_transform.numpy(), atol=1e-5) and abs(s - outputs.dataparser_scale) <= 1e-6 * s):
        raise UserError(f"{path}: the dataset's training poses are not the ones this map was trained on (their "
                        "normalisation differs); pass --data with the original dataset, or train again")


def load_map(config_path: Path, device: Optional[str] = None, data: Optional[Path] = None) -> TrainedMap:
    """Builds the pipeline of a finished run and loads its newest checkpoint.

    Args:
        config_path: the run's config.yml.
        device: torch device (default: cuda when available).
        data: dataset folder, when it moved since training.
    """
    config_path = Path(config_path)
    config = read_config(config_path, data)
    ckpts = sorted((config_path.parent / "nerfstudio_models").glob("step-*.ckpt"))
    if not ckpts:
        raise UserError(f"{config_path.parent / 'nerfstudio_models'}: no checkpoint (step-*.ckpt)")
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    config.load_dir = ckpts[-1].parent
    pipeline = config.pipeline.setup(device=device, test_mode="inference")
    _check_frame(config_path.parent / "dataparser_transforms.json", pipeline.datamanager.train_dataparser_outputs)
    try:
        state = torch.load(ckpts[-1], map_location="cpu", weights_only=False)
        pipeline.load_pipeline(state["pipeline"], state["step"])
    except Exception as e:  # a truncated or foreign file: torch and pickle raise many types
        raise UserError(f"{ckpts[-1]}: cannot read the checkpoint ({type(e).__name__}: {e})") from None
    pipeline.eval()
    return TrainedMap(config, pipeline, int(state["step"]), ckpts[-1])
