"""Cameras: COLMAP camera models (fisheyes included) as pinhole K plus OpenCV distortion, undistortion with
OpenCV, and hloc's query-intrinsics lines (`name MODEL W H params...`). Pixel centres at +0.5, as everywhere
in the core.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np
import pycolmap

from .errors import UserError

NUM_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "FULL_OPENCV": 12,
              "SIMPLE_RADIAL_FISHEYE": 4, "RADIAL_FISHEYE": 5, "OPENCV_FISHEYE": 8}
"""The supported COLMAP camera models and their parameter counts."""

_TWO_FOCALS = ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE")
"""The models whose parameters start fx, fy, cx, cy (the others: f, cx, cy)."""

# OpenCV puts pixel centres at integer coordinates; the core convention puts them at +0.5.
_SHIFT = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])


@dataclass(frozen=True)
class Distortion:
    """A lens's distortion in OpenCV's terms: the coefficients of `cv2`'s radial-tangential model (k1, k2,
    p1, p2[, k3, k4, k5, k6]) or, where `fisheye`, of `cv2.fisheye`'s equidistant model (k1, k2, k3, k4:
    r = f theta (1 + k1 theta^2 + ...)), which COLMAP's *_FISHEYE models are."""

    coeffs: np.ndarray
    fisheye: bool = False


def opencv_distortion(model: str, params: np.ndarray, where: str) -> Optional[Distortion]:
    """COLMAP camera model parameters -> OpenCV distortion (None for pinhole models)."""
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return None
    k = np.zeros(4)
    if model in ("SIMPLE_RADIAL", "SIMPLE_RADIAL_FISHEYE"):
        k[0] = params[3]
    elif model in ("RADIAL", "RADIAL_FISHEYE"):
        k[:2] = params[3:5]
    elif model in ("OPENCV", "OPENCV_FISHEYE"):
        k = np.asarray(params[4:8], dtype=np.float64)
    elif model == "FULL_OPENCV":
        k = np.asarray(params[4:12], dtype=np.float64)  # k1, k2, p1, p2, k3, k4, k5, k6: OpenCV's order too
    else:
        raise UserError(f"{where}: camera model {model} is not supported (use one of {', '.join(NUM_PARAMS)})")
    return Distortion(k, fisheye=model.endswith("_FISHEYE"))


def calibration(model: str, params: np.ndarray, width: int, height: int, where: str) -> Tuple[np.ndarray, Optional[Distortion]]:
    """Checked pinhole K [3,3] and distortion of a COLMAP camera (positive finite focal lengths, a
    principal point inside the image, finite distortion)."""
    if model not in NUM_PARAMS:
        raise UserError(f"{where}: camera model {model} is not supported (use one of {', '.join(NUM_PARAMS)})")
    if len(params) != NUM_PARAMS[model]:
        raise UserError(f"{where}: {model} takes {NUM_PARAMS[model]} parameters, got {len(params)}")
    if width < 1 or height < 1:
        raise UserError(f"{where}: the image size {width}x{height} is not positive")
    params = np.asarray(params, dtype=np.float64)
    f, c = (params[:2], params[2:4]) if model in _TWO_FOCALS else (params[:1].repeat(2), params[1:3])
    if not np.all(np.isfinite(params)) or np.any(f <= 0):
        raise UserError(f"{where}: focal lengths must be positive and every parameter finite, got {params.tolist()}")
    if not (0 < c[0] < width and 0 < c[1] < height):
        raise UserError(f"{where}: the principal point {c.tolist()} is outside the {width}x{height} image")
    K = np.array([[f[0], 0, c[0]], [0, f[1], c[1]], [0, 0, 1.0]])
    return K, opencv_distortion(model, params, where)


def parse_intrinsics_line(line: str, where: str) -> Tuple[str, np.ndarray, Optional[Distortion], int, int]:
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

    def calibration(self) -> Tuple[np.ndarray, Optional[Distortion]]:
        """Checked pinhole K [3,3] and OpenCV distortion (None for pinhole models)."""
        return calibration(self.model, np.asarray(self.params, dtype=np.float64), self.width, self.height,
                           f"camera {self.model} {self.width}x{self.height}")


def has_distortion(dist: Optional[Distortion]) -> bool:
    """Whether images of the camera need undistorting (a fisheye does with all coefficients zero)."""
    return dist is not None and (dist.fisheye or bool(np.any(dist.coeffs != 0)))


