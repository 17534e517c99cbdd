"""Host-to-device copies that do not wait for the GPU.

PyTorch copies pageable host memory to a GPU with a synchronisation of the current stream, so every
`.to("cuda")` of a freshly made CPU tensor (a query image, a pose, a scale factor) waits for all the
work queued before it: with the pipelined loop's workers sharing one stream, for theirs too. From
pinned memory the copy is queued like a kernel.
"""

from __future__ import annotations

from typing import Sequence, Union

import torch
from torch import Tensor


def to_device(x: Tensor, device: Union[str, torch.device]) -> Tensor:
    """`x.to(device)`; a CPU tensor going to a GPU through a pinned copy, queued without waiting (the
    caching host allocator keeps the pinned block until the copy has run)."""
    device = torch.device(device)
    if device.type != "cuda" or x.device.type != "cpu":
        return x.to(device)
    return x.pin_memory().to(device, non_blocking=True)


def small_tensor(values: Sequence[float], like: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """`torch.tensor(values, dtype, device=like.device)` through `to_device`."""
    return to_device(torch.tensor(values, dtype=dtype), like.device)
