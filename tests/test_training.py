"""Training `ulfloc` on the CPU through nerfstudio's real Trainer, and reloading the run."""

import json

import numpy as np
import torch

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
    trainer, config_path, _ = trained
    loaded = load_map(config_path, device="cpu")
    test = loaded.split_outputs("test")
    trainer.pipeline.eval()
    with torch.no_grad():
        a = trainer.pipeline.model.get_outputs_for_camera(test.cameras[:1])["rgb"]
        b = loaded.model.get_outputs_for_camera(test.cameras[:1])["rgb"]
    trainer.pipeline.train()
    assert loaded.model.num_points == trainer.pipeline.model.num_points
    assert torch.allclose(a, b, atol=1e-5)
    assert np.isclose(float(loaded.model.means.sum()), float(trainer.pipeline.model.means.sum()))


def test_ns_train_can_build_landmarks_after_training(synthetic_root, tmp_path):
    from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
    from ulfloc_ns.landmarks.io import Landmarks
    from ulfloc_ns.training import make_config, train

    cfg = make_config(PosedColmapDataParserConfig(data=synthetic_root), tmp_path, max_steps=5, device="cpu")
    cfg.pipeline.model.build_landmarks = True
    config_path = train(cfg)
    lm = Landmarks.load(config_path.parent / "landmarks.pt")
    assert len(lm) > 100 and lm.info["features"] == "xfeat" and lm.info["step"] == 4
