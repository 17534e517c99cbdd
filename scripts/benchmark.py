"""Benchmark one scene: train `ulfloc`, build landmarks, localize the query split, with the paper's
ablations on the same map, the feature-consistency diagnostic and the pycolmap peer. Writes
`bench.json` and `bench.md` into --out.

    python scripts/benchmark.py --out bench/fox --steps 30000 --scene-units posed-colmap-data --data .data/fox2
    python scripts/benchmark.py --out bench/fox --stages peer posed-colmap-data --data .data/fox2

Every stage (and every ablation variant) is stored in bench.json as soon as it finishes and skipped
when the script runs again with the same --out, so an interrupted run resumes. Training leaves its run
in --out/runs; `--stages` picks what runs (the peer needs no GPU and no trained map).
"""

from __future__ import annotations

import gc
import json
import shutil
import subprocess
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Tuple, TypeVar, Union

import torch
import tyro
from typing_extensions import Annotated

from ulfloc_ns.common.results import write_json
from ulfloc_ns.dataparsers.cambridge import CambridgeDataParserConfig
from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
from ulfloc_ns.dataparsers.rgbd_scenes import SevenScenesDataParserConfig, TwelveScenesDataParserConfig
from ulfloc_ns.localization.align import AlignConfig
from ulfloc_ns.localization.references import ReferenceConfig, References
from ulfloc_ns.localization.refine import RefineConfig

Stage = Literal["train", "landmarks", "localize", "consistency", "peer", "throughput", "train-speed"]
Parser = Union[  # tyro subcommands, named as in ns-train
    Annotated[PosedColmapDataParserConfig, tyro.conf.subcommand("posed-colmap-data")],
    Annotated[SevenScenesDataParserConfig, tyro.conf.subcommand("sevenscenes-data")],
    Annotated[TwelveScenesDataParserConfig, tyro.conf.subcommand("twelvescenes-data")],
    Annotated[CambridgeDataParserConfig, tyro.conf.subcommand("cambridge-data")],
]
# name -> (sampling, fusion); the first is the method, the others are the paper's ablations.
LANDMARK_VARIANTS = {"kc-gwff": ("kc", "gwff"), "random-gwff": ("random", "gwff"), "fps-gwff": ("fps", "gwff"),
                     "kc-mean": ("kc", "mean")}
# name -> (landmark variant, render-and-match rounds, LGCV, direct-alignment rounds, training views of the
# reference-view refinement); the first is the method with ns-localize's defaults, "paper" the paper's pipeline
# (1 round, nothing after it); the ablations change one thing of the method each.
_ROUNDS, _ALIGN, _VIEWS = RefineConfig().iters, AlignConfig().rounds, ReferenceConfig().views
LOCALIZE_VARIANTS = {"ulfloc": ("kc-gwff", _ROUNDS, True, _ALIGN, _VIEWS), "paper": ("kc-gwff", 1, True, 0, 0),
                     "no-references": ("kc-gwff", _ROUNDS, True, _ALIGN, 0),
                     "no-align": ("kc-gwff", _ROUNDS, True, 0, _VIEWS),
                     "coarse-references": ("kc-gwff", 0, True, 0, _VIEWS),
                     "align-only": ("kc-gwff", 0, True, _ALIGN, 0), "coarse-only": ("kc-gwff", 0, True, 0, 0),
                     "paper-iters-3": ("kc-gwff", 3, True, 0, 0), "no-lgcv": ("kc-gwff", _ROUNDS, False, _ALIGN, _VIEWS),
                     "random-gwff": ("random-gwff", _ROUNDS, True, _ALIGN, _VIEWS),
                     "fps-gwff": ("fps-gwff", _ROUNDS, True, _ALIGN, _VIEWS),
                     "kc-mean": ("kc-mean", _ROUNDS, True, _ALIGN, _VIEWS)}


