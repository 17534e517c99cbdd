"""Similarity and distance matrices in blocks of rows: matching a query never holds a whole [N,M] matrix
(on a GPU, several queries are in flight at once; on a CPU, blocks that stay in cache are faster than
whole passes)."""

from __future__ import annotations

from typing import Iterator, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

BLOCK = 1 << 21
"""Elements of a similarity matrix computed at a time (8 MB in float32). On a 2-core CPU, of 2^20 to 2^26,
2^21 and 2^22 were the fastest for the dense and the coarse matching. On a GPU each block costs a dozen
kernel launches, but several queries are in flight in each of several processes, each holding its
blocks: with 2^23 there, 4 processes x 4 workers peaked at 2,233 MiB together (docs/benchmarks.md,
session 34; #15's target is 2 GB)."""


def block_rows(row_elements: int, block: Optional[int] = None) -> int:
    """Rows per block when one row holds `row_elements` elements (at least one row); `block` elements
    per block, BLOCK by default."""
    return max(1, (block or BLOCK) // max(1, row_elements))


def similarity_blocks(a: Tensor, b: Tensor, block: Optional[int] = None) -> Iterator[Tuple[slice, Tensor]]:
    """(rows, a[rows] @ b.T) for consecutive blocks of a's rows, a [N,D] and b [M,D], or b [V,M,D] (V sets
    at once: blocks [V,R,M]); each block is written into one reused buffer, valid until the next block is
    asked for."""
    batched = b.dim() == 3
    step = block_rows(b.shape[:-1].numel(), block)
    buf = a.new_empty(*b.shape[:-2], min(step, len(a)), b.shape[-2])
    bt = b.transpose(-1, -2)
    for s in range(0, len(a), step):
        rows = slice(s, min(s + step, len(a)))
        if batched:
            yield rows, torch.bmm(a[rows].expand(len(b), -1, -1), bt, out=buf[:, : rows.stop - s])
        else:
            yield rows, torch.mm(a[rows], bt, out=buf[: rows.stop - s])


def knn(points: Tensor, queries: Tensor, k: int, exclude_self: bool = False,
        block: Optional[int] = None) -> Tuple[Tensor, Tensor]:
    """Euclidean distances and indices [Q,k] (nearest first) of each query's k <= N nearest points, points
    [N,D] and queries [Q,D]: on a CPU through a k-d tree, otherwise in blocks of query rows. With
    `exclude_self` the queries are the points themselves and none is its own neighbour (a duplicate point
    still is)."""
    if points.device.type == "cpu":
        return _knn_tree(points, queries, k, exclude_self)
    return _knn_blocks(points, queries, k, exclude_self, block)


def _knn_blocks(points: Tensor, queries: Tensor, k: int, exclude_self: bool,
                block: Optional[int]) -> Tuple[Tensor, Tensor]:
    """`knn` from cdist in blocks of query rows: on a GPU, no tree to build and the blocks bound memory."""
    dist = points.new_empty(len(queries), k)
    idx = torch.empty(len(queries), k, dtype=torch.long, device=points.device)
    step = block_rows(len(points), block)
    for s in range(0, len(queries), step):
        d = torch.cdist(queries[s:s + step], points)
        if exclude_self:
            rows = torch.arange(len(d), device=d.device)
            d[rows, rows + s] = float("inf")
        dist[s:s + step], idx[s:s + step] = d.topk(k, largest=False)
    return dist, idx


def _knn_tree(points: Tensor, queries: Tensor, k: int, exclude_self: bool) -> Tuple[Tensor, Tensor]:
    """`knn` through scipy's k-d tree, in float64: on a 2-core CPU 0.30 s where the blocks took 33 s for
    20,000 queries x 32 of 373k points, K.C.'s sizes (docs/benchmarks.md, session 30; 0.13 % of the
    indices differ, near ties that cdist's float32 matrix trick orders by its rounding)."""
    from scipy.spatial import cKDTree

    n = k + int(exclude_self)
    dist, idx = cKDTree(points.detach().double().numpy()).query(queries.detach().double().numpy(), list(range(1, n + 1)), workers=-1)
    if exclude_self:  # drop each point's own index, or the farthest where a duplicate came first
        keep = idx != np.arange(len(idx))[:, None]
        keep[keep.all(1), -1] = False
        dist, idx = dist[keep].reshape(-1, k), idx[keep].reshape(-1, k)
    return torch.from_numpy(dist).to(points.dtype), torch.from_numpy(idx).long()


class ColumnArgmax:
    """The largest value of each column over the blocks seen and its first row, as an argmax over the
    whole matrix would pick it: M columns, or V x M of V matrices."""

    def __init__(self, like: Tensor, *columns: int) -> None:
        self.max = like.new_full(columns, float("-inf"))
        self.arg = torch.zeros(columns, dtype=torch.long, device=like.device)

    def update(self, rows: slice, sim: Tensor) -> None:
        """Takes a block sim [R,M] (or [V,R,M]) of rows `rows`; strictly greater, so an earlier block
        keeps a tie."""
        m, i = sim.max(dim=-2)
        better = m > self.max
        self.max, self.arg = torch.where(better, m, self.max), torch.where(better, i + rows.start, self.arg)
