"""torchrun support: which queries this process takes, and the few exchanges between processes.

`ns-localize localize` launched by `torchrun --nproc-per-node N` (or with the multi-node arguments)
gives process `rank` the queries i with i % world_size == rank. The processes exchange only a barrier
and their query names, never tensors, so the group is gloo (CPU) whatever the GPUs, with a long
timeout: one process may finish its shard long after another. More processes than GPUs share them
(process r on GPU r % count): several processes on one GPU run their Python, and so their small torch
ops, without one interpreter lock between them. `launch` starts such a group without torchrun
(`ns-localize localize --processes N`).
"""

from __future__ import annotations

import os
import socket
import sys
from dataclasses import dataclass
from datetime import timedelta
from typing import Callable, List, Optional, Tuple

import cv2
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from ..common.errors import EXIT_CODE, reported


PROCESSES_PER_GPU = 4
"""`--processes`'s default per GPU for long query lists: on an H200 host (session 34, fox x2, 4 workers
each, ns-localize's defaults; 64 queries with 1 process, 256 with more) 1 / 2 / 4 processes gave 17.1 /
28.8 / 32.5 queries/s, the paper's pipeline 31.9 / 79.9 / 86.1, poses the same."""
GIB_PER_PROCESS = 4
"""GPU memory that `--processes`'s default leaves each process: nvidia-smi grew by 2.8 GB a process from 2
to 4 processes (session 34: its CUDA context, map, buffers and PyTorch's cache of blocks), so a 12 GB
GPU gets 2, a 16 GB one 3, 24 GB and more PROCESSES_PER_GPU."""
MIN_QUERIES_FOR_PROCESSES = 500
"""Queries left to localize from which `--processes` defaults to more than 1: each process imports torch
and nerfstudio, loads the map and fills its own cache of reference-view features (2 processes added 2.5 to
11 s to the demo's wall on a 2-core CPU, by its load), which 17 -> 32 queries/s repays after 90 to 400
queries."""


def default_processes(queries_left: int, device: Optional[str]) -> int:
    """`--processes`'s default: PROCESSES_PER_GPU per GPU (all on `device` when one is named), fewer where
    the smallest GPU has less than GIB_PER_PROCESS for each, at most one per 4 CPU cores (each runs 4
    workers and their readers), for at least MIN_QUERIES_FOR_PROCESSES queries on CUDA outside torchrun;
    else 1. It reads the GPUs' properties and allocates nothing, so that this process holds no GPU memory
    while its children run (not checked on a GPU)."""
    cuda = torch.cuda.is_available() and (device is None or device.startswith("cuda"))
    if not cuda or "WORLD_SIZE" in os.environ or queries_left < MIN_QUERIES_FOR_PROCESSES:
        return 1
    gpus = [torch.device(device).index or 0] if device is not None else list(range(torch.cuda.device_count()))
    memory = min(torch.cuda.get_device_properties(i).total_memory for i in gpus)
    per_gpu = max(1, min(PROCESSES_PER_GPU, memory // (GIB_PER_PROCESS << 30)))
    return max(1, min(per_gpu * len(gpus), (os.cpu_count() or 1) // 4))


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

    def device(self) -> str:
        """This process's torch device: GPU local_rank modulo the GPUs there are, else the CPU."""
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        return f"cuda:{self.local_rank % count}" if count else "cpu"

    def barrier(self) -> None:
        """Waits for every process (for one start of the clock)."""
        if self.world_size > 1:
            dist.barrier()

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


def launch(processes: int, fn: Callable[..., object], *args) -> None:
    """fn(*args) in `processes` new processes grouped as torchrun's local ranks would be (RANK = LOCAL_RANK,
    WORLD_SIZE, a rendezvous on a free local port), each with its share of this process's torch threads
    and of OpenCV's (SIFT of the reference views, undistortion);
    returns when all have ended. A process that stops on a UserError has printed its one line: this one then
    exits with the same status."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    threads = max(1, torch.get_num_threads() // processes)  # processes x threads = this process's threads (the cores)
    try:
        mp.start_processes(_launched, (processes, port, threads, fn, args), nprocs=processes, join=True,
                           start_method="spawn")
    except mp.ProcessExitedException as e:
        if e.exit_code == EXIT_CODE:
            sys.exit(EXIT_CODE)
        raise


def _launched(rank: int, world: int, port: int, threads: int, fn: Callable[..., object], args: tuple) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    with reported("ns-localize"):
        fn(*args)
