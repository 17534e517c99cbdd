"""One `rasterize(...)` call: gsplat's CUDA kernels on a GPU, our pure-torch rasterizer elsewhere.

The backend is chosen per call from the tensors' device; `ULFLOC_RASTERIZER=torch|gsplat` or the
`backend` argument overrides it.
"""

from __future__ import annotations

import os
from typing import Dict, Literal, Tuple

from torch import Tensor

from ..common.errors import UserError

Backend = Literal["auto", "gsplat", "torch"]


def resolve_backend(backend: Backend, is_cuda: bool) -> Literal["gsplat", "torch"]:
    """`auto` -> the environment's ULFLOC_RASTERIZER if set, else gsplat on CUDA and torch elsewhere."""
    if backend == "auto":
        backend = os.environ.get("ULFLOC_RASTERIZER", "auto")  # type: ignore[assignment]
    if backend == "auto":
        return "gsplat" if is_cuda else "torch"
    if backend not in ("gsplat", "torch"):
        raise UserError(f"unknown rasterizer backend {backend!r} (expected auto, gsplat or torch; see ULFLOC_RASTERIZER)")
    return backend


def rasterize(*args, backend: Backend = "auto", **kwargs) -> Tuple[Tensor, Tensor, Dict]:
    """`gsplat.rasterization` with the same arguments and outputs, on either backend."""
    means = kwargs["means"] if "means" in kwargs else args[0]
    if resolve_backend(backend, means.is_cuda) == "gsplat":
        from gsplat import rasterization
    else:
        from .torch_rasterizer import rasterization
    return rasterization(*args, **kwargs)
