"""PnP with poselib's LO-RANSAC for a pinhole camera (pixel centres at +0.5, as poselib/COLMAP)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import poselib

MAX_ITERATIONS = 100000
"""RANSAC iterations at most (the paper's coarse PnP): a query with 5 % inliers finds its pose 99.999 % of the time."""


@dataclass
class PnPResult:
    w2c: np.ndarray  # [4,4]
    inliers: np.ndarray  # [N] bool
    num_inliers: int
    iterations: int  # RANSAC's


def solve_pnp(p2d: np.ndarray, p3d: np.ndarray, K: np.ndarray, width: int, height: int, max_reproj: float,
              max_iterations: int = MAX_ITERATIONS, min_iterations: int = 1000, success_prob: float = 0.99999) -> Optional[PnPResult]:
    """Absolute pose from [N,2] pixels and [N,3] points; None when there are fewer than 4 or RANSAC fails."""
    if len(p2d) < 4:
        return None
    camera = {"model": "PINHOLE", "width": int(width), "height": int(height),
              "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}
    ransac = {"max_reproj_error": float(max_reproj), "max_iterations": max_iterations,
              "min_iterations": min_iterations, "success_prob": success_prob}
    pose, info = poselib.estimate_absolute_pose(np.asarray(p2d, np.float64), np.asarray(p3d, np.float64), camera, ransac, {})
    inliers = np.asarray(info["inliers"], dtype=bool)
    if not inliers.any() or not np.all(np.isfinite(pose.t)):
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = pose.R, pose.t
    return PnPResult(T, inliers, int(inliers.sum()), int(info["iterations"]))


def reprojection_errors(w2c: np.ndarray, p2d: np.ndarray, p3d: np.ndarray, K: np.ndarray) -> np.ndarray:
    """[N] pixel distances between [N,2] pixels and the reprojections of [N,3] points; inf behind the camera."""
    cam = p3d @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uv = (cam @ K.T)[:, :2] / np.maximum(z, 1e-12)[:, None]
    return np.where(z > 0, np.linalg.norm(uv - p2d, axis=1), np.inf)


def count_inliers(w2c: np.ndarray, p2d: np.ndarray, p3d: np.ndarray, K: np.ndarray, max_reproj: float) -> int:
    """Correspondences that a pose reprojects within `max_reproj` pixels (points in front only)."""
    return int((reprojection_errors(w2c, p2d, p3d, K) <= max_reproj).sum())


def msac_cost(w2c: np.ndarray, p2d: np.ndarray, p3d: np.ndarray, K: np.ndarray, max_reproj: float) -> float:
    """Mean truncated squared reprojection error (MSAC, the score poselib's LO-RANSAC minimises), in px^2."""
    if len(p2d) == 0:
        return float(max_reproj**2)
    return float(np.mean(np.minimum(reprojection_errors(w2c, p2d, p3d, K), max_reproj) ** 2))
