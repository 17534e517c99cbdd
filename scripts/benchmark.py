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

import json
import os
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Literal, Optional, Tuple, Union

import torch
import tyro
from typing_extensions import Annotated

from ulfloc_ns.dataparsers.cambridge import CambridgeDataParserConfig
from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
from ulfloc_ns.dataparsers.rgbd_scenes import SevenScenesDataParserConfig, TwelveScenesDataParserConfig

Stage = Literal["train", "landmarks", "localize", "consistency", "peer"]
Parser = Union[  # tyro subcommands, named as in ns-train
    Annotated[PosedColmapDataParserConfig, tyro.conf.subcommand("posed-colmap-data")],
    Annotated[SevenScenesDataParserConfig, tyro.conf.subcommand("sevenscenes-data")],
    Annotated[TwelveScenesDataParserConfig, tyro.conf.subcommand("twelvescenes-data")],
    Annotated[CambridgeDataParserConfig, tyro.conf.subcommand("cambridge-data")],
]
# name -> (sampling, fusion); the first is the method, the others are the paper's ablations.
LANDMARK_VARIANTS = {"kc-gwff": ("kc", "gwff"), "random-gwff": ("random", "gwff"), "fps-gwff": ("fps", "gwff"),
                     "kc-mean": ("kc", "mean")}
# name -> (landmark variant, refinement iterations, LGCV)
LOCALIZE_VARIANTS = {"ulfloc": ("kc-gwff", 1, True), "iters-0": ("kc-gwff", 0, True),
                     "iters-3": ("kc-gwff", 3, True), "no-lgcv": ("kc-gwff", 1, False),
                     "random-gwff": ("random-gwff", 1, True), "fps-gwff": ("fps-gwff", 1, True),
                     "kc-mean": ("kc-mean", 1, True)}


@dataclass
class Benchmark:
    dataparser: Parser
    out: Path = Path("bench")
    steps: int = 30000
    stages: Tuple[Stage, ...] = ("train", "landmarks", "localize", "consistency", "peer")
    ablations: bool = True
    """Also the ablation variants (otherwise K.C. + GWFF + LGCV with one refinement iteration only)."""
    thresholds: Literal["indoor", "outdoor"] = "indoor"
    scene_units: bool = False
    """Translations in scene units (datasets without metric scale) instead of cm."""
    num_landmarks: int = 20000
    refine_long_edge: int = 640
    cache_dir: Optional[Path] = None
    device: str = field(default_factory=lambda: "cuda" if torch.cuda.is_available() else "cpu")


class GpuMemory:
    """Peak GPU memory over a block: torch's allocator peak and nvidia-smi's device-wide reading."""

    def __init__(self, device: str):
        self.cuda = device.startswith("cuda")
        self.peak_smi: Optional[int] = None

    def __enter__(self) -> "GpuMemory":
        if not self.cuda:
            return self
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        try:
            self.proc = subprocess.Popen(["nvidia-smi", "--query-gpu=memory.used", "--format=csv,noheader,nounits",
                                          "-lms", "200"], stdout=subprocess.PIPE, text=True)
            self.thread = threading.Thread(target=self._read, daemon=True)
            self.thread.start()
        except FileNotFoundError:
            self.proc = None
        return self

    def _read(self) -> None:
        for line in self.proc.stdout:
            if line.strip().isdigit():
                self.peak_smi = max(self.peak_smi or 0, int(line))

    def __exit__(self, *exc) -> None:
        if self.cuda:
            torch.cuda.synchronize()
            if self.proc is not None:
                self.proc.terminate()
                self.thread.join(timeout=2)

    def report(self) -> Dict[str, Optional[float]]:
        if not self.cuda:
            return {}
        return {"peak_allocated_mib": torch.cuda.max_memory_allocated() / 2**20, "peak_nvidia_smi_mib": self.peak_smi}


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
        tmp = self.path.with_name(f".tmp-{os.getpid()}-{self.path.name}")
        tmp.write_text(json.dumps(self.data, indent=1))
        os.replace(tmp, self.path)


