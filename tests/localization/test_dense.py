"""Dense matching: the dual-softmax mutual nearest neighbours against the formula written out."""

import pytest
import torch
import torch.nn.functional as F

from ulfloc_ns.localization.dense import dual_softmax_mnn


def naive_dual_softmax_mnn(a, b, temperature, threshold):
    """The confidence matrix formed whole; argmax picks the first of tied entries."""
    sim = a @ b.transpose(1, 2) / temperature
    conf = F.softmax(sim, 1) * F.softmax(sim, 2)
    mutual = torch.zeros_like(conf, dtype=torch.bool).scatter_(2, conf.argmax(2, keepdim=True), True)
    mutual &= torch.zeros_like(mutual).scatter_(1, conf.argmax(1, keepdim=True), True)
    return torch.nonzero(mutual & (conf > threshold), as_tuple=True)


@pytest.mark.parametrize("block", [None, 3 * 150 * 7])  # one block; blocks of 7 rows, the last one of 4
@pytest.mark.parametrize("temperature", [0.1, 0.01])
def test_dual_softmax_mnn_equals_the_confidence_matrix(temperature, block):
    g = torch.Generator().manual_seed(0)
    base = F.normalize(torch.randn(3, 200, 32, generator=g), dim=-1)
    a = F.normalize(base + 0.4 * torch.randn(3, 200, 32, generator=g), dim=-1)
    b = F.normalize(base[:, torch.randperm(200, generator=g)[:150]] + 0.4 * torch.randn(3, 150, 32, generator=g), dim=-1)
    a[0, 10] = a[0, 20] = a[0, 3]  # rows tied for the same column: only the first is mutual
    b[0, 7] = a[0, 3]
    for threshold in (0.0, 0.2):
        got = dual_softmax_mnn(a, b, temperature, threshold, block)
        want = naive_dual_softmax_mnn(a, b, temperature, threshold)
        assert len(want[0]) > (50 if threshold == 0 else 2) and all(torch.equal(x, y) for x, y in zip(got, want))
    batch, rows, cols = dual_softmax_mnn(a, b, temperature, 0.0, block=block)
    assert rows[(batch == 0) & (cols == 7)].tolist() == [3]
    assert all(len(x) == 0 for x in dual_softmax_mnn(a, b[:, :0], temperature, 0.0))
