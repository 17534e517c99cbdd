"""Images that a camera with a distorting lens would have taken of what a pinhole image shows."""

from typing import Optional, Tuple

import cv2
import numpy as np

from ulfloc_ns.common.cameras import Distortion


def pixel_centres(width: int, height: int) -> np.ndarray:
    """[H*W,2] pixel centres, rows first, at +0.5 (the core convention)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([u.ravel(), v.ravel()], 1)


def resample(ref: np.ndarray, K_ref: np.ndarray, rays: np.ndarray, width: int, height: int) -> np.ndarray:
    """The pinhole image `ref` (intrinsics K_ref [3,3]) sampled bilinearly along rays [H*W,2] (normalised
    image coordinates) of a width x height image."""
    px = rays @ K_ref[:2, :2].T + K_ref[:2, 2] - 0.5  # OpenCV's pixel centres for remap
    maps = px.reshape(height, width, 2).astype(np.float32)
    return cv2.remap(ref, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def through_lens(ref: np.ndarray, K_ref: np.ndarray, K: np.ndarray, dist: Distortion,
                 size: Optional[Tuple[int, int]] = None) -> np.ndarray:
    """What a camera of `size` (W, H; default: the pinhole image's) with pinhole part K [3,3] and distortion
    `dist` sees of the pinhole image `ref`."""
    width, height = size or (ref.shape[1], ref.shape[0])
    px = (pixel_centres(width, height) - 0.5)[:, None]
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    undistort_points = cv2.fisheye.undistortPoints if dist.fisheye else cv2.undistortPoints
    rays = undistort_points(px, K_cv, dist.coeffs)[:, 0]
    return resample(ref, K_ref, rays, width, height)
