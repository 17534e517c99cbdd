"""Seed points for scenes that ship poses but no 3D points: SIFT matches between neighbouring training
views, triangulated with the known (fixed) poses. OpenCV does the detection, matching and
triangulation; points are kept when both views see them in front, they reproject within `max_error`
pixels, and the rays meet at more than `min_angle` degrees."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import List, Optional, Tuple

import cv2
import numpy as np

IMAGE_THREADS = min(8, os.cpu_count() or 1)
"""Threads for OpenCV's per-image work (reading, undistorting, SIFT, matching), which releases the GIL."""


def triangulate_pairs(images: List[np.ndarray], Ks: List[np.ndarray], w2cs: List[np.ndarray], neighbours: int = 4,
                      max_features: int = 4000, ratio: float = 0.8, max_error: float = 2.0,
                      min_angle: float = 2.0) -> Tuple[np.ndarray, np.ndarray]:
    """Triangulated points [M,3] (dataset frame) and their colours [M,3] uint8.

    Args:
        images: undistorted RGB uint8 images. Ks: pinhole [3,3] (pixel centres at +0.5). w2cs: [4,4].
    """
    def detect(img: np.ndarray) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        kps, desc = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None)
        return np.array([k.pt for k in kps], np.float64).reshape(-1, 2) + 0.5, desc

    centres = np.stack([-T[:3, :3].T @ T[:3, 3] for T in w2cs])
    near = [np.argsort(np.linalg.norm(centres - c, axis=1))[1 : neighbours + 1].tolist() for c in centres]
    pairs = [(i, j) for i in range(len(images)) for j in near[i] if not (j < i and i in near[j])]  # each pair once
    empty = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)

    def triangulate(i: int, j: int, feats: List[Tuple[np.ndarray, Optional[np.ndarray]]]) -> Tuple[np.ndarray, np.ndarray]:
        (xi, di), (xj, dj) = feats[i], feats[j]
        if di is None or dj is None or len(di) < 2 or len(dj) < 2:
            return empty
        good = [m for m, n in cv2.BFMatcher(cv2.NORM_L2).knnMatch(di, dj, k=2) if m.distance < ratio * n.distance]
        if not good:
            return empty
        a = xi[[m.queryIdx for m in good]]
        b = xj[[m.trainIdx for m in good]]
        P = [Ks[k] @ w2cs[k][:3] for k in (i, j)]
        X = cv2.triangulatePoints(P[0], P[1], a.T, b.T)
        X = (X[:3] / X[3]).T
        ok = np.ones(len(X), bool)
        for k, x in ((i, a), (j, b)):
            c = X @ w2cs[k][:3, :3].T + w2cs[k][:3, 3]
            uv = (c @ Ks[k].T)[:, :2] / np.maximum(c[:, 2:], 1e-12)
            ok &= (c[:, 2] > 0) & (np.linalg.norm(uv - x, axis=1) < max_error)
        ri, rj = X - centres[i], X - centres[j]
        cos = (ri * rj).sum(1) / (np.linalg.norm(ri, axis=1) * np.linalg.norm(rj, axis=1) + 1e-12)
        ok &= cos < np.cos(np.radians(min_angle))
        px = np.clip(a[ok] - 0.5, 0, [images[i].shape[1] - 1, images[i].shape[0] - 1]).astype(int)
        return X[ok], images[i][px[:, 1], px[:, 0]]

    with ThreadPoolExecutor(IMAGE_THREADS) as pool:
        feats = list(pool.map(detect, images))
        pts, cols = zip(empty, *pool.map(lambda p: triangulate(*p, feats), pairs))
    return np.concatenate(pts), np.concatenate(cols).astype(np.uint8)
