"""Load a trained `ulfloc` run from its config.yml, independent of the working directory.

nerfstudio's `eval_setup` resolves the checkpoint folder against the working directory and builds the
whole pipeline, whose datamanager parses the dataset. This loader finds `nerfstudio_models/` beside
config.yml and loads the Gaussians alone (`GaussianMap`); the dataset is read only when a split is
asked for, so a run folder can be moved to another machine and localize photos there. config.yml is
read without importing nerfstudio's trainer, pipeline and model modules (torchvision, torch's
compiler: most of ns-localize's start-up): only our dataparser configs and paths become objects, the
rest `ConfigNode`s of their fields. Every problem with the run's files is a `UserError` naming the file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, Literal, Optional, Tuple, Union

import numpy as np
import torch
import yaml
from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataparserOutputs

from .common.errors import UserError
from .common.geometry import SimilarityTransform
from .dataparsers.base import UlflocDataParserConfig
from .landmarks.io import Landmarks
from .render.gaussians import PARAMS, GaussianMap, eval_background

if TYPE_CHECKING:
    from nerfstudio.pipelines.base_pipeline import VanillaPipeline

    from .model import UlflocModel


class ConfigNode:
    """A config.yml object of a class that was not imported: its class name (`_class`) and fields."""

    def __init__(self, cls: str, fields: Dict[str, Any]):
        self._class = cls
        self.__dict__.update(fields)

    def __repr__(self) -> str:
        return f"ConfigNode({self._class})"


_BUILT = ("pathlib.", "ulfloc_ns.dataparsers.")
"""Modules whose classes config.yml's objects are built as (cheap to import, and used)."""


class _RunConfigLoader(yaml.Loader):
    """yaml's full loader, except that objects, names and applied calls of modules outside `_BUILT`
    are not imported."""


def _object(loader: _RunConfigLoader, suffix: str, node: yaml.Node):
    if suffix.startswith(_BUILT):
        return loader.construct_python_object(suffix, node)
    return ConfigNode(suffix, loader.construct_mapping(node, deep=True) if isinstance(node, yaml.MappingNode) else {})


def _apply(loader: _RunConfigLoader, suffix: str, node: yaml.Node):
    if suffix.startswith(_BUILT):
        return loader.construct_python_object_apply(suffix, node)
    return ConfigNode(suffix, {})  # nerfstudio's enums (the writer's event names): never read here


def _name(loader: _RunConfigLoader, suffix: str, node: yaml.Node):
    return loader.construct_python_name(suffix, node) if suffix.startswith(_BUILT) else suffix


_RunConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/object:", _object)
_RunConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/object/apply:", _apply)
_RunConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/name:", _name)


@dataclass
class TrainedMap:
    """A trained run: its model (on its device), the dataset -> model frame, and the dataset's splits,
    parsed only when asked for. Localizing photos of one's own needs the run folder alone (config.yml,
    the checkpoint, dataparser_transforms.json, landmarks.pt); landmarks, the query split and
    evaluation read the dataset."""

    config: Any
    """nerfstudio's TrainerConfig in a training process; read from config.yml, `ConfigNode`s of its fields."""
    model: Union["UlflocModel", GaussianMap]
    step: int
    checkpoint: Optional[Path]
    frame: Optional[SimilarityTransform]
    """The dataset -> model transform of this run's dataparser normalisation."""
    frame_file: Optional[Path] = None
    """dataparser_transforms.json, which the dataset's normalisation is checked against when it is read."""
    _outputs: Dict[str, DataparserOutputs] = field(default_factory=dict)
    _dataparser: Optional[DataParser] = None

    @classmethod
    def from_pipeline(cls, config: Any, pipeline: "VanillaPipeline", step: int = 0,
                      checkpoint: Optional[Path] = None) -> "TrainedMap":
        """A map still in a training process's memory."""
        outputs = pipeline.datamanager.train_dataparser_outputs
        frame = SimilarityTransform(outputs.dataparser_transform, outputs.dataparser_scale)
        return cls(config, pipeline.model, step, checkpoint, frame, None, {"train": outputs},
                   pipeline.datamanager.dataparser)

    @property
    def train_outputs(self) -> DataparserOutputs:
        return self.split_outputs("train")

    def split_outputs(self, split: Literal["train", "test"]) -> DataparserOutputs:
        """A split of the dataset the map was trained on (parsed once; refused if its frame changed)."""
        if split not in self._outputs:
            if self._dataparser is None:
                self._dataparser = self.config.pipeline.datamanager.dataparser.setup()
            outputs = self._dataparser.get_dataparser_outputs(split=split)
            if self.frame_file is not None:
                _check_frame(self.frame_file, outputs)
            self._outputs[split] = outputs
        return self._outputs[split]