@functools.lru_cache(maxsize=64)
def _fisheye_scale(K: Tuple[float, float, float, float], k: Tuple[float, ...], width: int, height: int) -> float:
    """For a fisheye's fx, fy, cx, cy (OpenCV's pixel centres) and coefficients k: the factor on its focal
    lengths of the shortest pinhole focal length (widest view, same principal point) whose every pixel sees
    the fisheye image, but at least 0.5, which keeps the centre's detail where a lens of 180 degrees or
    more would need it near 0 (OpenCV's balance 0, which nerfstudio uses, puts such a principal point
    thousands of pixels away). Cached: every frame of a camera asks (about 20 distortions of its border)."""
    K_cv = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    t = np.linspace(0.0, 1.0, 257)[:, None]
    corners = np.array([[0.0, 0.0], [width - 1, 0.0], [width - 1, height - 1], [0.0, height - 1]])
    border = np.concatenate([a + t * (b - a) for a, b in zip(corners, np.roll(corners, -1, axis=0))])  # [M,2] px
    rays = (border - K[2:]) / K[:2]  # [M,2] at scale 1 (the fisheye's focal length)

    def sees_image(scale: float) -> bool:
        px = cv2.fisheye.distortPoints((rays / scale)[None], K_cv, np.array(k))[0]
        return bool(np.all((px >= 0) & (px <= (width - 1, height - 1))))  # no blend with the black outside

    lo, hi = 0.5, 1.0 if sees_image(1.0) else 2.0  # a lens of little distortion needs a longer focal length
    if sees_image(lo):
        return lo
    while hi - lo > 1e-6:  # bisection: the view narrows as the focal length grows
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if sees_image(mid) else (mid, hi)
    return hi


def undistorted_intrinsics(K: np.ndarray, dist: Optional[Distortion], width: int, height: int, downscale: int = 1):
    """Pinhole K (and size) of an image after `undistort` and downscaling: the same size, zoomed so that every
    pixel sees the image (OpenCV's alpha 0; a fisheye: `_fisheye_scale`)."""
    if has_distortion(dist):
        K_cv = np.linalg.inv(_SHIFT) @ K
        if dist.fisheye:
            scale = _fisheye_scale((K_cv[0, 0], K_cv[1, 1], K_cv[0, 2], K_cv[1, 2]), tuple(dist.coeffs), width, height)
            K_new = K_cv @ np.diag([scale, scale, 1.0])  # the focal lengths, not the principal point
        else:
            K_new, _ = cv2.getOptimalNewCameraMatrix(K_cv, dist.coeffs, (width, height), 0.0, (width, height))
        K = _SHIFT @ K_new
    w, h = width // downscale, height // downscale
    return np.diag([w / width, h / height, 1.0]) @ K, w, h


@functools.lru_cache(maxsize=4)
def _rectify_maps(K: Tuple[float, ...], K_new: Tuple[float, ...], coeffs: Tuple[float, ...], fisheye: bool,
                  size: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """OpenCV's undistortion maps [H,W] float32 (x, y; read-only) from a camera with K and `coeffs` to the
    pinhole K_new (each [3,3] row-major, OpenCV's pixel centres) at size (W, H). Cached: every image of a
    camera needs the same maps, which cost more than the remap itself (2.0 and 1.8 ms for fox's 540x960);
    4 cameras, since a 4000x3000 one's maps take 96 MB."""
    rectify = cv2.fisheye.initUndistortRectifyMap if fisheye else cv2.initUndistortRectifyMap
    maps = rectify(np.reshape(K, (3, 3)), np.array(coeffs), np.eye(3), np.reshape(K_new, (3, 3)), size, cv2.CV_32FC1)
    for m in maps:
        m.flags.writeable = False
    return maps


def undistort(image: np.ndarray, K: np.ndarray, dist: Optional[Distortion], downscale: int = 1, nearest: bool = False):
    """Undistorts and downscales an image (a mask with `nearest`); returns it with its pinhole K (see
    `undistorted_intrinsics`)."""
    height, width = image.shape[:2]
    K_out, w, h = undistorted_intrinsics(K, dist, width, height, downscale)
    if has_distortion(dist):
        K_full = np.diag([width / w, height / h, 1.0]) @ K_out
        unshift = np.linalg.inv(_SHIFT)
        mapx, mapy = _rectify_maps(tuple((unshift @ K).ravel()), tuple((unshift @ K_full).ravel()),
                                   tuple(np.ravel(dist.coeffs)), dist.fisheye, (width, height))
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
