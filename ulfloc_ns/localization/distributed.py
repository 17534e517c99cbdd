"""torchrun support: which queries this process takes, and the few exchanges between processes.

`ns-localize localize` launched by `torchrun --nproc-per-node N` (or with the multi-node arguments)
gives process `rank` the queries i with i % world_size == rank. The processes exchange only a barrier
and their query names, never tensors, so the group is gloo (CPU) whatever the GPUs, with a long
timeout: one process may finish its shard long after another.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta
from typing import List, Optional, Tuple

import torch.distributed as dist


@dataclass(frozen=True)
class Shard:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> "Shard":
        """The shard torchrun's variables describe (world size 1 without torchrun); joins the group."""
        shard = cls(int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
                    int(os.environ.get("LOCAL_RANK", 0)))
        if shard.world_size > 1 and not dist.is_initialized():
            dist.init_process_group("gloo", timeout=timedelta(hours=24))
        return shard

    def takes(self, index: int) -> bool:
        return index % self.world_size == self.rank

    def gather_order(self, order: List[Tuple[int, str]]) -> Optional[List[str]]:
        """Waits for every process; rank 0 gets all query names in the order of the full list."""
        if self.world_size == 1:
            return [name for _, name in order]
        parts = [None] * self.world_size if self.rank == 0 else None
        dist.gather_object(order, parts, dst=0)
        return [name for _, name in sorted(sum(parts, []))] if self.rank == 0 else None

    def close(self) -> None:
        if self.world_size > 1 and dist.is_initialized():
            dist.destroy_process_group()
