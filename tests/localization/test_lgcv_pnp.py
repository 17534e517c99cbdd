"""LGCV on injected outliers, PnP on exact correspondences."""

import math

import numpy as np
import torch

from ulfloc_ns.localization.lgcv import lgcv
from ulfloc_ns.localization.pnp import count_inliers, msac_cost, solve_pnp
from ulfloc_ns.common.geometry import qvec_to_rotmat


def test_lgcv_rejects_random_matches_and_keeps_true_ones():
    g = torch.Generator().manual_seed(0)
    # True coarse matches on an 8-px grid, related by a similarity (rotation 10 deg, scale 1.1) plus noise.
    ys, xs = torch.meshgrid(torch.arange(4, 480, 8.0), torch.arange(4, 640, 8.0), indexing="ij")
    grid = torch.stack([xs.ravel(), ys.ravel()], -1)
    x_true = grid[torch.randperm(len(grid), generator=g)[:600]]
    a = math.radians(10)
    R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    y_true = 1.1 * x_true @ R.T + torch.tensor([12.0, -7.0]) + torch.randn(600, 2, generator=g) * 0.5
    x_bad = grid[torch.randperm(len(grid), generator=g)[:150]]
    y_bad = torch.rand(150, 2, generator=g) * torch.tensor([640.0, 480.0])
    keep = lgcv(torch.cat([x_true, x_bad]), torch.cat([y_true, y_bad]))
    kept_true, kept_bad = keep[:600].float().mean(), keep[600:].float().mean()
    assert kept_true >= 0.9 and kept_bad <= 0.1, (kept_true, kept_bad)


def test_lgcv_handles_any_number_of_matches():
    for m in range(0, 12):
        x = torch.rand(m, 2) * 100
        assert lgcv(x, x + 1.0).shape == (m,)
    x = torch.rand(9, 2) * 40
    assert lgcv(x, x * 1.2).all()  # a consistent small set survives


def test_pnp_recovers_exact_pose():
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = qvec_to_rotmat(rng.normal(size=4))
    T[:3, 3] = rng.normal(size=3)
    K = np.array([[500.0, 0, 321.3], [0, 505.0, 238.7], [0, 0, 1]])
    cam = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(2, 8, 200)]
    X = (cam - T[:3, 3]) @ T[:3, :3]  # world points
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    res = solve_pnp(uv, X, K, 640, 480, max_reproj=2.0)
    assert res is not None and res.num_inliers == 200
    assert np.abs(res.w2c - T).max() < 1e-6
    assert count_inliers(res.w2c, uv, X, K, 1.0) == 200
    assert solve_pnp(uv[:3], X[:3], K, 640, 480, 2.0) is None
    # The robust cost: ~0 for the pose, each outlier capped at the threshold squared, and a point behind
    # the camera an outlier too.
    noisy = uv + rng.normal(scale=0.5, size=uv.shape)
    noisy[:20] += 100.0
    assert msac_cost(T, uv, X, K, 2.0) < 1e-12
    cost = msac_cost(T, noisy, X, K, 2.0)
    assert abs(cost - (0.1 * 4.0 + 0.9 * np.mean(np.minimum(np.sum((noisy[20:] - uv[20:]) ** 2, axis=1), 4.0)))) < 1e-9
    flipped = T.copy()
    flipped[:3, 3] -= [0, 0, 20]  # every point behind the camera
    assert msac_cost(flipped, uv, X, K, 2.0) == 4.0 and count_inliers(flipped, uv, X, K, 2.0) == 0
