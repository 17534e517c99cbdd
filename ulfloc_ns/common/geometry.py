"""Camera geometry in the core convention: OpenCV world-to-camera viewmats, pixel K, pixel centres at +0.5."""

from __future__ import annotations

from typing import Tuple

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation
from torch import Tensor

from .device import small_tensor


def opengl_c2w_to_viewmat(c2w: Tensor) -> Tensor:
    """[...,3,4] OpenGL camera-to-world -> [...,4,4] OpenCV world-to-camera."""
    R = torch.cat([c2w[..., :3, :1], -c2w[..., :3, 1:3]], -1)  # y and z flipped (no host-to-device copy)
    t = c2w[..., :3, 3:4]
    view = torch.zeros(c2w.shape[:-2] + (4, 4), dtype=c2w.dtype, device=c2w.device)
    view[..., :3, :3] = R.transpose(-1, -2)
    view[..., :3, 3:4] = -R.transpose(-1, -2) @ t
    view[..., 3, 3] = 1.0
    return view


def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z), any norm -> 3x3 rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> Tuple[float, float]:
    """(camera-centre distance, rotation angle in degrees) between two [4,4] world-to-camera poses."""
    c_est = -T_est[:3, :3].T @ T_est[:3, 3]
    c_gt = -T_gt[:3, :3].T @ T_gt[:3, 3]
    # The angle of the relative rotation (projected to the nearest rotation): arccos of the trace loses
    # precision below ~0.03 deg on float32-rounded matrices.
    angle = Rotation.from_matrix(T_gt[:3, :3].T @ T_est[:3, :3]).magnitude()
    return float(np.linalg.norm(c_est - c_gt)), float(np.degrees(angle))


def nearest_rotation(w2c: np.ndarray) -> np.ndarray:
    """[4,4] pose with its rotation block replaced by the nearest rotation (SVD), e.g. after float32."""
    U, _, Vt = np.linalg.svd(w2c[:3, :3])
    out = np.array(w2c, dtype=np.float64)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


def project_points(points: Tensor, viewmats: Tensor, Ks: Tensor) -> Tuple[Tensor, Tensor]:
    """Pinhole projection of world points.

    Args:
        points: [N,3] world points. viewmats: [C,4,4] OpenCV w2c. Ks: [C,3,3].
    Returns:
        uv [C,N,2] continuous pixel coordinates and z [C,N] camera depth.
    """
    cam = torch.einsum("cij,nj->cni", viewmats[:, :3, :3], points) + viewmats[:, None, :3, 3]
    z = cam[..., 2]
    uv = torch.einsum("cij,cnj->cni", Ks[:, :2, :3], cam) / z.clamp(min=1e-8)[..., None]
    return uv, z


def sample_map(fmap: Tensor, uv: Tensor, image_size: Tuple[int, int]) -> Tensor:
    """Bilinear read of a map that covers a whole image, at continuous pixel coordinates of that image.

    Args:
        fmap: [D,h,w] map (any resolution, e.g. 1/8). uv: [N,2] image pixel coordinates (centres at +0.5).
        image_size: (W, H) of the image the coordinates refer to.
    Returns:
        [N,D] values, zeros outside the image.
    """
    W, H = image_size
    grid = torch.stack([uv[:, 0] / W, uv[:, 1] / H], dim=-1) * 2 - 1
    out = F.grid_sample(fmap[None], grid[None, None].to(fmap.dtype), mode="bilinear", align_corners=False)
    return out[0, :, 0].T


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """Intrinsics of the same camera after resizing the image by (sx, sy); pixel centres stay at +0.5."""
    S = small_tensor([[sx, 0, 0], [0, sy, 0], [0, 0, 1.0]], K, K.dtype)
    return S @ K


class SimilarityTransform:
    """x_model = scale * (R @ x_dataset + t): nerfstudio's normalisation of a dataset's frame.

    Built from a dataparser's `dataparser_transform` ([3,4]) and `dataparser_scale`. Maps points and
    OpenCV world-to-camera poses both ways; camera depths scale by `scale`.
    """

    def __init__(self, transform: Tensor, scale: float):
        self.R = transform[:3, :3].double()
        self.t = transform[:3, 3].double()
        self.scale = float(scale)

    def points_to_dataset(self, x: Tensor) -> Tensor:
        R, t = self.R.to(x.device), self.t.to(x.device)
        return ((x.double() / self.scale - t) @ R).to(x.dtype)

    def viewmat_to_model(self, w2c: Tensor) -> Tensor:
        """[...,4,4] w2c in the dataset frame -> the same camera in the model frame."""
        w2c = w2c.double()
        R, t = self.R.to(w2c.device), self.t.to(w2c.device)
        out = w2c.clone()
        Rc, tc = w2c[..., :3, :3], w2c[..., :3, 3]
        out[..., :3, :3] = Rc @ R.T
        out[..., :3, 3] = self.scale * (tc - (Rc @ R.T @ t[:, None])[..., 0])
        return out

    def viewmat_to_dataset(self, w2c: Tensor) -> Tensor:
        w2c = w2c.double()
        R, t = self.R.to(w2c.device), self.t.to(w2c.device)
        out = w2c.clone()
        Rm, tm = w2c[..., :3, :3], w2c[..., :3, 3]
        out[..., :3, :3] = Rm @ R
        out[..., :3, 3] = tm / self.scale + (Rm @ t[:, None])[..., 0]
        return out
