"""The `ulfloc` method for `ns-train`: vanilla 3DGS (splatfacto's machinery) tuned for localization.

Built from scratch rather than copied from `nerfstudio.configs.method_configs` (importing that module
from an entry point is a circular import). The optimiser values are splatfacto's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Type

from nerfstudio.configs.base_config import ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from .common.errors import UserError
from .datamanager import UlflocDatamanagerConfig
from .dataparsers.base import UlflocDataParserConfig
from .dataparsers.posed_colmap import PosedColmapDataParserConfig
from .model import UlflocModelConfig
from .trainer import UlflocTrainer


@dataclass
class UlflocTrainerConfig(TrainerConfig):
    """nerfstudio's trainer config for `UlflocTrainer`; refuses other projects' dataparsers when `ns-train`
    builds it: they name no images and keep no dataset frame, so no pose could be localized or scored in
    the map."""

    _target: Type = field(default_factory=lambda: UlflocTrainer)

    def __post_init__(self) -> None:
        parser = self.pipeline.datamanager.dataparser
        if not isinstance(parser, UlflocDataParserConfig):
            from nerfstudio.configs.dataparser_configs import all_dataparsers

            name = next((k for k, v in all_dataparsers.items() if type(v) is type(parser)), type(parser).__name__)
            raise UserError(f"{name}: ulfloc maps need image names and the dataset's own frame, which this parser "
                            "does not keep; use posed-colmap-data (COLMAP models, ns-process-data's colmap/sparse/0), "
                            "sevenscenes-data, twelvescenes-data or cambridge-data")


@dataclass
class FusedAdamOptimizerConfig(AdamOptimizerConfig):
    """splatfacto's Adam through torch's fused kernel: one kernel per parameter group instead of a dozen
    elementwise passes (on a 2-core CPU, the six groups of 57k Gaussians: 21 -> 2.6 ms per step)."""

    fused: bool = True


def _adam(lr: float) -> dict:
    return {"optimizer": FusedAdamOptimizerConfig(lr=lr, eps=1e-15), "scheduler": None}


def ulfloc_trainer_config() -> UlflocTrainerConfig:
    """30k iterations of 3DGS; the camera optimizer stays off because dataset poses are our frame."""
    return UlflocTrainerConfig(
        method_name="ulfloc",
        steps_per_eval_image=100,
        steps_per_eval_batch=0,
        steps_per_save=2000,
        steps_per_eval_all_images=1000,
        max_num_iterations=30000,
        mixed_precision=False,
        pipeline=VanillaPipelineConfig(
            datamanager=UlflocDatamanagerConfig(
                dataparser=PosedColmapDataParserConfig(), cache_images_type="uint8"
            ),
            model=UlflocModelConfig(),
        ),
        optimizers={
            "means": {
                "optimizer": FusedAdamOptimizerConfig(lr=1.6e-4, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=1.6e-6, max_steps=30000),
            },
            "features_dc": _adam(0.0025),
            "features_rest": _adam(0.0025 / 20),
            "opacities": _adam(0.05),
            "scales": _adam(0.005),
            "quats": _adam(0.001),
            "camera_opt": {
                "optimizer": AdamOptimizerConfig(lr=1e-4, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=5e-7, max_steps=30000, warmup_steps=1000),
            },
        },
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
    )


ulfloc = MethodSpecification(
    config=ulfloc_trainer_config(),
    description="ULF-Loc map: 3DGS for camera relocalization (splatfacto, CPU-capable, offline).",
)
