"""Similarity and distance matrices in blocks of rows against the whole matrix."""

from functools import partial

import torch

from ulfloc_ns.common.blocks import ColumnArgmax, _knn_blocks, knn, similarity_blocks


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


def test_knn_tree_and_blocks_equal_the_whole_matrix():
    g = torch.Generator().manual_seed(0)
    x, q = torch.rand(300, 3, generator=g), torch.rand(50, 3, generator=g)
    x[299] = x[7]  # a duplicate point: each one's nearest other point, at distance 0
    close = lambda a, b: torch.allclose(a, b, rtol=0, atol=1e-5)  # noqa: E731 (cdist rounds by block size)
    ways = {"tree": knn, "one block": partial(_knn_blocks, block=None), "blocks of 7 rows": partial(_knn_blocks, block=300 * 7)}
    for way, find in ways.items():  # the tree on a CPU; blocks elsewhere (the last one of 6, or of 1)
        d = torch.cdist(q.double(), x.double()).float()
        dist, idx = find(x, q, 8, exclude_self=False)
        assert close(dist, d.topk(8, largest=False).values) and close(torch.gather(d, 1, idx), dist), way
        d = torch.cdist(x.double(), x.double()).fill_diagonal_(float("inf")).float()
        dist, idx = find(x, x, 8, exclude_self=True)
        assert close(dist, d.topk(8, largest=False).values) and close(torch.gather(d, 1, idx), dist), way
        assert not (idx == torch.arange(300)[:, None]).any(), way
        assert idx[7, 0] == 299 and idx[299, 0] == 7 and dist[7, 0] < 1e-3, way  # the matrix trick rounds 0
