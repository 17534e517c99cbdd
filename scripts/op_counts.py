"""Count the torch ops and host syncs of `ulfloc` training iterations or localized queries; writes JSON.

    python scripts/op_counts.py train --data .data/fox8 --warmup-steps 70 --steps 20 --downscale 4 --out ops.json
    python scripts/op_counts.py localize --config RUN/config.yml [--landmarks FILE] --out ops.json

On a GPU a training iteration of 3DGS is bound by the CPU's issuing of kernels (session 28: the H100
busy a fifth of the time), and the pipelined query loop's workers share one GIL to issue theirs, so
the ops per iteration or query and the syncs that stop a thread from running ahead (a scalar read back:
`_local_scalar_dense`; `nonzero`: boolean indexing, one-argument `where`) are what to cut. Ops are
counted at the top level (an op's own sub-ops not again, torch.profiler) in parts: the rasterizer's
forward (ours on a CPU, gsplat's few fused kernels on a GPU), in training the backward pass (on a CPU
mostly our rasterizer's), and the rest, which runs as on a GPU. Each op of the rest and each sync is
attributed to its innermost Python call site. Copies between host and device, which wait too, are not
counted (on a CPU they are no copies), and a CPU's `linalg_inv_ex` reads a scalar that CUDA's does not.
On CUDA the profile also holds the GPU's kernels and the CUDA calls: the kernel time per iteration or
query and the CPU's time in calls that wait for the GPU (each sync, copies included, with its call
site), so that a GPU run says what the syncs cost. The training warm-up should pass every training view once
(a view's size is remembered after its first step); `localize` warms up on the first test query and
counts the others (the matching's blocks, `common.blocks`, are the same size on every device).
"""

from __future__ import annotations

import collections
import time
from pathlib import Path
from typing import Dict, Optional

import torch
import tyro
from torch.autograd import DeviceType
from torch.autograd.profiler_util import FunctionEvent
from torch.profiler import ProfilerActivity, profile, record_function

import ulfloc_ns.render.gaussians as gaussians
from ulfloc_ns.common.results import write_json
from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
from ulfloc_ns.training import make_config, setup_trainer

RASTER = "ulfloc::rasterize"
SYNCS = ("aten::_local_scalar_dense", "aten::nonzero")
WAITS = ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaEventSynchronize", "cudaMemcpy")
_SKIP = ("torch/nn", "torch/utils", "torch/_", "torch/autograd", "torch/functional")


def site(e: Optional[FunctionEvent]) -> str:
    """The innermost Python frame (file(line): function) above an op, torch's own modules skipped."""
    while e is not None and not (".py(" in e.name and not e.name.startswith(_SKIP)):
        e = e.cpu_parent
    return "?" if e is None else e.name.replace(f"{Path.cwd()}/", "")


def part(e: FunctionEvent) -> str:
    p = e.cpu_parent
    while p is not None:
        if p.name == RASTER:
            return "raster_forward"
        if p.name.startswith("autograd::engine"):
            return "backward"
        p = p.cpu_parent
    return "rest"


def count(events, n: int, unit: str) -> Dict[str, object]:
    """Counts per `unit` (n of them) of top-level aten ops by part, the rest's by call site and by op, and
    syncs outside the rasterizer's forward by (part, top-level op, call site). The ops by name stay
    readable where the profiler records no Python frames (session 34's H200, Python 3.12: every site "?")."""
    parts, sites, ops, syncs = collections.Counter(), collections.Counter(), collections.Counter(), collections.Counter()
    for e in events:
        if not e.name.startswith("aten::"):
            continue
        top = _top_op(e)
        where = part(top)
        if e is top:
            parts[where] += 1
            if where == "rest":
                sites[site(e)] += 1
                ops[e.name] += 1
        if e.name in SYNCS and where != "raster_forward":
            syncs[f"{where}: {top.name} @ {site(top)}"] += 1
    per = lambda c: {k: round(v / n, 2) for k, v in c.most_common()}  # noqa: E731
    return {f"ops_per_{unit}": per(parts), "rest_by_site": per(sites), "rest_by_op": per(ops),
            f"syncs_per_{unit}": per(syncs)}


def _top_op(e: FunctionEvent) -> FunctionEvent:
    """The outermost aten op around e (e itself when it is one and not called by another)."""
    top = e
    while top.cpu_parent is not None and top.cpu_parent.name.startswith("aten::"):
        top = top.cpu_parent
    return top


