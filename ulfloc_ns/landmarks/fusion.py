"""Geometry-Weighted Feature Fusion (GWFF).

A landmark's descriptor is sum_k w_k f_k / sum_k w_k over the views that see it (inside the image and
not occluded: `views.visible`), with w = |n . d|: n the axis of the Gaussian's smallest scale, d the
unit vector from the Gaussian to the camera centre. f is read bilinearly from the 1/8 dense map at the
projection (whole maps are never upsampled). `weighted=False` is the uniform mean ("GWFF w/o W").
"""

from __future__ import annotations

from typing import Iterable, Iterator, Tuple

import torch
import torch.nn.functional as F
from gsplat.cuda._torch_impl import _quat_to_rotmat
from torch import Tensor

from ..common.errors import UserError
from ..common.geometry import sample_map
from .views import View, visible


def smallest_axis(quats: Tensor, scales: Tensor) -> Tensor:
    """[N,4] wxyz quaternions, [N,3] scales -> [N,3] unit axis of the smallest scale."""
    R = _quat_to_rotmat(F.normalize(quats, dim=-1))
    return R.gather(2, scales.argmin(-1)[:, None, None].expand(-1, 3, 1)).squeeze(-1)


def view_weights(points: Tensor, normals: Tensor, centre: Tensor) -> Tensor:
    """[N] |n . d| with d the unit direction from each point to the camera centre."""
    return (normals * F.normalize(centre[None] - points, dim=-1)).sum(-1).abs()


Observation = Tuple[Tensor, Tensor, Tensor]
"""One view's landmark ids [n], bilinear feature reads [n,D] at their projections, GWFF weights [n]."""


def observations(points: Tensor, normals: Tensor, views: Iterable[Tuple[View, Tensor]], **vis_kw) -> Iterator[Observation]:
    """What each view contributes to its visible landmarks.

    Args:
        points: [L,3] landmark centres, normals [L,3] (model frame).
        views: (view, dense map [D,h,w] of the view's image) pairs.
    """
    for view, dense in views:
        vis, uv, _ = visible(points, view, **vis_kw)
        ids = torch.nonzero(vis).squeeze(-1)
        yield ids, sample_map(dense.to(points), uv[ids], view.size), view_weights(points[ids], normals[ids], view.centre.to(points))


def fuse_observations(num: int, obs: Iterable[Observation], weighted: bool = True) -> Tuple[Tensor, Tensor, Tensor]:
    """Descriptors [num,D] (L2-normalised; zero for landmarks no view sees), weight sums [num] and view
    counts [num] of `num` landmarks; `weighted=False` gives every view the weight 1."""
    acc = wsum = count = None
    for ids, f, w in obs:
        if acc is None:
            acc = f.new_zeros(num, f.shape[1])
            wsum, count = f.new_zeros(num), torch.zeros(num, dtype=torch.int32, device=f.device)
        w = w if weighted else torch.ones_like(w)
        acc.index_add_(0, ids, w[:, None] * f)
        wsum.index_add_(0, ids, w)
        count[ids] += 1
    if acc is None:
        raise UserError("landmark fusion: the map has no training views")
    return F.normalize(acc / wsum.clamp_min(1e-8)[:, None], dim=-1), wsum, count


def fuse(points: Tensor, normals: Tensor, views: Iterable[Tuple[View, Tensor]], weighted: bool = True,
         **vis_kw) -> Tuple[Tensor, Tensor, Tensor]:
    """Fused descriptors of landmarks at `points` [L,3] with `normals` [L,3] (model frame) from (view,
    dense map [D,h,w]) pairs: see `fuse_observations`."""
    return fuse_observations(len(points), observations(points, normals, views, **vis_kw), weighted)


def consistency(desc: Tensor, obs: Iterable[Observation]) -> Tensor:
    """The paper's feature-consistency diagnostic D(g) = 1 - mean_views <f_g, F(I)[u,v]> (unit vectors)
    for descriptors [L,D] over the views' observations of the same landmarks.

    Returns:
        [L] values (NaN where no view sees the landmark).
    """
    s = desc.new_zeros(len(desc))
    n = desc.new_zeros(len(desc))
    for ids, f, _ in obs:
        s.index_add_(0, ids, (F.normalize(f, dim=-1) * desc[ids]).sum(-1))
        n.index_add_(0, ids, torch.ones_like(ids, dtype=s.dtype))
    return 1 - s / n
