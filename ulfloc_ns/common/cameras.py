"""Cameras: COLMAP camera models as pinhole K plus OpenCV distortion, undistortion with OpenCV, and hloc's
query-intrinsics lines (`name MODEL W H params...`). Pixel centres at +0.5, as everywhere in the core.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np
import pycolmap

from .errors import UserError

NUM_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "FULL_OPENCV": 12}
"""The supported COLMAP camera models and their parameter counts."""

# OpenCV puts pixel centres at integer coordinates; the core convention puts them at +0.5.
_SHIFT = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])


def opencv_distortion(model: str, params: np.ndarray, where: str) -> Optional[np.ndarray]:
    """COLMAP camera model parameters -> OpenCV distortion coefficients (None for pinhole models)."""
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return None
    if model == "SIMPLE_RADIAL":
        return np.array([params[3], 0, 0, 0], dtype=np.float64)
    if model == "RADIAL":
        return np.array([params[3], params[4], 0, 0], dtype=np.float64)
    if model == "OPENCV":
        return np.asarray(params[4:8], dtype=np.float64)
    if model == "FULL_OPENCV":
        k1, k2, p1, p2, k3, k4, k5, k6 = params[4:12]
        return np.array([k1, k2, p1, p2, k3, k4, k5, k6], dtype=np.float64)
    raise UserError(f"{where}: camera model {model} is not supported (use one of {', '.join(NUM_PARAMS)})")


def calibration(model: str, params: np.ndarray, width: int, height: int, where: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Checked pinhole K [3,3] and distortion of a COLMAP camera (positive finite focal lengths, a
    principal point inside the image, finite distortion)."""
    if model not in NUM_PARAMS:
        raise UserError(f"{where}: camera model {model} is not supported (use one of {', '.join(NUM_PARAMS)})")
    if len(params) != NUM_PARAMS[model]:
        raise UserError(f"{where}: {model} takes {NUM_PARAMS[model]} parameters, got {len(params)}")
    if width < 1 or height < 1:
        raise UserError(f"{where}: the image size {width}x{height} is not positive")
    params = np.asarray(params, dtype=np.float64)
    f, c = (params[:2], params[2:4]) if model in ("PINHOLE", "OPENCV", "FULL_OPENCV") else (params[:1].repeat(2), params[1:3])
    if not np.all(np.isfinite(params)) or np.any(f <= 0):
        raise UserError(f"{where}: focal lengths must be positive and every parameter finite, got {params.tolist()}")
    if not (0 < c[0] < width and 0 < c[1] < height):
        raise UserError(f"{where}: the principal point {c.tolist()} is outside the {width}x{height} image")
    K = np.array([[f[0], 0, c[0]], [0, f[1], c[1]], [0, 0, 1.0]])
    return K, opencv_distortion(model, params, where)


def parse_intrinsics_line(line: str, where: str) -> Tuple[str, np.ndarray, Optional[np.ndarray], int, int]:
    """One hloc query-intrinsics line `name MODEL W H params...` -> (name, K, distortion, W, H). The name
    may contain spaces: it is everything before the model's name."""
    parts = line.split()
    for i in range(1, len(parts)):
        if parts[i] in NUM_PARAMS and len(parts) - i - 3 == NUM_PARAMS[parts[i]]:
            break
    else:
        known = [p for p in parts[1:] if p in NUM_PARAMS]
        if not known:
            raise UserError(f"{where}: expected 'name MODEL W H params...' with MODEL one of {', '.join(NUM_PARAMS)}")
        model = known[-1]
        raise UserError(f"{where}: {model} takes {NUM_PARAMS[model]} parameters after W H, got {len(parts) - parts.index(model) - 3}")
    name, model = " ".join(parts[:i]), parts[i]
    try:
        W, H = int(parts[i + 1]), int(parts[i + 2])
        params = np.array([float(v) for v in parts[i + 3:]])
    except ValueError:
        raise UserError(f"{where}: W and H must be integers and the parameters numbers") from None
    K, dist = calibration(model, params, W, H, where)
    return name, K, dist, W, H


@dataclass
class Camera:
    """A query's camera as COLMAP names it: model, image size and parameters, e.g.
    `Camera("PINHOLE", 640, 480, [525, 525, 320, 240])` or `Camera.from_hloc("PINHOLE 640 480 525 525 320 240")`."""

    model: str
    width: int
    height: int
    params: List[float]

    @classmethod
    def from_hloc(cls, line: str) -> "Camera":
        """`MODEL W H params...`: an hloc intrinsics line without the image name."""
        parts = line.split()
        try:
            return cls(parts[0], int(parts[1]), int(parts[2]), [float(v) for v in parts[3:]])
        except (IndexError, ValueError):
            raise UserError(f"camera {line!r}: expected 'MODEL W H params...'") from None

    def calibration(self) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """Checked pinhole K [3,3] and OpenCV distortion (None for pinhole models)."""
        return calibration(self.model, np.asarray(self.params, dtype=np.float64), self.width, self.height,
                           f"camera {self.model} {self.width}x{self.height}")


