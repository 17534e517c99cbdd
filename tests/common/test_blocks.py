"""Similarity and distance matrices in blocks of rows against the whole matrix."""

import torch

from ulfloc_ns.common.blocks import ColumnArgmax, knn, similarity_blocks


def test_blocks_and_column_argmax_equal_the_whole_matrix():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(100, 8, generator=g), torch.randn(40, 8, generator=g)
    a[90] = a[5]  # rows tied for every column, in different blocks: the first one is the argmax
    whole = a @ b.T
    for block in (None, 40 * 7):  # one block; blocks of 7 rows (the last one of 2)
        cols, seen = ColumnArgmax(a, 40), []
        for rows, sim in similarity_blocks(a, b, block):
            seen.append(sim.clone())
            cols.update(rows, sim)
        assert torch.allclose(torch.cat(seen), whole, atol=1e-6)
        assert torch.equal(cols.arg, whole.argmax(0)) and torch.equal(cols.max, torch.cat(seen).amax(0))
    assert 5 in cols.arg.tolist() and 90 not in cols.arg.tolist()


def test_knn_in_blocks_equals_the_whole_matrix():
    g = torch.Generator().manual_seed(0)
    x, q = torch.rand(300, 3, generator=g), torch.rand(50, 3, generator=g)
    close = lambda a, b: torch.allclose(a, b, rtol=0, atol=1e-5)  # noqa: E731 (cdist rounds by block size)
    for block in (None, 300 * 7):  # one block; blocks of 7 rows (the last one of 6, or of 1)
        d = torch.cdist(q, x)
        dist, idx = knn(x, q, 8, block=block)
        assert close(dist, d.topk(8, largest=False).values) and close(torch.gather(d, 1, idx), dist)
        d = torch.cdist(x, x).fill_diagonal_(float("inf"))
        dist, idx = knn(x, x, 8, exclude_self=True, block=block)
        assert close(dist, d.topk(8, largest=False).values) and close(torch.gather(d, 1, idx), dist)
        assert not (idx == torch.arange(300)[:, None]).any()
