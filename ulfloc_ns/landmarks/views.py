"""Training views as plain tensors, and the visibility test shared by sampling and fusion."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

from torch import Tensor

from ..common.geometry import project_points


@dataclass
class View:
    """One posed image in the model frame. viewmat [4,4] OpenCV w2c, K [3,3], image [3,H,W] in [0,1],
    depth [H,W] rendered expected z-depth, alpha [H,W] rendered opacity, mask [H,W] (True = usable)."""

    viewmat: Tensor
    K: Tensor
    image: Tensor
    depth: Tensor
    alpha: Tensor
    mask: Optional[Tensor] = None

    @property
    def size(self) -> Tuple[int, int]:
        return self.image.shape[-1], self.image.shape[-2]

    @property
    def centre(self) -> Tensor:
        R, t = self.viewmat[:3, :3], self.viewmat[:3, 3]
        return -R.T @ t


def visible(points: Tensor, view: View, depth_tol: float = 0.05, min_alpha: float = 0.5) -> Tuple[Tensor, Tensor, Tensor]:
    """Which points a view sees: in front, inside the image (and mask), and not occluded.

    Occlusion is a depth test against the rendered expected depth at the projected pixel: a point counts
    when |z - D| <= depth_tol * D where the render is opaque (alpha >= min_alpha). One render per view,
    no backward pass, and the same test for sampling and fusion.

    Args:
        points: [N,3] in the model frame.
    Returns:
        mask [N] bool, uv [N,2] pixel coordinates, z [N] camera depth.
    """
    uv, z = project_points(points, view.viewmat[None].to(points), view.K[None].to(points))
    uv, z = uv[0], z[0]
    W, H = view.size
    ix, iy = uv[:, 0].floor().long(), uv[:, 1].floor().long()
    ok = (z > 1e-6) & (ix >= 0) & (iy >= 0) & (ix < W) & (iy < H)
    ixc, iyc = ix.clamp(0, W - 1), iy.clamp(0, H - 1)
    D, A = view.depth[iyc, ixc], view.alpha[iyc, ixc]
    ok &= (A >= min_alpha) & ((z - D).abs() <= depth_tol * D)
    if view.mask is not None:
        ok &= view.mask[iyc, ixc]
    return ok, uv, z