def has_distortion(dist: Optional[np.ndarray]) -> bool:
    return dist is not None and bool(np.any(dist != 0))


def undistorted_intrinsics(K: np.ndarray, dist: Optional[np.ndarray], width: int, height: int, downscale: int = 1):
    """Pinhole K (and size) of an image after `undistort` (all pixels valid: alpha 0) and downscaling."""
    if has_distortion(dist):
        K_cv = np.linalg.inv(_SHIFT) @ K
        K_new, _ = cv2.getOptimalNewCameraMatrix(K_cv, dist, (width, height), 0.0, (width, height))
        K = _SHIFT @ K_new
    w, h = width // downscale, height // downscale
    return np.diag([w / width, h / height, 1.0]) @ K, w, h


def undistort(image: np.ndarray, K: np.ndarray, dist: Optional[np.ndarray], downscale: int = 1, nearest: bool = False):
    """Undistorts and downscales an image (a mask with `nearest`); returns it with its pinhole K (see
    `undistorted_intrinsics`)."""
    height, width = image.shape[:2]
    K_out, w, h = undistorted_intrinsics(K, dist, width, height, downscale)
    if has_distortion(dist):
        K_full = np.diag([width / w, height / h, 1.0]) @ K_out
        unshift = np.linalg.inv(_SHIFT)
        mapx, mapy = cv2.initUndistortRectifyMap(unshift @ K, dist, None, unshift @ K_full, (width, height), cv2.CV_32FC1)
        image = cv2.remap(image, mapx, mapy, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT)
    if downscale > 1:
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)
    return image, K_out


@dataclass
class PosedCamera:
    """A pinhole camera and its pose: K [3,3], image size, w2c [4,4] OpenCV world-to-camera in the
    dataset's frame."""

    name: str
    K: np.ndarray
    width: int
    height: int
    w2c: np.ndarray


def split_cameras(outputs) -> List[PosedCamera]:
    """The cameras of a dataparser split (nerfstudio `DataparserOutputs` with our `names` metadata), with
    their poses taken back to the dataset's frame."""
    c2w = outputs.transform_poses_to_original_space(outputs.cameras.camera_to_worlds, "opencv").double().numpy()
    Ks = outputs.cameras.get_intrinsics_matrices().double().numpy()
    sizes = zip(outputs.cameras.width[:, 0].tolist(), outputs.cameras.height[:, 0].tolist())
    cameras = []
    for name, P, K, (w, h) in zip(outputs.metadata["names"], c2w, Ks, sizes):
        T = np.eye(4)
        T[:3] = P
        cameras.append(PosedCamera(name, K, int(w), int(h), np.linalg.inv(T)))
    return cameras


def posed_reconstruction(cameras: Sequence[PosedCamera], ids: Optional[Sequence[int]] = None) -> pycolmap.Reconstruction:
    """A COLMAP reconstruction of posed pinhole cameras and no points: per image one PINHOLE camera, a
    trivial rig and a trivial frame, all numbered by `ids` (default 1..n), as COLMAP's database numbers
    the images it imports with one camera each."""
    rec = pycolmap.Reconstruction()
    for i, c in zip(ids or range(1, len(cameras) + 1), cameras):
        K = c.K
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=c.width, height=c.height,
                                                        params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=i))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=c.name, camera_id=i, image_id=i), pycolmap.Rigid3d(c.w2c[:3]))
    return rec


def turned(image: np.ndarray, K: np.ndarray, quarter: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An [H,W,3] image turned counter-clockwise by `quarter` x 90 degrees (np.rot90), the pinhole K [3,3]
    of the turned image, and R [3,3], the rotation of the turned camera's frame from the upright one's
    (x' = R x, about the optical axis): a pose w2c of the turned camera is diag(R, 1) @ w2c upright."""
    H, W = image.shape[:2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    q = quarter % 4
    # pixel (u, v) goes to (v, W - u), (W - u, H - v), (H - v, u); the camera axes (x, y) with it
    K_t, R = {0: ((fx, fy, cx, cy), ((1, 0), (0, 1))), 1: ((fy, fx, cy, W - cx), ((0, 1), (-1, 0))),
              2: ((fx, fy, W - cx, H - cy), ((-1, 0), (0, -1))), 3: ((fy, fx, H - cy, cx), ((0, -1), (1, 0)))}[q]
    Kq = np.array([[K_t[0], 0, K_t[2]], [0, K_t[1], K_t[3]], [0, 0, 1.0]])
    Rq = np.eye(3)
    Rq[:2, :2] = R
    return np.ascontiguousarray(np.rot90(image, q)), Kq, Rq
