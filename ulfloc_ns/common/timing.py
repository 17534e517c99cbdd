"""Seconds per named step of one query (read, extract, match, pnp, render, align), summed over repeats and
over threads (the turns' PnPs overlap the next turn's extraction: their steps can add up to more than the total).

On a GPU, work is queued asynchronously: a step is charged for what it waits for, so the time of kernels
shows up in the step that first needs their results (a `.cpu()` copy, a PnP). Totals are exact.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from typing import Dict, Iterator


class Stopwatch:
    def __init__(self) -> None:
        self.seconds: Dict[str, float] = {}
        self._lock = threading.Lock()

    @contextmanager
    def __call__(self, step: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            with self._lock:
                self.seconds[step] = self.seconds.get(step, 0.0) + time.perf_counter() - t0