def gpu_times(events, n: int, unit: str) -> Dict[str, object]:
    """On CUDA, per `unit`: the GPU's kernel time and the CPU's time in CUDA calls that wait for the GPU
    (synchronisations, copies) by (part, call, the top-level aten op it is in, call site), including the
    rasterizer's forward (gsplat's kernels sync too), in ms: how much of a step the CPU spends waiting and
    where."""
    kernels, waits = 0.0, collections.Counter()
    for e in events:
        if e.device_type == DeviceType.CUDA:
            kernels += e.time_range.elapsed_us()
        elif e.name.startswith(WAITS):
            op = e.cpu_parent if e.cpu_parent is not None and e.cpu_parent.name.startswith("aten::") else None
            waits[f"{part(e)}: {e.name}{f' in {_top_op(op).name}' if op else ''} @ {site(e)}"] += e.time_range.elapsed_us()
    ms = lambda us: round(us / 1000 / n, 3)  # noqa: E731
    return {f"gpu_kernel_ms_per_{unit}": ms(kernels), f"wait_ms_per_{unit}": ms(sum(waits.values())),
            f"waits_ms_per_{unit}": {k: ms(v) for k, v in waits.most_common()}}


def _marked_rasterizer() -> None:
    """Every render inside a profiler range named RASTER, to tell its ops from the rest."""
    inner = gaussians.rasterize

    def marked(*args, **kwargs):
        with record_function(RASTER):
            return inner(*args, **kwargs)

    gaussians.rasterize = marked


def train(data: Path, warmup_steps: int = 70, steps: int = 20, downscale: int = 1, device: Optional[str] = None,
          out: Path = Path("train_ops.json"), runs: Path = Path("/tmp/ulfloc-train-ops")) -> None:
    """Training iterations of `ulfloc` on a posed COLMAP scene (`posed-colmap-data`)."""
    _marked_rasterizer()
    parser = PosedColmapDataParserConfig(data=data, downscale_factor=downscale)
    trainer = setup_trainer(make_config(parser, runs, max_steps=warmup_steps + steps, device=device))
    iteration, seen, window = trainer.train_iteration, [0], {}

    def step(i: int):  # the profiler opens before the first profiled iteration and closes after training
        seen[0] += 1
        if seen[0] == warmup_steps + 1:
            window["prof"] = profile(activities=_activities(), with_stack=True)
            window["prof"].__enter__()
            window["t"] = time.perf_counter()
        return iteration(i)

    trainer.train_iteration = step
    trainer.train()
    seconds = time.perf_counter() - window["t"]
    window["prof"].__exit__(None, None, None)
    report = {"data": str(data), "downscale": downscale, "device": str(trainer.pipeline.model.device),
              "warmup_steps": warmup_steps, "steps": steps, "gaussians": int(trainer.pipeline.model.num_points),
              "ms_per_iteration_profiled": 1000 * seconds / steps, **_counts(window["prof"].events(), steps, "iteration")}
    _write(out, report)


def localize(config: Path, landmarks: Optional[Path] = None, queries: int = 8, out: Path = Path("localize_ops.json")) -> None:
    """The run's test queries, one at a time (`Localizer.localize`, ns-localize's defaults); landmarks
    by default the run's landmarks.pt."""
    from ulfloc_ns.loading import load_map
    from ulfloc_ns.localization.localizer import Localizer
    from ulfloc_ns.localization.queries import split_queries

    _marked_rasterizer()
    tm = load_map(config)
    loc = Localizer.from_map(tm, landmarks or config.parent / "landmarks.pt")
    test = split_queries(tm.split_outputs("test"))[: queries + 1]
    loc.localize(test[0])
    with profile(activities=_activities(), with_stack=True) as prof:
        t = time.perf_counter()
        results = [loc.localize(q) for q in test[1:]]
        seconds = time.perf_counter() - t
    report = {"config": str(config), "device": str(tm.model.device), "queries": len(results),
              "localized": sum(r.success for r in results), "ms_per_query_profiled": 1000 * seconds / len(results),
              **_counts(prof.events(), len(results), "query")}
    _write(out, report)


def _activities() -> list:
    return [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])


def _counts(events, n: int, unit: str) -> Dict[str, object]:
    return {**count(events, n, unit), **(gpu_times(events, n, unit) if torch.cuda.is_available() else {})}


def _write(out: Path, report: dict) -> None:
    write_json(out, report)
    print({k: v for k, v in report.items() if k.startswith(("ops_per", "syncs_per", "ms_per", "gpu_kernel", "wait"))})


if __name__ == "__main__":
    tyro.extras.subcommand_cli_from_dict({"train": train, "localize": localize})
