"""Coarse pose: query keypoints matched to landmark descriptors, then PnP."""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from ..common.blocks import BLOCK, block_rows


def match_landmarks(desc_q: Tensor, desc_l: Tensor, threshold: float = 0.0, mutual: bool = False,
                    block: int = BLOCK) -> Tuple[Tensor, Tensor]:
    """Cosine nearest landmark of each query descriptor.

    Similarities are computed for blocks of query rows into one reused buffer of about `block` elements
    (the whole [2048,20000] matrix would be 164 MB per query in flight).

    Args:
        desc_q: [N,D], desc_l: [L,D], both L2-normalised (N is a query's keypoints, a few thousand).
    Returns:
        query indices [M] and landmark indices [M] of the kept matches (similarity > threshold; with
        `mutual`, only where the query row is its landmark's nearest too, the first of tied rows).
    """
    (N, L), step = (len(desc_q), len(desc_l)), block_rows(len(desc_l), block)
    if N == 0 or L == 0:
        empty = torch.zeros(0, dtype=torch.long, device=desc_q.device)
        return empty, empty
    best_sim, best = desc_q.new_empty(N), torch.empty(N, dtype=torch.long, device=desc_q.device)
    col_max, col_arg = desc_q.new_full((L,), float("-inf")), torch.zeros(L, dtype=torch.long, device=desc_q.device)
    buf = desc_q.new_empty(min(step, N), L)
    for s in range(0, N, step):
        sim = torch.mm(desc_q[s:s + step], desc_l.T, out=buf[: min(step, N - s)])
        best_sim[s:s + step], best[s:s + step] = sim.max(dim=1)
        if mutual:  # strictly greater: an earlier block keeps its tied maximum, as argmax over all rows would
            m, i = sim.max(dim=0)
            better = m > col_max
            col_max, col_arg = torch.where(better, m, col_max), torch.where(better, i + s, col_arg)
    keep = best_sim > threshold
    if mutual:
        keep &= col_arg[best] == torch.arange(N, device=best.device)
    q = torch.nonzero(keep).squeeze(-1)
    return q, best[q]
