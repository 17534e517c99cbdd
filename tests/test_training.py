"""Training `ulfloc` on the CPU through nerfstudio's real Trainer, and reloading the run."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from ulfloc_ns.common.geometry import opengl_c2w_to_viewmat
from ulfloc_ns.evaluation.render_metrics import split_psnr
from ulfloc_ns.loading import TrainedMap, load_map


def test_training_improves_and_writes_run(trained):
    trainer, config_path, psnr_before = trained
    run = config_path.parent
    assert config_path.is_file()
    assert (run / "dataparser_transforms.json").is_file()
    assert json.loads((run / "dataparser_transforms.json").read_text())["scale"] > 0
    assert list((run / "nerfstudio_models").glob("step-*.ckpt"))
    psnr_after = split_psnr(TrainedMap.from_pipeline(trainer.config, trainer.pipeline), "test")
    assert torch.isfinite(trainer.pipeline.model.means).all()
    # Measured 15.8 -> 22.9 dB: 500 steps of 30,000 Gaussians do not reach the scene's 4.5-cm disc
    # pattern and 3-cm dots, but they do fit its colours and walls.
    assert psnr_after > psnr_before + 5.0, (psnr_before, psnr_after)
    assert psnr_after > 21.0, psnr_after


def test_reloaded_map_renders_like_the_trained_one(trained):
    """load_map's GaussianMap (no nerfstudio model) renders as the trained UlflocModel does, on its eval
    background, and without importing splatfacto or nerfstudio's trainer."""
    trainer, config_path, _ = trained
    loaded = load_map(config_path, device="cpu")
    test = loaded.split_outputs("test")
    trainer.pipeline.eval()
    with torch.no_grad():
        a = trainer.pipeline.model.get_outputs_for_camera(test.cameras[:1])
    trainer.pipeline.train()
    view = opengl_c2w_to_viewmat(test.cameras[:1].camera_to_worlds)
    render, alpha, _ = loaded.model.render(view, test.cameras[:1].get_intrinsics_matrices(), a["rgb"].shape[1], a["rgb"].shape[0])
    b = (render[0, ..., :3] + (1 - alpha[0]) * loaded.model.background_color).clamp(0, 1)
    assert loaded.model.num_points == trainer.pipeline.model.num_points
    assert torch.allclose(a["rgb"], b, atol=1e-5) and torch.allclose(a["depth"][alpha[0] > 0], render[0, ..., 3:][alpha[0] > 0], atol=1e-5)
    assert np.isclose(float(loaded.model.means.sum()), float(trainer.pipeline.model.means.sum()))
    code = f"import sys; from ulfloc_ns.loading import load_map; load_map({str(config_path)!r}, 'cpu'); " \
           "print([m for m in ('nerfstudio.models.splatfacto', 'nerfstudio.engine.trainer', 'torchvision') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def test_ns_train_can_build_landmarks_after_training(synthetic_root, tmp_path):
    from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
    from ulfloc_ns.landmarks.io import Landmarks
    from ulfloc_ns.training import make_config, train

    cfg = make_config(PosedColmapDataParserConfig(data=synthetic_root), tmp_path, max_steps=5, device="cpu")
    cfg.pipeline.model.build_landmarks = True
    config_path = train(cfg)
    lm = Landmarks.load(config_path.parent / "landmarks.pt")
    assert len(lm) > 100 and lm.info["features"] == "xfeat" and lm.info["step"] == 4


def test_runs_in_one_process_write_only_their_own_logs(synthetic_root, tmp_path):
    from nerfstudio.utils import writer

    from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
    from ulfloc_ns.training import make_config, setup_trainer

    def run(name: str) -> Path:
        cfg = make_config(PosedColmapDataParserConfig(data=synthetic_root), tmp_path / name, max_steps=3, device="cpu")
        setup_trainer(cfg).train()
        return next(cfg.get_base_dir().rglob("events.out.tfevents*"))

    first = run("a")
    size = first.stat().st_size
    run("b")
    # nerfstudio's writers are module globals: without the reset, the second run's events went to both files.
    assert first.stat().st_size == size
    assert sum(isinstance(w, writer.TensorboardWriter) for w in writer.EVENT_WRITERS) == 1