def stage_train(b: Benchmark, res: Results) -> None:
    from ulfloc_ns.evaluation.render_metrics import split_psnr
    from ulfloc_ns.training import make_config, setup_trainer

    cfg = make_config(b.dataparser, b.out / "runs", max_steps=b.steps, device=b.device)

    def run() -> dict:
        trainer = setup_trainer(cfg)
        t0 = time.perf_counter()
        trainer.train()
        return {"train_loop_seconds": time.perf_counter() - t0, "pipeline": trainer.pipeline}

    out = timed(b.device, run)
    pipeline = out.pop("pipeline")
    out.update(config=str(cfg.get_base_dir() / "config.yml"), steps=b.steps,
               ms_per_iteration=1000 * out["train_loop_seconds"] / b.steps,
               gaussians=int(pipeline.model.num_points), psnr_test=split_psnr(pipeline, "test"),
               psnr_train=split_psnr(pipeline, "train"))
    del pipeline
    if b.device.startswith("cuda"):
        torch.cuda.empty_cache()
    res.put(out, "train")


def stage_landmarks(b: Benchmark, res: Results, tm) -> None:
    from ulfloc_ns.landmarks.build import LandmarkConfig, build_landmarks

    variants = LANDMARK_VARIANTS if b.ablations else {"kc-gwff": LANDMARK_VARIANTS["kc-gwff"]}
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


def stage_localize(b: Benchmark, res: Results, tm) -> None:
    from ulfloc_ns.features import load_extractor
    from ulfloc_ns.landmarks.io import Landmarks
    from ulfloc_ns.localization.localize import LocalizeConfig, Localizer, run_queries, split_queries

    queries = list(split_queries(tm.split_outputs("test")))
    extractors = {}  # one per feature type: every variant uses the same weights
    variants = LOCALIZE_VARIANTS if b.ablations else {"ulfloc": LOCALIZE_VARIANTS["ulfloc"]}
    for name, (lm_name, iters, use_lgcv) in variants.items():
        if res.get("localize", name) is not None:
            continue
        lm = Landmarks.load(b.out / "landmarks" / f"{lm_name}.pt")
        cfg = LocalizeConfig(refine_iters=iters, refine_long_edge=b.refine_long_edge)
        cfg.dense.use_lgcv = use_lgcv
        features = lm.info.get("features", "xfeat")
        if features not in extractors:
            extractors[features] = load_extractor(features, cfg.num_keypoints, device=b.device)
        loc = Localizer(lm, extractors[features], cfg, tm.model, tm.frame)
        loc.localize(queries[0])  # warm-up (kernels, cuDNN autotuning) outside the timing
        out_dir = b.out / "loc" / name

        def run() -> dict:
            return run_queries(loc, queries, out_dir, b.thresholds, b.scene_units)

        summary = timed(b.device, run)
        summary["queries_per_second"] = len(queries) / summary["seconds"]
        summary.update(landmarks=lm_name, refine_iters=iters, lgcv=use_lgcv)
        res.put(summary, "localize", name)


def stage_consistency(b: Benchmark, res: Results, tm) -> None:
    from ulfloc_ns.landmarks.build import consistency_report, consistency_summary
    from ulfloc_ns.landmarks.io import Landmarks

    if res.get("consistency") is not None:
        return
    values = consistency_report(tm, Landmarks.load(b.out / "landmarks" / "kc-gwff.pt"), b.device)
    res.put(consistency_summary(values), "consistency")


def stage_peer(b: Benchmark, res: Results) -> None:
    from ulfloc_ns.evaluation.colmap_peer import run_peer
    from ulfloc_ns.localization.localize import split_queries, summarize_results

    if res.get("peer") is not None:
        return
    dp = b.dataparser.setup()
    train = list(split_queries(dp.get_dataparser_outputs("train")))
    queries = list(split_queries(dp.get_dataparser_outputs("test")))
    out = run_peer(train, queries, b.out / "peer")
    summary = summarize_results(out["results"], b.thresholds, b.scene_units)
    summary.update(timing_s=out["timing_s"], points3D=out["points3D"], machine="cpu (pycolmap)",
                   queries_per_second=len(queries) / out["timing_s"]["localization"])
    (b.out / "peer" / "results.json").write_text(json.dumps(out["results"], indent=1))
    res.put(summary, "peer")


