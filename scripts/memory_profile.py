"""Where a localizing process's GPU memory goes at its peak, and what the matching's block size costs
and saves; writes JSON.

    python scripts/memory_profile.py --config RUN/config.yml --landmarks LANDMARKS.pt --out memory.json

#15's target is 2 GB of peak allocated memory for one GPU's localization, which `--processes` shares
among 4 processes of 4 workers (session 34, H200: 2,233 MiB together). In one process with `workers`
workers (ns-localize's defaults otherwise), on the test split repeated to `queries`, after a warm-up on
each distinct photo:
1. for each block size of `common.blocks` (log2 of the elements, alternated `repeats` times): queries
   per second, peak allocated memory (also above what the map and the localizer hold), the GPU's busy
   fraction, and the poses' largest difference from the first run's;
2. one more run of `record_queries` at the default block size with the CUDA caching allocator's history
   recorded (Python stacks; a query allocates thousands of blocks), replayed to the moment of the most
   allocated memory: the blocks live then, summed by the innermost frame of this package that allocated
   them, and by their innermost frame of any file.
"""

from __future__ import annotations

import collections
import time
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import tyro

import ulfloc_ns.common.blocks as blocks
from ulfloc_ns.common.results import write_json

MIB = 2**20


def _site(frame: dict) -> str:
    name = frame["filename"]
    return f"{name[name.rfind('ulfloc_ns/'):] if 'ulfloc_ns/' in name else Path(name).name}:{frame['line']}({frame['name']})"


def live_at_peak(trace: List[dict]) -> Tuple[int, Dict[str, int], Dict[str, int]]:
    """The most bytes allocated at once over a CUDA allocator trace (`torch.cuda.memory._snapshot()`'s
    device_traces[d]: alloc / free_requested events; a block counts from its alloc to its free request,
    as torch.cuda.memory_allocated counts it) and the blocks live then, in bytes by the innermost
    frame of this package and by the innermost frame (frames innermost first)."""
    total, peak, at = 0, 0, -1
    live: Dict[int, dict] = {}
    for i, e in enumerate(trace):
        if e["action"] == "alloc":
            live[e["addr"]] = e
            total += e["size"]
        elif e["action"] == "free_requested" and e["addr"] in live:  # blocks from before the recording: unknown
            total -= live.pop(e["addr"])["size"]
        if total > peak:
            peak, at = total, i
    live = {}
    for e in trace[: at + 1]:
        if e["action"] == "alloc":
            live[e["addr"]] = e
        elif e["action"] == "free_requested":
            live.pop(e["addr"], None)
    ours, inner = collections.Counter(), collections.Counter()
    for e in live.values():
        frames = e.get("frames") or []
        own = next((f for f in frames if "ulfloc_ns/" in f["filename"]), None)
        ours[_site(own) if own else "?"] += e["size"]
        inner[_site(frames[0]) if frames else "?"] += e["size"]
    return peak, dict(ours), dict(inner)


def _mib(counts: Dict[str, int], top: int = 30) -> Dict[str, float]:
    return {k: round(v / MIB, 2) for k, v in sorted(counts.items(), key=lambda kv: -kv[1])[:top]}


def main(config: Path, landmarks: Optional[Path] = None, workers: int = 4, queries: int = 64,
         block_log2: Tuple[int, ...] = (21, 22, 23), repeats: int = 2, record_queries: int = 16,
         out: Path = Path("memory.json")) -> None:
    """See the module's docstring; landmarks by default the run's landmarks.pt."""
    from ulfloc_ns.loading import load_map
    from ulfloc_ns.localization.localizer import Localizer
    from ulfloc_ns.localization.queries import split_queries
    from ulfloc_ns.localization.run import localized

    from benchmark import GpuMemory, repeated_queries

    if not torch.cuda.is_available():
        raise SystemExit("memory_profile.py measures the CUDA allocator: run it on a GPU")
    tm = load_map(config)
    loc = Localizer.from_map(tm, landmarks or config.parent / "landmarks.pt")
    test = repeated_queries(tm, queries)
    for q in split_queries(tm.split_outputs("test")):  # the reference views' cache filled, CUDA's kernels loaded
        loc.localize(q)
    default = blocks.BLOCK

    def run(queries: list) -> Tuple[dict, list]:
        with GpuMemory("cuda") as mem:
            t = time.perf_counter()
            results = list(localized(loc, queries, workers))
        seconds = time.perf_counter() - t  # GpuMemory's exit waited for the GPU
        m = mem.report()
        return {"queries": len(queries), "queries_per_second": len(queries) / seconds, **m,
                "peak_above_start_mib": m["peak_allocated_mib"] - m["allocated_at_start_mib"],
                "localized": sum(r.success for r in results)}, [r.pose_w2c for r in results]

    sweep, first = [], None
    for _ in range(repeats):
        for log2 in block_log2:
            blocks.BLOCK = 1 << log2
            stats, poses = run(test)
            first = first if first is not None else poses
            diff = [float(np.abs(p - q).max()) for p, q in zip(poses, first) if p is not None and q is not None]
            sweep.append({"block_log2": log2, **stats, "max_pose_difference": max(diff, default=0.0)})
            print(sweep[-1])
    blocks.BLOCK = default
    torch.cuda.memory._record_memory_history(enabled="all", context="alloc", stacks="python", max_entries=2_000_000)
    recorded, _ = run(test[:record_queries])
    snapshot = torch.cuda.memory._snapshot()
    torch.cuda.memory._record_memory_history(enabled=None)
    trace = snapshot["device_traces"][torch.cuda.current_device()]
    peak, ours, inner = live_at_peak(trace)
    report = {"config": str(config), "device": torch.cuda.get_device_name(), "workers": workers, "queries": len(test),
              "map_gaussians": int(tm.model.num_points), "default_block_log2": int(np.log2(default)), "sweep": sweep,
              "recorded": {**recorded, "block_log2": int(np.log2(default)), "trace_events": len(trace),
                           "peak_recorded_mib": peak / MIB, "live_at_peak_by_package_frame_mib": _mib(ours),
                           "live_at_peak_by_innermost_frame_mib": _mib(inner)}}
    write_json(out, report)
    print({k: v for k, v in report["recorded"].items() if not isinstance(v, dict)})


if __name__ == "__main__":
    tyro.cli(main)
