"""Local Geometric Consistency Verification (LGCV), vectorised, after ULF-Loc's Algorithm 2.

For each match i, its K nearest query-side matches form K(K-1)/2 triangles (i, j, k). A triangle
supports i when, between query and render, (a) the angle at i agrees, |cos th_x - cos th_y| < 1 - tau_a,
(b) its orientation (sign of the 2D cross product) is the same, and (c) the render/query ratios of its
three sides agree: pairwise differences below tau_s times their mean, each within (1/max_scale,
max_scale). Triangles with a zero-length side, or a neighbour farther than `radius` pixels, are skipped
(the paper's code needs both neighbours far to skip). A match is kept with >= `min_support` triangles.
Any number of matches works (the paper's code crashes below 9).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..common.blocks import knn


def lgcv(x: Tensor, y: Tensor, k: int = 8, tau_a: float = 0.9659, tau_s: float = 0.1, min_support: int = 4,
         radius: float = 50.0, max_scale: float = 3.0) -> Tensor:
    """[M,2] query and [M,2] render positions of M matches -> [M] bool keep mask."""
    M = len(x)
    k = min(k, M - 1)
    if k < 2:
        return torch.zeros(M, dtype=torch.bool, device=x.device)
    nbr = knn(x, x, k, exclude_self=True)[1]  # [M,k]
    j, kk = torch.triu_indices(k, k, offset=1, device=x.device)
    a, b = nbr[:, j], nbr[:, kk]  # [M,P]
    # query and render side by side ([2,...]): every test below runs once for both
    p = torch.stack([x, y])  # [2,M,2]
    u, v = p[:, a] - p[:, :, None], p[:, b] - p[:, :, None]  # [2,M,P,2]
    lu, lv, lw = u.norm(dim=-1), v.norm(dim=-1), (p[:, b] - p[:, a]).norm(dim=-1)  # [2,M,P]
    eps = 1e-9
    valid = ((lu > eps) & (lv > eps) & (lw > eps)).all(0) & (lu[0] <= radius) & (lv[0] <= radius)
    cos = (u * v).sum(-1) / (lu * lv).clamp_min(eps)
    angle_ok = (cos[0] - cos[1]).abs() < 1 - tau_a
    orient = torch.sign(u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0])
    orient_ok = orient[0] == orient[1]
    r = torch.stack([lu[1] / lu[0].clamp_min(eps), lv[1] / lv[0].clamp_min(eps), lw[1] / lw[0].clamp_min(eps)], -1)
    mean_r = r.mean(-1, keepdim=True)
    spread = (r[..., [0, 0, 1]] - r[..., [1, 2, 2]]).abs().amax(-1)
    scale_ok = (spread < tau_s * mean_r[..., 0]) & (r > 1 / max_scale).all(-1) & (r < max_scale).all(-1)
    support = (valid & angle_ok & orient_ok & scale_ok).sum(-1)
    return support >= min_support
