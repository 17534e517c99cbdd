"""Programmatic training of an `ulfloc` map (tests, the demo, benchmarks); `ns-train ulfloc` is the CLI."""

from __future__ import annotations

import copy
import random
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from nerfstudio.engine.trainer import Trainer, TrainerConfig

from .dataparsers.base import UlflocDataParserConfig
from .method_configs import ulfloc_trainer_config


def make_config(
    dataparser: UlflocDataParserConfig,
    output_dir: Path,
    max_steps: int = 30000,
    device: Optional[str] = None,
    experiment_name: str = "ulfloc",
    base: Optional[TrainerConfig] = None,
) -> TrainerConfig:
    """The `ulfloc` config for a headless run. On the CPU it trains at full resolution from the start
    (the small images CPU runs use need no coarse-to-fine schedule), without absgrad (CUDA-only), and,
    since CPU runs are short, with the means' learning rate of the first `max_steps` of the 30k
    schedule instead of one that decays 100x over the short run: on the demo's 400-step map the
    Gaussians then move to where the views agree (the photometric optimum from the true pose went from
    0.25 to 0.12 deg, refined poses from 0.33 to 0.24 deg). `base` replaces the ulfloc method's config
    (benchmarks train stock splatfacto the same way)."""
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    cfg = copy.deepcopy(base) if base is not None else ulfloc_trainer_config()
    cfg.experiment_name = experiment_name
    cfg.output_dir = Path(output_dir)
    cfg.max_num_iterations = max_steps
    cfg.steps_per_save = max_steps
    cfg.steps_per_eval_image = cfg.steps_per_eval_all_images = cfg.steps_per_eval_batch = max_steps + 1
    cfg.vis = "tensorboard"
    cfg.viewer.quit_on_train_completion = True
    cfg.machine.device_type = "cuda" if device.startswith("cuda") else "cpu"
    cfg.pipeline.datamanager.dataparser = dataparser
    cfg.pipeline.datamanager.data = dataparser.data
    model = cfg.pipeline.model
    for opt in ("means", "camera_opt"):
        cfg.optimizers[opt]["scheduler"].max_steps = max_steps
    if cfg.machine.device_type == "cpu":
        model.use_absgrad = False
        model.num_downscales = 0
        means = cfg.optimizers["means"]
        full = 30000  # splatfacto's schedule: exponential decay by lr_final / lr over 30k steps
        means["scheduler"].lr_final = means["optimizer"].lr * (means["scheduler"].lr_final / means["optimizer"].lr) ** (
            min(max_steps, full) / full)
    return cfg


def _reset_event_writers() -> None:
    """Closes and forgets the earlier runs' writers. nerfstudio keeps them in a module-global list that
    every Trainer appends to, so in one process (tests, the benchmark's train-speed stage) each later
    run also wrote every earlier run's tensorboard file and printed its progress table again (on the
    H100, the profiles of the second, fourth and sixth run wrote 2,760, 5,518 and 8,339 records)."""
    from nerfstudio.utils import writer

    for w in writer.EVENT_WRITERS:
        if isinstance(w, writer.TensorboardWriter):
            w.tb_writer.close()
    writer.EVENT_WRITERS.clear()


def setup_trainer(config: TrainerConfig) -> Trainer:
    """Writes config.yml and returns a ready Trainer (call `.train()`); the run lives in
    `config.get_base_dir()`. Seeds Python, NumPy and torch with `config.machine.seed` first, as
    `ns-train` does: the datamanager draws training views with `random`, so an unseeded run differs
    from the last."""
    # nerfstudio.scripts.train._set_random_seed does the same, but importing that module builds every
    # nerfstudio method config (3.7 s here) for three lines.
    random.seed(config.machine.seed)
    np.random.seed(config.machine.seed)
    torch.manual_seed(config.machine.seed)
    config.set_timestamp()
    config.save_config()
    _reset_event_writers()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    return trainer


def train(config: TrainerConfig) -> Path:
    """Trains and returns the run's config.yml."""
    setup_trainer(config).train()
    return config.get_base_dir() / "config.yml"