def read_config(config_path: Path, data: Optional[Path] = None) -> ConfigNode:
    """A run's config.yml (with the dataset folder moved to `data`, if given), as `ConfigNode`s around
    its dataparser's config."""
    config_path = Path(config_path)
    if not config_path.is_file():
        what = "a folder, not a run's config.yml" if config_path.is_dir() else "no such config file"
        raise UserError(f"{config_path}: {what} (ns-train writes it into the run folder)")
    try:
        config = yaml.load(config_path.read_text(), Loader=_RunConfigLoader)
    except (yaml.YAMLError, UnicodeDecodeError, AttributeError, ImportError, TypeError) as e:
        raise UserError(f"{config_path}: not a nerfstudio config ({type(e).__name__}: {e})") from None
    try:
        datamanager, model = config.pipeline.datamanager, config.pipeline.model
        parser = datamanager.dataparser
    except AttributeError:
        raise UserError(f"{config_path}: not a nerfstudio run config") from None
    if not isinstance(parser, UlflocDataParserConfig):
        name = parser._class.rsplit(".", 1)[-1] if isinstance(parser, ConfigNode) else type(parser).__name__
        raise UserError(f"{config_path}: trained with {name}, which keeps neither image names nor the dataset's "
                        "frame; train again with one of ulfloc's dataparsers")
    if not isinstance(model, ConfigNode):
        raise UserError(f"{config_path}: not a nerfstudio run config (no model config)")
    if data is not None:
        datamanager.data = data
        parser.data = data
    return config


def load_dataparser(config_path: Path, data: Optional[Path] = None):
    """The run's dataparser, ready for `get_dataparser_outputs` (no checkpoint, no model)."""
    config = read_config(config_path, data)
    return config.pipeline.datamanager.dataparser.setup()


def _check_frame(path: Path, outputs: DataparserOutputs) -> None:
    """The dataparser's normalisation must be the one the map was trained in (dataparser_transforms.json):
    otherwise the training data changed and every pose would come out in the wrong frame."""
    T, s = _read_frame(path)
    if not (np.allclose(T.numpy(), outputs.dataparser_transform.numpy(), atol=1e-5)
            and abs(s - outputs.dataparser_scale) <= 1e-6 * s):
        raise UserError(f"{path}: the dataset's training poses are not the ones this map was trained on (their "
                        "normalisation differs); pass --data with the original dataset, or train again")


def _read_frame(path: Path) -> Tuple[torch.Tensor, float]:
    """(transform [3,4], scale) of a run's dataparser_transforms.json."""
    try:
        saved = json.loads(path.read_text())
        T = torch.tensor(saved["transform"], dtype=torch.float32)
        if T.shape != (3, 4):
            raise ValueError(f"transform of shape {tuple(T.shape)}")
        return T, float(saved["scale"])
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as e:
        raise UserError(f"{path}: not a dataparser transform file ({type(e).__name__}: {e})") from None


def _model_state(state: dict) -> dict:
    """The model's entries of a pipeline state dict (nerfstudio's `_model.` prefix, DDP's `module.`)."""
    model = {k[len("_model."):]: v for k, v in state.items() if k.startswith("_model.")}
    if model and all(k.startswith("module.") for k in model):
        model = {k[len("module."):]: v for k, v in model.items()}
    return model


def load_map(config_path: Path, device: Optional[str] = None, data: Optional[Path] = None) -> TrainedMap:
    """The model of a finished run with its newest checkpoint, built without reading the dataset.

    Args:
        config_path: the run's config.yml.
        device: torch device (default: cuda when available).
        data: dataset folder, when it moved since training (read only when a split is asked for).
    """
    config_path = Path(config_path)
    config = read_config(config_path, data)
    ckpts = sorted((config_path.parent / "nerfstudio_models").glob("step-*.ckpt"))
    if not ckpts:
        raise UserError(f"{config_path.parent / 'nerfstudio_models'}: no checkpoint (step-*.ckpt)")
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        state = torch.load(ckpts[-1], map_location="cpu", weights_only=False)
        weights, step = _model_state(state["pipeline"]), int(state["step"])
        if "gauss_params.means" not in weights:
            raise KeyError("no Gaussians")
    except Exception as e:  # a truncated or foreign file: torch and pickle raise many types
        raise UserError(f"{ckpts[-1]}: cannot read the checkpoint ({type(e).__name__}: {e})") from None
    model = config.pipeline.model
    try:
        params = {k: weights[f"gauss_params.{k}"].float() for k in PARAMS}
        gaussians = GaussianMap(params, getattr(model, "rasterize_mode", "classic"), getattr(model, "rasterizer", "auto"),
                                eval_background(getattr(model, "background_color", "random")))
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        raise UserError(f"{ckpts[-1]}: the checkpoint does not fit the run's model ({type(e).__name__}: {e})") from None
    gaussians = gaussians.to(device).eval()
    frame_file = config_path.parent / "dataparser_transforms.json"
    if frame_file.is_file():
        return TrainedMap(config, gaussians, step, ckpts[-1], SimilarityTransform(*_read_frame(frame_file)), frame_file)
    tm = TrainedMap(config, gaussians, step, ckpts[-1], None)  # no transform file in the run: the dataset says
    outputs = tm.train_outputs
    tm.frame = SimilarityTransform(outputs.dataparser_transform, outputs.dataparser_scale)
    return tm


def load_landmarks(path: Path, tm: TrainedMap) -> Landmarks:
    """A landmark file, refused unless it was built from this map in this frame."""
    lm = Landmarks.load(path)
    lm.check_map(tm.frame.points_to_dataset(tm.model.means.detach().double().cpu()), path)
    return lm
