"""Coarse pose: query keypoints matched to landmark descriptors, then PnP."""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor


def match_landmarks(desc_q: Tensor, desc_l: Tensor, threshold: float = 0.0, mutual: bool = False) -> Tuple[Tensor, Tensor]:
    """Cosine nearest landmark of each query descriptor.

    Args:
        desc_q: [N,D], desc_l: [L,D], both L2-normalised (N is a query's keypoints, a few thousand).
    Returns:
        query indices [M] and landmark indices [M] of the kept matches (similarity > threshold).
    """
    sim = desc_q @ desc_l.T  # [N,L]
    if sim.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=desc_q.device)
        return empty, empty
    best_sim, best = sim.max(dim=1)
    keep = best_sim > threshold
    if mutual:
        keep &= sim.argmax(dim=0)[best] == torch.arange(len(best), device=best.device)
    q = torch.nonzero(keep).squeeze(-1)
    return q, best[q]
