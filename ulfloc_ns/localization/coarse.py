"""Coarse pose: query keypoints matched to landmark descriptors, then PnP."""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor


def match_landmarks(desc_q: Tensor, desc_l: Tensor, threshold: float = 0.0, mutual: bool = False,
                    chunk: int = 4096) -> Tuple[Tensor, Tensor]:
    """Cosine nearest landmark of each query descriptor.

    Args:
        desc_q: [N,D], desc_l: [L,D], both L2-normalised.
    Returns:
        query indices [M] and landmark indices [M] of the kept matches (similarity > threshold).
    """
    best_sim, best = torch.empty(0, device=desc_q.device), torch.empty(0, dtype=torch.long, device=desc_q.device)
    col_best = torch.full((len(desc_l),), -1.0, device=desc_q.device)
    col_arg = torch.full((len(desc_l),), -1, dtype=torch.long, device=desc_q.device)
    sims, args = [], []
    for i in range(0, len(desc_q), chunk):
        s = desc_q[i : i + chunk] @ desc_l.T  # [n,L]
        v, a = s.max(dim=1)
        sims.append(v)
        args.append(a)
        if mutual:
            cv, ca = s.max(dim=0)
            upd = cv > col_best
            col_best[upd], col_arg[upd] = cv[upd], ca[upd] + i
    if sims:
        best_sim, best = torch.cat(sims), torch.cat(args)
    keep = best_sim > threshold
    if mutual:
        keep &= col_arg[best] == torch.arange(len(best), device=best.device)
    q = torch.nonzero(keep).squeeze(-1)
    return q, best[q]
