"""Coarse pose: query keypoints matched to landmark descriptors, then PnP."""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from ..common.blocks import ColumnArgmax, similarity_blocks


def match_landmarks(desc_q: Tensor, desc_l: Tensor, threshold: float = 0.0, mutual: bool = False,
                    block: Optional[int] = None) -> Tuple[Tensor, Tensor]:
    """Cosine nearest landmark of each query descriptor.

    Similarities are computed in blocks of query rows (`common.blocks`; the whole [2048,20000] matrix
    would be 164 MB per query in flight).

    Args:
        desc_q: [N,D], desc_l: [L,D], both L2-normalised (N is a query's keypoints, a few thousand).
    Returns:
        query indices [M] and landmark indices [M] of the kept matches (similarity > threshold; with
        `mutual`, only where the query row is its landmark's nearest too, the first of tied rows).
    """
    N, L = len(desc_q), len(desc_l)
    if N == 0 or L == 0:
        empty = torch.zeros(0, dtype=torch.long, device=desc_q.device)
        return empty, empty
    best_sim, best = desc_q.new_empty(N), torch.empty(N, dtype=torch.long, device=desc_q.device)
    cols = ColumnArgmax(desc_q, L) if mutual else None
    for rows, sim in similarity_blocks(desc_q, desc_l, block):
        torch.max(sim, dim=1, out=(best_sim[rows], best[rows]))  # into the rows: no copies after
        if cols is not None:
            cols.update(rows, sim)
    keep = best_sim > threshold
    if cols is not None:
        keep &= cols.arg[best] == torch.arange(N, device=best.device)
    q = torch.nonzero(keep).squeeze(-1)
    return q, best[q]