def _fmt(v, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def _accuracy_cells(s: Optional[dict]) -> List[str]:
    if not s:
        return ["-"] * 3
    t = next(v for k, v in s.items() if k.startswith("median_translation"))
    rec = ", ".join(f"{100 * v:.0f}%" for v in s["recall"].values())
    return [f"{t:.3g}", f"{s['median_rotation_deg']:.3g}", rec]


def markdown(res: Results, b: Benchmark) -> str:
    d = res.data
    unit = "units" if b.scene_units else "cm"
    lines = [f"Scene `{b.dataparser.data}`; device {d.get('device', '?')}; commit {d.get('commit', '?')}", ""]
    if "train" in d:
        t = d["train"]
        lines += ["| iterations | wall | loop ms/iter | Gaussians | test PSNR | train PSNR | peak alloc MiB | peak smi MiB |",
                  "|---|---|---|---|---|---|---|---|",
                  f"| {t['steps']} | {t['seconds']:.0f} s | {t['ms_per_iteration']:.1f} | {t['gaussians']:,} | "
                  f"{t['psnr_test']:.2f} | {t['psnr_train']:.2f} | {_fmt(t.get('peak_allocated_mib'), '.0f')} | "
                  f"{_fmt(t.get('peak_nvidia_smi_mib'), '.0f')} |", ""]
    if "landmarks" in d:
        lines += ["| landmarks | count | seconds | peak alloc MiB |", "|---|---|---|---|"]
        lines += [f"| {k} | {v['landmarks']:,} | {v['seconds']:.1f} | {_fmt(v.get('peak_allocated_mib'), '.0f')} |"
                  for k, v in d["landmarks"].items()]
        lines.append("")
    recall_keys = None
    rows = []
    for name, s in d.get("localize", {}).items():
        recall_keys = recall_keys or list((s.get("refined") or {}).get("recall", {}))
        label = f"{name} ({s['landmarks']}, {s['refine_iters']} it, LGCV {'on' if s['lgcv'] else 'off'})"
        rows.append([label, f"{s['num_localized']}/{s['num_queries']}", *_accuracy_cells(s.get("coarse")),
                     *_accuracy_cells(s.get("refined")), f"{s['queries_per_second']:.2f}",
                     _fmt(s.get("peak_allocated_mib"), ".0f")])
    if "peer" in d:
        p = d["peer"]
        rows.append(["pycolmap peer (SIFT, known-pose triangulation)", f"{p['num_localized']}/{p['num_queries']}",
                     "-", "-", "-", *_accuracy_cells(p.get("refined")), f"{p['queries_per_second']:.2f} (CPU)", "-"])
    if rows:
        rec = "/".join(recall_keys or ["recall"])
        lines += [f"| run | localized | coarse t ({unit}) | coarse R (deg) | coarse recall | refined t ({unit}) | "
                  f"refined R (deg) | refined recall ({rec}) | queries/s | peak alloc MiB |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        lines.append("")
    if "consistency" in d:
        c = d["consistency"]
        lines.append(f"Feature consistency D(g) (median, lower is better): GWFF {c['gwff']['median']:.4f}, "
                     f"uniform mean {c['mean']['median']:.4f} over {c['gwff']['landmarks']:,} landmarks.")
    return "\n".join(lines) + "\n"


def main(b: Benchmark) -> None:
    b.out.mkdir(parents=True, exist_ok=True)
    b.dataparser.cache_dir = b.cache_dir or b.dataparser.cache_dir
    res = Results(b.out / "bench.json")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    res.put(commit or None, "commit")
    res.put(torch.cuda.get_device_name() if b.device.startswith("cuda") else "cpu", "device")
    if "train" in b.stages and res.get("train") is None:
        stage_train(b, res)
    needs_map = {"landmarks", "localize", "consistency"} & set(b.stages)
    if needs_map:
        from ulfloc_ns.loading import load_map

        if res.get("train", "config") is None:
            raise SystemExit(f"{b.out / 'bench.json'}: no trained map yet (run the train stage first)")
        tm = load_map(Path(res.get("train", "config")), b.device)
        for stage, fn in (("landmarks", stage_landmarks), ("localize", stage_localize),
                          ("consistency", stage_consistency)):
            if stage in b.stages:
                fn(b, res, tm)
    if "peer" in b.stages:
        stage_peer(b, res)
    table = markdown(res, b)
    (b.out / "bench.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main(tyro.cli(Benchmark, config=(tyro.conf.OmitSubcommandPrefixes,)))
