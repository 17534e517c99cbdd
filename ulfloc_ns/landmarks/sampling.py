"""Keypoint-Consensus (K.C.) landmark sampling, vectorised, plus the random and farthest-point baselines.

A Gaussian gets one vote per training view in which it is visible (`views.visible`) and its centre
projects within `tau_d` pixels (Euclidean) of a detected keypoint. Then `num_seeds` random seeds each
keep the highest-voted not-yet-chosen Gaussian among their `k` nearest in 3D.
"""

from __future__ import annotations

from typing import Iterable, Literal, Optional, Tuple

import torch
from torch import Tensor

from ..common.blocks import knn
from .views import View, visible

SamplingMethod = Literal["kc", "random", "fps"]


def nearest_keypoint_distance(uv: Tensor, keypoints: Tensor, size: Tuple[int, int], radius: float) -> Tensor:
    """Distance from each point to its nearest keypoint, exact up to `radius` pixels (inf beyond).

    Keypoints are binned into a 1-px grid; each point looks at the cells within ceil(radius), so the cost
    is O(N) per view rather than O(N x keypoints).

    Args:
        uv: [N,2] projections. keypoints: [M,2]. size: (W, H) of the image.
    Returns:
        [N] distances.
    """
    W, H = size
    r = int(torch.ceil(torch.tensor(radius)).item())
    grid = torch.full((H + 2 * r, W + 2 * r), -1, dtype=torch.long, device=uv.device)
    kx = keypoints[:, 0].floor().long().clamp(0, W - 1) + r
    ky = keypoints[:, 1].floor().long().clamp(0, H - 1) + r
    grid[ky, kx] = torch.arange(len(keypoints), device=uv.device)
    px = uv[:, 0].floor().long().clamp(0, W - 1) + r
    py = uv[:, 1].floor().long().clamp(0, H - 1) + r
    best = torch.full((len(uv),), float("inf"), device=uv.device)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            idx = grid[py + dy, px + dx]
            hit = idx >= 0
            d = torch.full_like(best, float("inf"))
            d[hit] = (uv[hit] - keypoints[idx[hit]]).norm(dim=-1)
            best = torch.minimum(best, d)
    return best


def keypoint_votes(means: Tensor, views: Iterable[Tuple[View, Tensor]], tau_d: float = 1.0, **vis_kw) -> Tuple[Tensor, Tensor]:
    """Votes and visibility counts of every Gaussian.

    Args:
        means: [N,3] Gaussian centres (model frame).
        views: (view, keypoints [M,2]) pairs.
    Returns:
        votes [N] and views_seen [N] (int32).
    """
    votes = torch.zeros(len(means), dtype=torch.int32, device=means.device)
    seen = torch.zeros_like(votes)
    for view, kpts in views:
        vis, uv, _ = visible(means, view, **vis_kw)
        ids = torch.nonzero(vis).squeeze(-1)
        seen[ids] += 1
        if len(kpts):
            d = nearest_keypoint_distance(uv[ids], kpts.to(uv), view.size, tau_d)
            votes[ids[d <= tau_d]] += 1
    return votes, seen


def consensus_select(means: Tensor, votes: Tensor, num_seeds: int = 20000, k: int = 32, min_votes: int = 1,
                     generator: Optional[torch.Generator] = None) -> Tensor:
    """Indices of the K.C. landmarks.

    Seeds are processed in parallel rounds: each unresolved seed proposes its best-voted candidate that
    is still free; where seeds collide, the lowest seed index wins and the others move on to their next
    candidate. Candidates with fewer than `min_votes` votes are never chosen (the paper's code keeps
    zero-vote landmarks), so a seed can come back empty.

    Returns:
        [L] unique Gaussian indices, L <= num_seeds.
    """
    n = len(means)
    seeds = torch.randperm(n, generator=generator)[: min(num_seeds, n)].to(means.device)
    cand = knn(means, means[seeds], min(k, n))[1]  # [S,k], each seed among its own candidates
    cand_votes = votes[cand]
    order = torch.argsort(cand_votes, dim=1, descending=True, stable=True)
    cand = torch.gather(cand, 1, order)
    ok = torch.gather(cand_votes, 1, order) >= min_votes  # [S,k]
    S, kk = cand.shape
    ptr = torch.zeros(S, dtype=torch.long, device=means.device)
    taken = torch.zeros(n, dtype=torch.bool, device=means.device)
    chosen = torch.full((S,), -1, dtype=torch.long, device=means.device)
    active = torch.ones(S, dtype=torch.bool, device=means.device)
    seed_rank = torch.arange(S, device=means.device)
    while True:
        active &= ptr < kk
        if active.any():
            p = ptr.clamp(max=kk - 1)
            active &= ok[seed_rank, p]
        if not active.any():
            break
        s = torch.nonzero(active).squeeze(-1)
        c = cand[s, ptr[s]]
        free = ~taken[c]
        winner = torch.full((n,), S, dtype=torch.long, device=means.device)
        winner.scatter_reduce_(0, c[free], s[free], reduce="amin")
        won = free & (winner[c] == s)
        chosen[s[won]] = c[won]
        taken[c[won]] = True
        active[s[won]] = False
        ptr[s[~won]] += 1
    return torch.unique(chosen[chosen >= 0])


def random_select(means: Tensor, num: int, generator: Optional[torch.Generator] = None) -> Tensor:
    return torch.randperm(len(means), generator=generator)[:num].to(means.device)


def farthest_point_select(means: Tensor, num: int) -> Tensor:
    """Farthest-point sampling (fpsample's bucket KD-line algorithm)."""
    import fpsample

    pts = means.detach().cpu().numpy()
    if num >= len(pts):
        return torch.arange(len(pts), device=means.device)
    idx = fpsample.bucket_fps_kdline_sampling(pts, num, h=7)
    return torch.as_tensor(idx.astype("int64"), device=means.device)
