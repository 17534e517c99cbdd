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

    def sides(p: Tensor):
        u, v = p[a] - p[:, None], p[b] - p[:, None]  # [M,P,2]
        return u, v, u.norm(dim=-1), v.norm(dim=-1), (p[b] - p[a]).norm(dim=-1)

    ux, vx, lux, lvx, lwx = sides(x)
    uy, vy, luy, lvy, lwy = sides(y)
    eps = 1e-9
    valid = (lux > eps) & (lvx > eps) & (lwx > eps) & (luy > eps) & (lvy > eps) & (lwy > eps)
    valid &= (lux <= radius) & (lvx <= radius)
    cos_x = (ux * vx).sum(-1) / (lux * lvx).clamp_min(eps)
    cos_y = (uy * vy).sum(-1) / (luy * lvy).clamp_min(eps)
    angle_ok = (cos_x - cos_y).abs() < 1 - tau_a
    cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]  # noqa: E731
    orient_ok = torch.sign(cross(ux, vx)) == torch.sign(cross(uy, vy))
    r = torch.stack([luy / lux.clamp_min(eps), lvy / lvx.clamp_min(eps), lwy / lwx.clamp_min(eps)], -1)
    mean_r = r.mean(-1, keepdim=True)
    spread = (r[..., [0, 0, 1]] - r[..., [1, 2, 2]]).abs().amax(-1)
    scale_ok = (spread < tau_s * mean_r[..., 0]) & (r > 1 / max_scale).all(-1) & (r < max_scale).all(-1)
    support = (valid & angle_ok & orient_ok & scale_ok).sum(-1)
    return support >= min_support