@dataclass
class Benchmark:
    dataparser: Parser
    out: Path = Path("bench")
    steps: int = 30000
    rasterize_mode: Optional[Literal["classic", "antialiased"]] = None
    """train stage: the map's rasterize mode (default: ulfloc's, antialiased); classic is splatfacto's."""
    stages: Tuple[Stage, ...] = ("train", "landmarks", "localize", "consistency", "peer")
    variants: Tuple[str, ...] = tuple(LOCALIZE_VARIANTS)
    """Localization variants to run (see LOCALIZE_VARIANTS; the first is ns-localize's defaults); their
    landmark variants are built."""
    thresholds: Literal["indoor", "outdoor"] = "indoor"
    scene_units: bool = False
    """Translations in scene units (datasets without metric scale) instead of cm."""
    num_landmarks: int = 20000
    throughput_queries: int = 64
    """throughput stage: the query split repeated to this many queries."""
    throughput_rounds: Tuple[int, ...] = (0, 1, 3)
    """throughput stage: render-and-match rounds to measure (direct alignment as ns-localize's default)."""
    throughput_workers: Tuple[int, ...] = (1, 4, 16)
    """throughput stage: queries in flight (ns-localize --workers); 1 is the serial loop."""
    throughput_processes: Tuple[int, ...] = (2, 3, 4)
    """throughput stage: processes sharing the GPU (torchrun's shards, `--throughput-process-workers`
    workers each): their Python runs without one interpreter lock between them."""
    throughput_process_workers: int = 4
    """throughput stage: workers of each process of the `throughput_processes` runs."""
    throughput_process_configs: Tuple[str, ...] = ("paper", "rounds1")
    """throughput stage: the configurations run by `throughput_processes` (each run starts its processes,
    which load the map: seconds of a GPU session)."""
    throughput_process_queries: int = 256
    """throughput stage: queries of a `throughput_processes` run (the split repeated; its first
    `throughput_queries` are compared with the serial loop's): enough that every process's start and end
    are a small part of its time."""
    throughput_paper: bool = True
    """throughput stage: also the paper's pipeline (one render-and-match round, nothing after it), the
    configuration of #15's first measurement and its 30 queries/s target."""
    speed_steps: int = 3000
    """train-speed stage: iterations of each of SPEED_METHODS, trained one after the other."""
    speed_profile_steps: int = 300
    """train-speed stage: iterations of a second, profiled run of each method (its busiest functions go
    into bench.json, so that one GPU run says where a difference comes from)."""
    cache_dir: Optional[Path] = None
    device: str = field(default_factory=lambda: "cuda" if torch.cuda.is_available() else "cpu")


class GpuMemory:
    """Peak GPU memory over a block: torch's allocator peak (and what it held at the start: what earlier
    blocks left alive) and nvidia-smi's device-wide reading."""

    def __init__(self, device: str):
        self.cuda = device.startswith("cuda")
        self.peak_smi: Optional[int] = None
        self.busy: List[float] = []  # nvidia-smi's utilization.gpu samples: the fraction of time a kernel ran

    def __enter__(self) -> "GpuMemory":
        if not self.cuda:
            return self
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        self.baseline = torch.cuda.memory_allocated()
        try:
            self.proc = subprocess.Popen(["nvidia-smi", "--query-gpu=memory.used,utilization.gpu",
                                          "--format=csv,noheader,nounits", "-lms", "200"], stdout=subprocess.PIPE, text=True)
            self.thread = threading.Thread(target=self._read, daemon=True)
            self.thread.start()
        except FileNotFoundError:
            self.proc = None
        return self

    def _read(self) -> None:
        for line in self.proc.stdout:
            fields = [f.strip() for f in line.split(",")]
            if len(fields) == 2 and all(f.isdigit() for f in fields):
                self.peak_smi = max(self.peak_smi or 0, int(fields[0]))
                self.busy.append(int(fields[1]) / 100)

    def __exit__(self, *exc) -> None:
        if self.cuda:
            torch.cuda.synchronize()
            if self.proc is not None:
                self.proc.terminate()
                self.thread.join(timeout=2)

    def report(self) -> Dict[str, Optional[float]]:
        if not self.cuda:
            return {}
        return {"peak_allocated_mib": torch.cuda.max_memory_allocated() / 2**20, "peak_nvidia_smi_mib": self.peak_smi,
                "allocated_at_start_mib": self.baseline / 2**20,
                "gpu_busy_fraction": sum(self.busy) / len(self.busy) if self.busy else None}


T = TypeVar("T")


def attempt(res: "Results", keys: Tuple[str, ...], record: dict, fn: Callable[[], T]) -> Optional[T]:
    """fn()'s result; or, when it raises, None, with `record` and the error put into bench.json under
    `keys`: one failing run (out of GPU memory, a bug on a path never run on a GPU) must not cost a GPU
    session the runs after it."""
    try:
        return fn()
    except Exception as e:
        print(f"{' '.join(keys)}: {type(e).__name__}: {e}")
        res.put({**record, "error": f"{type(e).__name__}: {e}"}, *keys)
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        return None


def timed(device: str, fn: Callable[[], dict]) -> dict:
    with GpuMemory(device) as mem:
        t0 = time.perf_counter()
        out = fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        out["seconds"] = time.perf_counter() - t0
    out.update(mem.report())
    return out


