"""Photos taken with the camera on its side or upside down: XFeat is not rotation invariant, so the
localizer tries the photo turned by 90, 180 and 270 degrees where it gets no pose as it is."""

import json
from dataclasses import replace

import numpy as np

import ulfloc_ns
from ulfloc_ns.common.cameras import turned
from ulfloc_ns.common.geometry import pose_error
from ulfloc_ns.common.images import read_image
from ulfloc_ns.localization.pnp import MAX_ITERATIONS


def test_a_turned_photo_gets_the_upright_pose_turned(localized, synthetic_root):
    config, lm, run, _, command = localized
    loc = ulfloc_ns.Localizer.from_run(config, landmarks=lm, settings=command.settings, device="cpu")
    results = {r["name"]: r for r in json.loads((run / "results.json").read_text())}
    name = next(n for n, r in results.items() if r["success"])
    upright, gt = np.array(results[name]["pose_w2c"]), np.array(results[name]["gt_w2c"])
    W, H, fx, fy, cx, cy = map(float, (synthetic_root / "sparse" / "0" / "cameras.txt").read_text().split()[2:8])
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    pixels = read_image(synthetic_root / "images" / name)
    for quarter in (1, 2):
        img, K_q, R = turned(pixels, K, quarter)
        camera = ulfloc_ns.Camera("PINHOLE", img.shape[1], img.shape[0], [K_q[0, 0], K_q[1, 1], K_q[0, 2], K_q[1, 2]])
        result = loc.localize(img, camera, name=f"{name} turned {90 * quarter}")
        assert result.success, result.failure
        assert result.stages["turns"]["chosen"] == 360 - 90 * quarter  # turned back upright
        # wrong turns fit only chance inliers and run all of RANSAC's iterations: the turns' cap, not the paper's
        upright_stats = result.stages["turns"]["upright"]["coarse"]
        wrong = [s for d, s in result.stages["turns"]["coarse"].items() if int(d) != 360 - 90 * quarter]
        assert [s["iterations"] for s in wrong] == [loc.cfg.turn_iterations] * 2
        assert upright_stats["iterations"] == MAX_ITERATIONS
        T = np.eye(4)
        T[:3, :3] = R
        # the turned camera's pose: the upright one's, turned about the optical axis
        assert np.allclose(result.pose_w2c, T @ upright, atol=1e-6)
        t, r = pose_error(result.pose_w2c, T @ gt)
        assert t < 0.08 and r < 2.0

    loc.cfg = replace(loc.cfg, turns=False)
    result = loc.localize(img, camera, name=f"{name} turned 180")
    assert not result.success and "turns" not in result.stages
