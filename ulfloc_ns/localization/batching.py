"""Batching across the worker threads of the pipelined loop (`localized(..., batch=N)`).

One query launches many small GPU kernels: the extractor's network runs for the query's keypoints, for
its dense descriptors and for each render-and-match round's render, and the map is rendered once per
round of render-and-match and of direct alignment. With N workers, calls that arrive together with the
same shapes can run as one: the network (`Extractor._network`) on a [B,3,H,W] batch, the rasterizer on
B viewmats. `Batcher` is the meeting point: the first caller of a batch waits briefly for up to N - 1
others, runs the call once on all their inputs and hands each its rows. A call that nobody joins runs
on its own inputs unchanged (the serial loop's result); a batched one matches them to rounding (a
batched convolution may sum in another order)."""

from __future__ import annotations

import threading
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Dict, Hashable, Iterator, List, Optional, Tuple

import torch
from torch import Tensor

from ..common.device import to_device

WAIT_S = 0.002
"""How long the first call of a batch waits for others: a few kernel launches' worth, on a GPU."""


@dataclass
class _Call:
    inputs: Tuple[Tensor, ...]
    done: threading.Event = field(default_factory=threading.Event)
    result: Optional[Tuple[Tensor, ...]] = None
    error: Optional[BaseException] = None


class Batcher:
    """Runs `fn(key, *inputs)` once for concurrent calls with the same key, on their inputs concatenated
    along dim 0; every output is [B,...] and each caller gets its rows."""

    def __init__(self, fn: Callable[..., Tuple[Tensor, ...]], max_batch: int, wait_s: float = WAIT_S):
        self.fn, self.max_batch, self.wait_s = fn, max_batch, wait_s
        self.sizes: Counter = Counter()
        """Batches run, by their number of calls (bounded however long the run)."""
        self._cond = threading.Condition()
        self._open: Dict[Hashable, List[_Call]] = {}

    @property
    def mean_size(self) -> float:
        """Mean calls per batch run (0 before any)."""
        return sum(n * c for n, c in self.sizes.items()) / max(1, sum(self.sizes.values()))

    def __call__(self, key: Hashable, *inputs: Tensor) -> Tuple[Tensor, ...]:
        call = _Call(inputs)
        with self._cond:
            group = self._open.get(key)
            if group is not None:  # an open batch: join it, and wake its leader when it is full
                group.append(call)
                if len(group) >= self.max_batch:
                    del self._open[key]
                    self._cond.notify_all()
            else:
                group = [call]
                if self.max_batch > 1:
                    self._open[key] = group
                    deadline = time.monotonic() + self.wait_s
                    while self._open.get(key) is group and (left := deadline - time.monotonic()) > 0:
                        self._cond.wait(left)
                    if self._open.get(key) is group:
                        del self._open[key]
                self.sizes[len(group)] += 1
        if group[0] is not call:
            call.done.wait()
            if call.error is not None:
                raise call.error
            return call.result
        try:
            if len(group) == 1:
                call.result = self.fn(key, *inputs)
            else:
                outputs = self.fn(key, *(torch.cat(parts) for parts in zip(*(c.inputs for c in group))))
                start = 0
                for c in group:
                    n = c.inputs[0].shape[0]
                    c.result, start = tuple(o[start:start + n] for o in outputs), start + n
        except BaseException as e:
            for c in group:
                c.error = e
        for c in group[1:]:
            c.done.set()
        if call.error is not None:
            raise call.error
        return call.result


class _BatchedRenderer:
    """A map's `render` (`GaussianMap.render`) behind a Batcher: viewmats of concurrent calls with the same
    size, mode and SH degree go to the rasterizer as one batch of cameras. The batch's meta is not kept."""

    def __init__(self, model, max_batch: int, wait_s: float):
        self.device = model.device
        self.batcher = Batcher(lambda key, v, K: model.render(v, K, *key)[:2], max_batch, wait_s)

    def render(self, viewmats: Tensor, Ks: Tensor, width: int, height: int, render_mode: str = "RGB+ED",
               sh_degree: Optional[int] = None):
        # On the map's device before they meet (the copy render_gaussians would make): callers pass them
        # from either side (render-and-match a K from the host, direct alignment one on the GPU), and one
        # batch concatenates them.
        viewmats, Ks = to_device(viewmats, self.device), to_device(Ks, self.device)
        render, alpha = self.batcher((width, height, render_mode, sh_degree), viewmats, Ks)
        return render, alpha, {}


@contextmanager
def batched(localizer, max_batch: int, wait_s: float = WAIT_S) -> Iterator[List[Batcher]]:
    """For the duration, the localizer's extractor network (`Extractor.batcher`) and map renders batch
    concurrent calls, at most `max_batch` each, the first waiting `wait_s` for the others; yields their
    Batchers. Nothing changes when max_batch <= 1."""
    if max_batch <= 1:
        yield []
        return
    extractor, refiner = localizer.extractor, localizer.refiner
    extractor.batcher = Batcher(lambda key, x: extractor._network(x), max_batch, wait_s)
    batchers = [extractor.batcher]
    model = refiner.model if refiner is not None else None
    if refiner is not None:
        refiner.model = _BatchedRenderer(model, max_batch, wait_s)
        batchers.append(refiner.model.batcher)
    try:
        yield batchers
    finally:
        extractor.batcher = None
        if refiner is not None:
            refiner.model = model