class Results:
    """bench.json, rewritten whole after every finished stage."""

    def __init__(self, path: Path):
        self.path = path
        self.data: dict = json.loads(path.read_text()) if path.is_file() else {}

    def get(self, *keys: str):
        d = self.data
        for k in keys:
            if not isinstance(d, dict) or k not in d:
                return None
            d = d[k]
        return d

    def put(self, value, *keys: str) -> None:
        d = self.data
        for k in keys[:-1]:
            d = d.setdefault(k, {})
        d[keys[-1]] = value
        write_json(self.path, self.data)


def train_clocked(trainer) -> Dict[str, float]:
    """`trainer.train()` timed whole (`loop_seconds`: with the first iterations' CUDA warm-up, splatfacto's
    torch.compile and the last checkpoint) and over its last 90 % of iterations
    (`steady_ms_per_iteration`, the GPU synchronised at both marks): short runs differ by those fixed
    costs otherwise."""
    total = trainer.config.max_num_iterations
    skip, marks = max(1, total // 10), {}
    inner = trainer.train_iteration

    def train_iteration(step: int):
        out = inner(step)
        done = step - trainer._start_step + 1
        if done in (skip, total):
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            marks[done] = time.perf_counter()
        return out

    trainer.train_iteration = train_iteration  # the loop calls it through the instance
    t0 = time.perf_counter()
    trainer.train()
    out = {"loop_seconds": time.perf_counter() - t0}
    if total > skip and len(marks) == 2:
        out["steady_ms_per_iteration"] = 1000 * (marks[total] - marks[skip]) / (total - skip)
    return out


def stage_train(b: Benchmark, res: Results) -> None:
    from ulfloc_ns.evaluation.render_metrics import split_psnr
    from ulfloc_ns.loading import TrainedMap
    from ulfloc_ns.training import make_config, setup_trainer

    cfg = make_config(b.dataparser, b.out / "runs", max_steps=b.steps, device=b.device)
    if b.rasterize_mode is not None:
        cfg.pipeline.model.rasterize_mode = b.rasterize_mode

    def run() -> dict:
        trainer = setup_trainer(cfg)
        clock = train_clocked(trainer)
        return {"train_loop_seconds": clock.pop("loop_seconds"), **clock, "map": TrainedMap.from_pipeline(cfg, trainer.pipeline)}

    out = timed(b.device, run)
    tm = out.pop("map")
    out.update(config=str(cfg.get_base_dir() / "config.yml"), steps=b.steps,
               ms_per_iteration=1000 * out["train_loop_seconds"] / b.steps, gaussians=int(tm.model.num_points))
    # The map is recorded before its PSNR, which may fail: a GPU session's later runs resume from it.
    res.put(out, "train")
    psnr = attempt(res, ("train", "psnr"), {}, lambda: {s: split_psnr(tm, s) for s in ("test", "train")})
    if psnr is not None:
        res.put({**out, "psnr_test": psnr["test"], "psnr_train": psnr["train"]}, "train")
    del tm
    if b.device.startswith("cuda"):
        torch.cuda.empty_cache()


def stage_landmarks(b: Benchmark, res: Results, tm) -> None:
    from ulfloc_ns.landmarks.build import LandmarkConfig, build_landmarks

    needed = ["kc-gwff"] + [LOCALIZE_VARIANTS[v][0] for v in b.variants]  # K.C. first: the others take its count
    variants = {k: v for k, v in LANDMARK_VARIANTS.items() if k in needed}
    for name, (sampling, fusion) in variants.items():
        path = b.out / "landmarks" / f"{name}.pt"
        if res.get("landmarks", name) is not None and path.is_file():
            continue
        # Random and farthest-point sampling get as many landmarks as K.C. kept, for a like-for-like ablation.
        count = b.num_landmarks if sampling == "kc" else res.get("landmarks", "kc-gwff", "landmarks") or b.num_landmarks
        cfg = LandmarkConfig(sampling=sampling, fusion=fusion, num_landmarks=count)

        def run() -> dict:
            lm = build_landmarks(tm, cfg, b.device)
            lm.save(path)
            return {"landmarks": len(lm), "file": str(path)}

        res.put(timed(b.device, run), "landmarks", name)


def variant_config(name: str):
    """ns-localize's settings for a LOCALIZE_VARIANTS entry (its landmark variant aside)."""
    from ulfloc_ns.localization.localizer import LocalizeConfig

    _, iters, use_lgcv, align_rounds, views = LOCALIZE_VARIANTS[name]
    cfg = LocalizeConfig()
    cfg.refine.iters, cfg.refine.dense.use_lgcv, cfg.refine.align.rounds = iters, use_lgcv, align_rounds
    cfg.refine.references.views = views
    return cfg


def stage_localize(b: Benchmark, res: Results, tm) -> None:
    from ulfloc_ns.features import load_extractor
    from ulfloc_ns.landmarks.io import Landmarks
    from ulfloc_ns.localization.localizer import Localizer
    from ulfloc_ns.localization.queries import split_queries
    from ulfloc_ns.localization.run import describe_run, run_queries

    queries = split_queries(tm.split_outputs("test"))
    extractors = {}  # one per feature type: every variant uses the same weights
    variants = {k: LOCALIZE_VARIANTS[k] for k in b.variants}
    for name, (lm_name, iters, use_lgcv, align_rounds, views) in variants.items():
        if res.get("localize", name) is not None:
            continue
        lm = Landmarks.load(b.out / "landmarks" / f"{lm_name}.pt")
        cfg = variant_config(name)
        features = lm.info.get("features", "xfeat")
        described = dict(landmarks=lm_name, refine_iters=iters, lgcv=use_lgcv, align_rounds=align_rounds, reference_views=views)

        def run() -> dict:
            if features not in extractors:
                extractors[features] = load_extractor(features, cfg.num_keypoints, device=b.device)
            loc = Localizer(lm, extractors[features], cfg, tm.model, tm.frame,
                            references=References.of_map(tm, cfg.refine.references, b.device))
            loc.localize(queries[0])  # warm-up (kernels, cuDNN autotuning) outside the timing
            out_dir = b.out / "loc" / name
            path = b.out / "landmarks" / f"{lm_name}.pt"
            run_info = describe_run(asdict(cfg), Path(res.get("train", "config")), tm.checkpoint, tm.step, path,
                                    {"split": "test"})
            return timed(b.device, lambda: run_queries(loc, queries, out_dir, run_info, b.thresholds, b.scene_units))

        summary = attempt(res, ("localize", name), described, run)
        if summary is None:
            continue
        summary["queries_per_second"] = len(queries) / summary["seconds"]
        res.put({**summary, **described}, "localize", name)


def stage_throughput(b: Benchmark, res: Results, tm) -> None:
    """Queries per second of the pipelined loop (`localized`) by render-and-match rounds and workers, on
    the query split repeated to `throughput_queries`, with peak GPU memory, the GPU's busy fraction and
    the pose differences from the serial loop's; on a GPU also by `throughput_processes` processes sharing
    it. A run that fails is recorded with its error."""
    from ulfloc_ns.evaluation.metrics import timing_summary
    from ulfloc_ns.localization.batching import batched
    from ulfloc_ns.localization.localizer import LocalizeConfig, Localizer
    from ulfloc_ns.localization.run import localized

    queries = repeated_queries(tm, b.throughput_queries)
    distinct = list({q.path: q for q in queries}.values())
    # The paper's pipeline first: #15's 30 queries/s target is set on it, and a GPU call may end early.
    configs = [("paper", variant_config("paper"))] if b.throughput_paper else []
    for rounds in b.throughput_rounds:  # ns-localize's defaults with `rounds` render-and-match rounds
        cfg = LocalizeConfig()
        cfg.refine.iters = rounds
        configs.append((f"rounds{rounds}", cfg))
    for name, cfg in configs:
        # The serial loop (nothing read ahead) first: the reference for speed and poses. On a GPU, the
        # pipelined runs again with a CUDA stream per worker (`localized(streams=True)`), and with the
        # workers' network calls and renders batched (`batch`, as many as there are workers). Each number
        # of workers runs once more with a single thread reading the images (before session 31's pool).
        runs = [(f"{name}-serial", 1, 0, False, 1, None)] + [(f"{name}-workers{w}", w, 2, False, 1, None)
                                                             for w in b.throughput_workers]
        if b.device.startswith("cuda"):
            runs += [(f"{name}-workers{w}-streams", w, 2, True, 1, None) for w in b.throughput_workers if w > 1]
            runs += [(f"{name}-workers{w}-batch{w}", w, 2, False, w, None) for w in b.throughput_workers if w > 1]
        # (session 34's H200 host, the paper's pipeline with 16 workers: 18.6 queries/s with 4 readers, 39.7 with one)
        runs += [(f"{name}-workers{w}-readers1", w, 2, False, 1, 1) for w in b.throughput_workers if w > 1]
        sharded = [(f"{name}-processes{p}-workers{b.throughput_process_workers}", p, True)
                   for p in b.throughput_processes if b.device.startswith("cuda") and name in b.throughput_process_configs]
        # the most processes once more without streams: a stream's blocks are cached apart from the others'
        # (session 34: nvidia-smi grew by 2.8 GB a process, 0.56 GB of it allocated)
        sharded += [(f"{key}-nostreams", p, False) for key, p, _ in sharded[-1:]]
        if all(res.get("throughput", k) is not None for k, *_ in runs + sharded):
            continue
        loc = None  # the last configuration's localizer goes before this one's is made: peaks are each run's
        gc.collect()
        if b.device.startswith("cuda"):
            torch.cuda.empty_cache()

        def make():
            loc = Localizer.from_map(tm, b.out / "landmarks" / "kc-gwff.pt", cfg)
            # Warm-up on every distinct query: the reference views' SIFT features are then cached for
            # all runs alike (else the serial run, measured first, pays for filling the cache).
            for q in distinct:
                loc.localize(q)
            return loc

        loc = attempt(res, ("throughput", runs[0][0]), {"queries": len(queries)}, make)
        if loc is None:
            continue
        serial = None
        for key, workers, read_ahead, streams, batch, readers in runs:

            def run() -> dict:
                with batched(loc, batch) as batchers:  # as localized(batch=...), keeping the batch sizes
                    out = timed(b.device, lambda: {"results": list(localized(loc, queries, workers, read_ahead, streams,
                                                                             readers=readers))})
                if batchers:
                    out["mean_batch"] = {k: bt.mean_size for k, bt in zip(("network", "render"), batchers)}
                return out

            out = attempt(res, ("throughput", key), {"queries": len(queries)}, run)
            if out is None:
                if serial is None:
                    break  # no reference for this configuration
                continue
            results = out.pop("results")
            out.update(timing_summary(results))  # each query's latency by stage, workers contending
            poses = [r.pose_w2c for r in results]
            serial = serial if serial is not None else poses
            res.put({**out, "queries": len(queries), "queries_per_second": len(queries) / out["seconds"],
                     **pose_agreement(poses, serial)}, "throughput", key)
        loc = None  # the processes load maps of their own
        gc.collect()
        if b.device.startswith("cuda"):
            torch.cuda.empty_cache()
        for key, processes, streams in sharded:
            if res.get("throughput", key) is not None:
                continue
            n = b.throughput_process_queries
            out = attempt(res, ("throughput", key), {"queries": n},
                          lambda: sharded_run(b, res, cfg, processes, n, b.out / "throughput" / key, streams))
            if out is None:
                continue
            results = out.pop("results")
            out.update(timing_summary(results))
            poses = [r.pose_w2c for r in results][: len(queries)]  # the serial loop's queries
            res.put({**out, "queries": n, "processes": processes, "workers": b.throughput_process_workers, "streams": streams,
                     **(pose_agreement(poses, serial) if serial is not None else {})}, "throughput", key)


def pose_agreement(poses: list, serial: list) -> dict:
    """How a run's poses ([4,4] or None per query) compare with the serial loop's."""
    import numpy as np

    diff = [float(np.abs(p - q).max() / max(1.0, np.abs(q).max())) for p, q in zip(poses, serial)
            if p is not None and q is not None]
    return {"localized": sum(p is not None for p in poses),
            "same_successes": [p is None for p in poses] == [q is None for q in serial],
            "max_relative_pose_difference": max(diff, default=0.0),
            "median_relative_pose_difference": float(np.median(diff)) if diff else 0.0}


def repeated_queries(tm, n: int) -> list:
    """The map's test split repeated to n queries, each repeat under a name of its own (the outputs are
    keyed by name)."""
    from dataclasses import replace

    from ulfloc_ns.localization.queries import split_queries

    base = split_queries(tm.split_outputs("test"))
    return [replace(base[i % len(base)], index=i, name=f"{i:05d}-{base[i % len(base)].name}") for i in range(n)]


def sharded_run(b: Benchmark, res: Results, cfg, processes: int, n: int, out_dir: Path, streams: bool) -> dict:
    """n throughput queries through `run_queries` by `processes` processes on one GPU (what `torchrun
    --nproc-per-node N ns-localize localize` does, each process with `throughput_process_workers`
    workers, with or without a CUDA stream each), timed from their common start: queries/s, the seconds
    before and after it, each process's peak allocated memory and their sum, the GPU's busy fraction
    (nvidia-smi's memory: the whole GPU's), and the merged results."""
    from ulfloc_ns.localization.distributed import launch
    from ulfloc_ns.localization.run import results_of

    shutil.rmtree(out_dir, ignore_errors=True)
    t0 = time.perf_counter()
    launch(processes, _shard_process, b, Path(res.get("train", "config")), cfg, n, out_dir, streams)
    launched = time.perf_counter() - t0
    summary = json.loads((out_dir / "summary.json").read_text())
    peaks = [json.loads((out_dir / f"memory.rank{r}.json").read_text())["peak_allocated_mib"] for r in range(processes)]
    gpu = json.loads((out_dir / "gpu.json").read_text())
    # start_seconds: the processes' start (imports, map, warm-up on the distinct queries) and end, what
    # --processes costs beyond the timed run
    return {"results": results_of(out_dir / "results.json"), "seconds": summary["wall_seconds"],
            "start_seconds": launched - summary["wall_seconds"],
            "queries_per_second": summary["queries_per_second"], "peak_allocated_mib_per_process": peaks,
            "peak_allocated_mib": sum(peaks) if None not in peaks else None,
            "peak_nvidia_smi_mib": gpu.get("peak_nvidia_smi_mib"), "gpu_busy_fraction": gpu.get("gpu_busy_fraction")}


def _shard_process(b: Benchmark, config: Path, cfg, n: int, out_dir: Path, streams: bool) -> None:
    """A process of `sharded_run` (as `ns-localize localize --processes`'s): its map and localizer, a
    warm-up on every distinct query, then its shard of the throughput queries once every process is ready."""
    from dataclasses import asdict

    from ulfloc_ns.loading import load_map
    from ulfloc_ns.localization.distributed import Shard
    from ulfloc_ns.localization.localizer import Localizer
    from ulfloc_ns.localization.run import describe_run, run_queries

    shard = Shard.from_env()
    device = shard.device()
    tm = load_map(config, device)
    landmarks = b.out / "landmarks" / "kc-gwff.pt"
    loc = Localizer.from_map(tm, landmarks, cfg)
    queries = repeated_queries(tm, n)
    for q in {q.path: q for q in queries}.values():
        loc.localize(q)
    run = describe_run(asdict(cfg), config, tm.checkpoint, tm.step, landmarks, {"split": "test", "repeated": len(queries)})
    shard.barrier()
    with GpuMemory(device) as mem:  # rank 0's nvidia-smi samples cover the timed run of all processes
        run_queries(loc, queries, out_dir, run, workers=b.throughput_process_workers, shard=shard, streams=streams)
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.startswith("cuda") else None
    write_json(out_dir / f"memory.rank{shard.rank}.json", {"peak_allocated_mib": peak})
    if shard.rank == 0:
        write_json(out_dir / "gpu.json", mem.report())
    shard.close()


# train-speed stage: stock splatfacto, ulfloc, and ulfloc with splatfacto's rasterize mode (classic):
# if ulfloc is slower, the third says whether the antialiased mode or the rest of our model is why.
SPEED_METHODS: Dict[str, Tuple[str, Dict[str, object]]] = {
    "splatfacto": ("splatfacto", {}), "ulfloc": ("ulfloc", {}), "ulfloc-classic": ("ulfloc", {"rasterize_mode": "classic"})}


def profile_summary(fn: Callable[[], object], top: int = 40) -> Dict[str, list]:
    """fn() under cProfile: its `top` functions by own time and by cumulative time (seconds, calls). On a
    GPU, kernel time shows up where Python waits for it (a .item(), a copy to the CPU)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.runcall(fn)
    stats = pstats.Stats(prof).stats  # {(file, line, name): (primitive calls, calls, own, cumulative, callers)}
    rows = [(f"{Path(f).name}:{line}({name})", n, own, cum) for (f, line, name), (_, n, own, cum, _) in stats.items()]
    pick = lambda i: [{"function": r[0], "calls": r[1], "own_s": round(r[2], 4), "cumulative_s": round(r[3], 4)}  # noqa: E731
                      for r in sorted(rows, key=lambda r: -r[i])[:top]]
    return {"by_own_time": pick(2), "by_cumulative_time": pick(3)}


def stage_train_speed(b: Benchmark, res: Results) -> None:
    """SPEED_METHODS trained for `speed_steps` each on the same scene in the same process: ms per
    iteration and Gaussians; then `speed_profile_steps` of each under cProfile. splatfacto's LPIPS (built
    in its constructor, AlexNet weights from the network) is replaced by a stub: it only runs in
    evaluation, which is off."""
    import torchmetrics.image.lpip as lpip
    from nerfstudio.configs.method_configs import method_configs

    from ulfloc_ns.model import _NoLPIPS
    from ulfloc_ns.training import make_config, setup_trainer

    lpip.LearnedPerceptualImagePatchSimilarity = lambda **_: _NoLPIPS()
    for method, (base, model_fields) in SPEED_METHODS.items():
        if res.get("train_speed", method) is not None:
            continue

        def config(steps: int, name: str):
            cfg = make_config(b.dataparser, b.out / "speed", max_steps=steps, device=b.device, experiment_name=name,
                              base=method_configs[base] if base == "splatfacto" else None)
            for k, v in model_fields.items():
                setattr(cfg.pipeline.model, k, v)
            return cfg

        def run() -> dict:
            trainer = setup_trainer(config(b.speed_steps, f"speed-{method}"))
            return {**train_clocked(trainer), "gaussians": int(trainer.pipeline.model.num_points)}

        out = attempt(res, ("train_speed", method), {"steps": b.speed_steps}, lambda: timed(b.device, run))
        if out is None:
            continue
        out.update(steps=b.speed_steps, ms_per_iteration=1000 * out["loop_seconds"] / b.speed_steps)
        if b.speed_profile_steps > 0:
            out["profile"] = attempt(res, ("train_speed_profile", method), {"steps": b.speed_profile_steps}, lambda: profile_summary(
                setup_trainer(config(b.speed_profile_steps, f"speed-{method}-profile")).train))
        res.put(out, "train_speed", method)


def stage_consistency(b: Benchmark, res: Results, tm) -> None:
    from ulfloc_ns.landmarks.build import consistency_report, consistency_summary
    from ulfloc_ns.landmarks.io import Landmarks

    if res.get("consistency") is not None:
        return
    values = consistency_report(tm, Landmarks.load(b.out / "landmarks" / "kc-gwff.pt"), b.device)
    res.put(consistency_summary(values), "consistency")


def stage_peer(b: Benchmark, res: Results) -> None:
    from ulfloc_ns.evaluation.colmap_peer import run_peer
    from ulfloc_ns.evaluation.metrics import summarize_results
    from ulfloc_ns.localization.queries import split_queries

    if res.get("peer") is not None:
        return
    dp = b.dataparser.setup()
    train = split_queries(dp.get_dataparser_outputs("train"))
    queries = split_queries(dp.get_dataparser_outputs("test"))
    out = run_peer(train, queries, b.out / "peer")
    summary = summarize_results(out["results"], b.thresholds, b.scene_units)
    summary.update(timing_s=out["timing_s"], points3D=out["points3D"], map_images=out["map_images"], machine="cpu (pycolmap)",
                   queries_per_second=len(queries) / out["timing_s"]["localization"])
    write_json(b.out / "peer" / "results.json", [r.to_json() for r in out["results"]])
    res.put(summary, "peer")


def _fmt(v, spec: str = ".2f") -> str:
    return "-" if v is None or v == float("inf") else format(v, spec)


def _failed(entry: dict) -> str:
    """A table cell for a run that `attempt` recorded as failed."""
    return f"failed: {entry['error'][:120]}"


def _accuracy_cells(s: Optional[dict]) -> List[str]:
    if not s:
        return ["-"] * 3
    rec = ", ".join(f"{100 * v:.0f}%" for v in s["recall"].values())
    return [_fmt(s["median_translation"], ".3g"), _fmt(s["median_rotation"], ".3g"), rec]


def markdown(res: Results, b: Benchmark) -> str:
    d = res.data
    unit = "units" if b.scene_units else "cm"
    lines = [f"Scene `{b.dataparser.data}`; device {d.get('device', '?')}; commit {d.get('commit', '?')}", ""]
    if "train" in d:
        t = d["train"]
        lines += ["| iterations | wall | loop ms/iter | last 90 % ms/iter | Gaussians | test PSNR | train PSNR | peak alloc MiB | peak smi MiB |",
                  "|---|---|---|---|---|---|---|---|---|",
                  f"| {t['steps']} | {t['seconds']:.0f} s | {t['ms_per_iteration']:.1f} | {_fmt(t.get('steady_ms_per_iteration'), '.1f')} | "
                  f"{t['gaussians']:,} | "
                  f"{_fmt(t.get('psnr_test'))} | {_fmt(t.get('psnr_train'))} | {_fmt(t.get('peak_allocated_mib'), '.0f')} | "
                  f"{_fmt(t.get('peak_nvidia_smi_mib'), '.0f')} |", ""]
    if "landmarks" in d:
        lines += ["| landmarks | count | seconds | peak alloc MiB |", "|---|---|---|---|"]
        lines += [f"| {k} | {v['landmarks']:,} | {v['seconds']:.1f} | {_fmt(v.get('peak_allocated_mib'), '.0f')} |"
                  for k, v in d["landmarks"].items()]
        lines.append("")
    recall_keys = None
    rows = []
    for name, s in d.get("localize", {}).items():
        recall_keys = recall_keys or list((s.get("final") or {}).get("recall", {}))
        label = (f"{name} ({s['landmarks']}, {s['refine_iters']} R&M, LGCV {'on' if s['lgcv'] else 'off'}, "
                 f"{s.get('align_rounds', 0)} align, {s.get('reference_views', 0)} reference views)")
        if "error" in s:
            rows.append([label, _failed(s), *["-"] * 9])
            continue
        stage_ms = ", ".join(f"{k} {1000 * v:.0f}" for k, v in s.get("seconds_per_stage", {}).items())
        rows.append([label, f"{s['num_localized']}/{s['num_queries']}", *_accuracy_cells(s.get("coarse")),
                     *_accuracy_cells(s.get("final")), f"{s['queries_per_second']:.2f}", stage_ms or "-",
                     _fmt(s.get("peak_allocated_mib"), ".0f")])
    if "peer" in d:
        p = d["peer"]
        rows.append(["pycolmap peer (SIFT, known-pose triangulation)", f"{p['num_localized']}/{p['num_queries']}",
                     "-", "-", "-", *_accuracy_cells(p.get("final")), f"{p['queries_per_second']:.2f} (CPU)", "-", "-"])
    if rows:
        rec = "/".join(recall_keys or ["recall"])
        lines += [f"| run | localized | coarse t ({unit}) | coarse R (deg) | coarse recall | final t ({unit}) | "
                  f"final R (deg) | final recall ({rec}) | queries/s | ms per query by stage | peak alloc MiB |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        lines.append("")
    if "throughput" in d:
        lines += ["| configuration, workers | queries | queries/s | GPU busy | peak alloc MiB (at start) | "
                  "pose difference vs serial, median / max | mean batch (network, render) |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {k} | {v['queries']} | {_failed(v)} | | | | |" if "error" in v else
                  f"| {k} | {v['queries']} | {v['queries_per_second']:.2f} | {_fmt(v.get('gpu_busy_fraction'), '.2f')} | "
                  f"{_fmt(v.get('peak_allocated_mib'), '.0f')} ({_fmt(v.get('allocated_at_start_mib'), '.0f')}) | "
                  f"{_fmt(v.get('median_relative_pose_difference'), '.2g')} / "
                  f"{v['max_relative_pose_difference']:.2g} | "
                  + (" / ".join(f"{x:.1f}" for x in v["mean_batch"].values()) if "mean_batch" in v else "-") + " |"
                  for k, v in d["throughput"].items()]
        lines.append("")
    if "train_speed" in d:
        lines += ["| method | iterations | ms/iteration | last 90 % ms/iteration | Gaussians |", "|---|---|---|---|---|"]
        lines += [f"| {k} | {v['steps']} | {_failed(v)} | | |" if "error" in v else
                  f"| {k} | {v['steps']} | {v['ms_per_iteration']:.1f} | {_fmt(v.get('steady_ms_per_iteration'), '.1f')} | {v['gaussians']:,} |"
                  for k, v in d["train_speed"].items()]
        lines.append("")
    if "consistency" in d:
        c = d["consistency"]
        lines.append(f"Feature consistency D(g) (median, lower is better): GWFF {c['gwff']['median']:.4f}, "
                     f"uniform mean {c['mean']['median']:.4f} over {c['gwff']['landmarks']:,} landmarks.")
    return "\n".join(lines) + "\n"


def main(b: Benchmark) -> None:
    unknown = set(b.variants) - set(LOCALIZE_VARIANTS)
    if unknown:
        raise SystemExit(f"unknown variants {sorted(unknown)} (known: {', '.join(LOCALIZE_VARIANTS)})")
    if "train-speed" in b.stages and not b.device.startswith("cuda"):
        # Stock splatfacto puts its seed colours on CUDA unconditionally (SplatfactoModel.populate_modules).
        raise SystemExit(f"the train-speed stage needs a CUDA device (--device {b.device}): stock splatfacto calls CUDA")
    b.out.mkdir(parents=True, exist_ok=True)
    b.dataparser.cache_dir = b.cache_dir or b.dataparser.cache_dir
    res = Results(b.out / "bench.json")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True).stdout
    res.put(f"{commit}{'+changes' if dirty.strip() else ''}" if commit else None, "commit")
    res.put(torch.cuda.get_device_name() if b.device.startswith("cuda") else "cpu", "device")
    if "train" in b.stages and res.get("train") is None:
        stage_train(b, res)
    if "train-speed" in b.stages:
        stage_train_speed(b, res)
    needs_map = {"landmarks", "localize", "consistency", "throughput"} & set(b.stages)
    if needs_map:
        from ulfloc_ns.loading import load_map

        if res.get("train", "config") is None:
            raise SystemExit(f"{b.out / 'bench.json'}: no trained map yet (run the train stage first)")
        tm = load_map(Path(res.get("train", "config")), b.device)
        for stage, fn in (("landmarks", stage_landmarks), ("localize", stage_localize),
                          ("consistency", stage_consistency), ("throughput", stage_throughput)):
            if stage in b.stages:
                fn(b, res, tm)
    if "peer" in b.stages:
        stage_peer(b, res)
    table = markdown(res, b)
    (b.out / "bench.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main(tyro.cli(Benchmark, config=(tyro.conf.OmitSubcommandPrefixes,)))
