"""CPU test harness: no torch.compile, our torch rasterizer, and a loud failure if gsplat's CUDA backend
is ever reached (this machine has an nvcc, so a stray call would start a JIT build)."""

import os
import sys
import types

os.environ.setdefault("TORCHDYNAMO_DISABLE", "1")
os.environ["ULFLOC_RASTERIZER"] = "torch"


class _NoCudaBackend(types.ModuleType):
    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        raise RuntimeError(f"gsplat's CUDA backend was reached on a CPU test (gsplat.cuda._backend.{name})")


sys.modules["gsplat.cuda._backend"] = _NoCudaBackend("gsplat.cuda._backend")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from ulfloc_ns.synthetic import SyntheticConfig, generate, write_scene  # noqa: E402


@pytest.fixture(scope="session")
def synthetic_cfg() -> SyntheticConfig:
    return SyntheticConfig()


@pytest.fixture(scope="session")
def synthetic_scene(synthetic_cfg):
    return generate(synthetic_cfg)


@pytest.fixture(scope="session")
def synthetic_root(synthetic_scene, synthetic_cfg, tmp_path_factory) -> Path:
    return write_scene(synthetic_scene, tmp_path_factory.mktemp("synthetic"), synthetic_cfg)


@pytest.fixture(scope="session")
def trained(synthetic_root, tmp_path_factory):
    """A short CPU training run on the synthetic scene: (trainer, config.yml path, test PSNR before)."""
    from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
    from ulfloc_ns.training import make_config, setup_trainer
    from ulfloc_ns.evaluation.render_metrics import split_psnr
    from ulfloc_ns.loading import TrainedMap

    out = tmp_path_factory.mktemp("runs")
    cfg = make_config(PosedColmapDataParserConfig(data=synthetic_root, cache_dir=out / "cache"), out, max_steps=500, device="cpu")
    trainer = setup_trainer(cfg)
    before = split_psnr(TrainedMap.from_pipeline(cfg, trainer.pipeline), "test")
    trainer.train()
    return trainer, cfg.get_base_dir() / "config.yml", before


REFINE_LONG_EDGE = 320  # the 160x120 queries are refined at twice their size (640 costs minutes on the CPU)


@pytest.fixture(scope="session")
def localized(trained, tmp_path_factory):
    """Landmarks of the trained map and a localization run of its query split (with pictures):
    (config.yml, landmark file, run folder, summary, the Localize command)."""
    from ulfloc_ns.scripts.localize import BuildLandmarks, Localize

    _, config_path, _ = trained
    out = tmp_path_factory.mktemp("loc")
    lm = BuildLandmarks(config_path, output=out / "landmarks.pt", device="cpu").main()
    loc = Localize(config_path, out / "run", landmarks=lm, device="cpu", pictures=True)
    loc.settings.refine.long_edge = REFINE_LONG_EDGE
    loc.settings.mutual = True
    loc.settings.min_inliers = 10
    return config_path, lm, out / "run", loc.main(), loc
