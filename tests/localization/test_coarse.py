"""Coarse matching: query keypoints to landmarks in blocks of rows, against the whole matrix."""

import pytest
import torch
import torch.nn.functional as F

from ulfloc_ns.localization.coarse import match_landmarks


@pytest.mark.parametrize("block", [None, 300 * 9])  # one block; blocks of 9 rows, the last one of 2
def test_match_landmarks_equals_the_whole_matrix(block):
    g = torch.Generator().manual_seed(0)
    lm = F.normalize(torch.randn(300, 16, generator=g), dim=-1)
    q = F.normalize(lm[torch.randint(0, 300, (200,), generator=g)] + 0.3 * torch.randn(200, 16, generator=g), dim=-1)
    q[30] = q[150] = lm[7]  # rows tied for one landmark in different blocks: only the first is mutual
    sim = q @ lm.T
    best_sim, best = sim.max(dim=1)
    first = sim.argmax(dim=0)[best] == torch.arange(200)
    for mutual in (False, True):
        for threshold in (0.0, 0.8):
            want = torch.nonzero((best_sim > threshold) & (first if mutual else True)).squeeze(-1)
            qi, li = match_landmarks(q, lm, threshold, mutual, block)
            assert len(want) > 20 and torch.equal(qi, want) and torch.equal(li, best[want])
    qi, _ = match_landmarks(q, lm, 0.0, True, block)
    assert 30 in qi.tolist() and 150 not in qi.tolist()
    assert len(match_landmarks(q[:0], lm)[0]) == 0
