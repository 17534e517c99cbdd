"""Photos taken through a distorting or fisheye lens get the pose of the pinhole photo of the same view."""

import json

import numpy as np
import torch

import ulfloc_ns
from ulfloc_ns.common.cameras import Camera
from ulfloc_ns.common.geometry import pose_error

from ..lenses import through_lens
from .test_end_to_end import SCENE_SIZE


def test_fisheye_and_distorted_photos_get_the_pinhole_photos_pose(localized, synthetic_scene):
    """Each lens sees more than the map's pinhole views (rendered from the scene's Gaussians at twice their
    width and height); the undistorted photo's pose is within twice the pinhole photo's error."""
    config, lm, run, _, command = localized
    loc = ulfloc_ns.Localizer.from_run(config, landmarks=lm, settings=command.settings, device="cpu")
    results = {r["name"]: r for r in json.loads((run / "results.json").read_text())}
    names = [n for n, r in results.items() if r["success"]]
    W, H = synthetic_scene.width, synthetic_scene.height
    K_wide = synthetic_scene.K.clone()
    K_wide[:2, 2] += torch.tensor([W / 2, H / 2])
    lenses = (Camera("OPENCV_FISHEYE", W, H, [130.0, 130.0, 79.0, 60.5, 0.05, 0.01, 0.0, 0.0]),
              Camera("OPENCV", W, H, [130.0, 130.0, 81.0, 59.5, -0.1, 0.01, 0.001, -0.001]))
    for camera, name in zip(lenses, names):
        gt = np.array(results[name]["gt_w2c"])
        with torch.no_grad():
            out, _, _ = synthetic_scene.gaussians.render(torch.from_numpy(gt).float()[None], K_wide[None], 2 * W, 2 * H)
        wide = (out[0, ..., :3].clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        K, dist = camera.calibration()
        photo = through_lens(wide, K_wide.double().numpy(), K, dist, (W, H))
        result = loc.localize(photo, camera, name=f"{name} {camera.model}")
        assert result.success, result.failure
        t, r = pose_error(result.pose_w2c, gt)
        t_pin, r_pin = pose_error(np.array(results[name]["pose_w2c"]), gt)
        assert t < max(2 * t_pin, 0.005 * SCENE_SIZE) and r < max(2 * r_pin, 0.5), (camera.model, t, r, t_pin, r_pin)
