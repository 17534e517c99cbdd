"""Count the torch ops and host syncs of `ulfloc` training iterations (torch.profiler); writes JSON.

    python scripts/train_ops.py --data .data/fox8 --warmup-steps 70 --steps 20 --downscale 4 --out ops.json

On a GPU a training iteration of 3DGS is bound by the CPU's issuing of kernels (session 28: the H100
busy a fifth of the time), so the ops per iteration and the syncs that stop the CPU from running ahead
(a scalar read back: `_local_scalar_dense`; `nonzero`: boolean indexing, one-argument `where`) are what
to cut. Ops are counted at the top level (an op's own sub-ops not again) in three parts: the
rasterizer's forward (ours on a CPU, gsplat's on a GPU: a few fused kernels), the backward pass (on a
CPU mostly our rasterizer's), and the rest, which runs as on a GPU: nerfstudio's loop, the camera, the
loss, the optimiser, the strategy. Each op of the rest and each sync is attributed to its innermost
Python call site. The warm-up should pass every training view once (a view's size is remembered after
its first step).
"""

from __future__ import annotations

import collections
import time
from pathlib import Path
from typing import Dict, Optional

import torch
import tyro
from torch.autograd.profiler_util import FunctionEvent
from torch.profiler import ProfilerActivity, profile, record_function

import ulfloc_ns.render.gaussians as gaussians
from ulfloc_ns.common.results import write_json
from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
from ulfloc_ns.training import make_config, setup_trainer

RASTER = "ulfloc::rasterize"
SYNCS = ("aten::_local_scalar_dense", "aten::nonzero")
_SKIP = ("torch/nn", "torch/utils", "torch/_", "torch/autograd", "torch/functional")


def site(e: Optional[FunctionEvent]) -> str:
    """The innermost Python frame (file(line): function) above an op, torch's own modules skipped."""
    while e is not None and not (".py(" in e.name and not e.name.startswith(_SKIP)):
        e = e.cpu_parent
    return "?" if e is None else e.name.split("/work/main/")[-1]


def part(e: FunctionEvent) -> str:
    p = e.cpu_parent
    while p is not None:
        if p.name == RASTER:
            return "raster_forward"
        if p.name.startswith("autograd::engine"):
            return "backward"
        p = p.cpu_parent
    return "rest"


def count(events, steps: int) -> Dict[str, object]:
    """Per-iteration counts of top-level aten ops by part, the rest's by call site, and syncs outside
    the rasterizer's forward by (part, top-level op, call site)."""
    parts, sites, syncs = collections.Counter(), collections.Counter(), collections.Counter()
    for e in events:
        if not e.name.startswith("aten::"):
            continue
        top = e
        while top.cpu_parent is not None and top.cpu_parent.name.startswith("aten::"):
            top = top.cpu_parent
        where = part(top)
        if e is top:
            parts[where] += 1
            if where == "rest":
                sites[site(e)] += 1
        if e.name in SYNCS and where != "raster_forward":
            syncs[f"{where}: {top.name} @ {site(top)}"] += 1
    per = lambda c: {k: round(v / steps, 2) for k, v in c.most_common()}  # noqa: E731
    return {"ops_per_iteration": per(parts), "rest_by_site": per(sites), "syncs_per_iteration": per(syncs)}


def main(data: Path, warmup_steps: int = 70, steps: int = 20, downscale: int = 1, device: Optional[str] = None,
         out: Path = Path("train_ops.json"), runs: Path = Path("/tmp/ulfloc-train-ops")) -> None:
    inner = gaussians.rasterize

    def marked(*args, **kwargs):
        with record_function(RASTER):
            return inner(*args, **kwargs)

    gaussians.rasterize = marked
    parser = PosedColmapDataParserConfig(data=data, downscale_factor=downscale)
    trainer = setup_trainer(make_config(parser, runs, max_steps=warmup_steps + steps, device=device))
    iteration, seen, window = trainer.train_iteration, [0], {}

    def step(i: int):  # the profiler opens before the first profiled iteration and closes after training
        seen[0] += 1
        if seen[0] == warmup_steps + 1:
            window["prof"] = profile(activities=[ProfilerActivity.CPU], with_stack=True)
            window["prof"].__enter__()
            window["t"] = time.perf_counter()
        return iteration(i)

    trainer.train_iteration = step
    trainer.train()
    seconds = time.perf_counter() - window["t"]
    window["prof"].__exit__(None, None, None)
    report = {"data": str(data), "downscale": downscale, "device": str(trainer.pipeline.model.device),
              "warmup_steps": warmup_steps, "steps": steps, "gaussians": int(trainer.pipeline.model.num_points),
              "ms_per_iteration_profiled": 1000 * seconds / steps, **count(window["prof"].events(), steps)}
    write_json(out, report)
    print({k: report[k] for k in ("ops_per_iteration", "syncs_per_iteration", "ms_per_iteration_profiled")})


if __name__ == "__main__":
    tyro.cli(main)
