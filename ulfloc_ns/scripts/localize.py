"""`ns-localize`: build landmarks, localize queries, evaluate poses, run the demo.

    ns-localize build-landmarks --load-config outputs/.../config.yml [--features xfeat] [--num-landmarks 20000]
    ns-localize localize --load-config outputs/.../config.yml [--queries test | --queries DIR --intrinsics FILE | --queries DIR --camera "MODEL W H params..."] --output-dir DIR
    torchrun --nproc-per-node 4 -m ulfloc_ns.scripts.localize localize ...   (queries sharded over 4 GPUs)
    ns-localize evaluate --poses DIR/poses.txt --load-config outputs/.../config.yml
    ns-localize export --load-config outputs/.../config.yml --output-dir DIR [--localization DIR]
    ns-localize demo
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal, Optional

import numpy as np
import tyro
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from typing_extensions import Annotated

from ..common.errors import UserError, reported
from ..landmarks.build import LandmarkConfig
from ..localization.localizer import LocalizeConfig
from ..localization.run import WORKERS

CONSOLE = Console()
Flat = tyro.conf.arg(name="")


def _progress(disable: bool = False) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                    console=CONSOLE, disable=disable)


def _default_landmarks(load_config: Path) -> Path:
    return load_config.parent / "landmarks.pt"


@dataclass
class BuildLandmarks:
    """Sample landmarks (K.C.) from a trained map and fuse their descriptors (GWFF)."""

    load_config: Path
    """config.yml of an `ns-train ulfloc` run."""
    output: Optional[Path] = None
    """Landmark file (default: landmarks.pt beside config.yml)."""
    settings: Annotated[LandmarkConfig, Flat] = field(default_factory=LandmarkConfig)
    device: Optional[str] = None
    """Torch device (default: cuda when available, else cpu)."""
    data: Optional[Path] = None
    """Dataset folder, if it moved since training."""

    def main(self) -> Path:
        from ..features import load_extractor
        from ..landmarks.build import RenderedViews, build_landmarks
        from ..loading import load_map

        load_extractor(self.settings.features, 1, self.settings.superpoint_weights)  # refuses a bad choice first
        tm = load_map(self.load_config, self.device, self.data)
        n = len(RenderedViews(tm, "cpu"))
        with _progress() as bar:
            task = bar.add_task("landmarks (votes, then fusion)", total=2 * n)
            t0 = time.perf_counter()
            lm = build_landmarks(tm, self.settings, self.device, progress=lambda: bar.advance(task))
        out = self.output or _default_landmarks(self.load_config)
        lm.info["seconds"] = time.perf_counter() - t0
        lm.save(out)
        CONSOLE.print(f"{len(lm)} landmarks from {tm.model.num_points} Gaussians in {lm.info['seconds']:.1f} s -> {out}")
        return out


@dataclass
class Consistency:
    """The feature-consistency diagnostic of a landmark file: GWFF against the uniform mean (PNG + JSON)."""

    load_config: Path
    """config.yml of an `ns-train ulfloc` run."""
    output_dir: Path
    """Folder for consistency.json and consistency.png."""
    landmarks: Optional[Path] = None
    """Landmark file (default: landmarks.pt beside config.yml)."""
    superpoint_weights: Optional[Path] = None
    """MagicLeap's superpoint_v1.pth, for landmarks built with SuperPoint."""
    device: Optional[str] = None
    """Torch device (default: cuda when available, else cpu)."""
    data: Optional[Path] = None
    """Dataset folder, if it moved since training."""

    def main(self) -> dict:
        from ..common.results import write_json
        from ..evaluation.plots import consistency_histogram
        from ..landmarks.build import consistency_report, consistency_summary
        from ..loading import load_landmarks, load_map

        tm = load_map(self.load_config, self.device, self.data)
        lm = load_landmarks(self.landmarks or _default_landmarks(self.load_config), tm)
        values = consistency_report(tm, lm, self.device, self.superpoint_weights)
        summary = consistency_summary(values)
        self.output_dir.mkdir(parents=True, exist_ok=True)
        write_json(self.output_dir / "consistency.json", summary)
        consistency_histogram(values, self.output_dir / "consistency.png")
        CONSOLE.print(summary)
        return summary


@dataclass
class Localize:
    """Localize queries: coarse PnP against the landmarks, then refinement against the map and its training images."""

    load_config: Path
    """config.yml of an `ns-train ulfloc` run."""
    output_dir: Path
    """Folder for the outputs (run.json, results, poses.txt, summary.json); an interrupted run resumes in it."""
    landmarks: Optional[Path] = None
    """Landmark file (default: landmarks.pt beside config.yml)."""
    queries: str = "test"
    """'test' (the dataset's query split, with ground truth) or a folder of images."""
    intrinsics: Optional[Path] = None
    """For a query folder: hloc's 'name MODEL W H params...' lines."""
    camera: Optional[str] = None
    """For a query folder: 'MODEL W H params...' (a COLMAP cameras.txt line without its id), the camera of
    every image that --intrinsics does not list, or of all of them without --intrinsics."""
    settings: Annotated[LocalizeConfig, Flat] = field(default_factory=LocalizeConfig)
    superpoint_weights: Optional[Path] = None
    """MagicLeap's superpoint_v1.pth, for landmarks built with SuperPoint."""
    thresholds: Literal["indoor", "outdoor"] = "indoor"
    """Recall thresholds: indoor 5cm/5deg, 2cm/2deg, 1cm/1deg; outdoor 50cm/5deg, 15cm/5deg, 10cm/5deg."""
    scene_units: bool = False
    """Report translations in scene units (datasets without metric scale) instead of cm."""
    pictures: bool = False
    """Also write PNGs: query beside the render at the final pose with the coarse inliers, and the error curve."""
    workers: int = WORKERS
    """Queries localized at once, in threads (one query's PnP, SIFT and reading overlap another's
    rendering and matching); the results do not depend on it. On an H100 (fox x2) 4 gave 2.5 times the
    queries per second of 1, and 16 fewer than 4; on a 2-core CPU 2 and 4 gave the same, 20-25 % more than 1."""
    processes: Optional[int] = None
    """Processes localizing at once, each with --workers threads and its own copy of the map, sharing the
    GPU(s) as `torchrun --nproc-per-node N` would: their Python (a query's hundreds of small GPU calls)
    runs without one interpreter lock between them. The results do not depend on it. Default: 4 per GPU
    (one per 4 GB of the GPU's memory, one per 4 CPU cores, at most) when at least 500 queries are left
    to localize on a GPU, else 1; on an H200 host 4 gave 1.9 times the queries per second of 1 (fox x2),
    with 4 copies of the map and of the per-query buffers in GPU memory (2.2 GB allocated at the peak in
    all, against 0.8 for one process; nvidia-smi, which counts each process's CUDA context and PyTorch's
    cache too, grew by 2.8 GB a process)."""
    read_ahead: int = 2
    """Queries whose images are read and undistorted ahead of the localizer (by one thread per worker, up to 4)."""
    streams: bool = True
    """On a GPU, each worker queues its kernels on a CUDA stream of its own (with --workers > 1): 3 % more
    queries per second with 4 workers on an H100 (fox x2, ns-localize's defaults), poses the same."""
    batch: int = 1
    """Up to this many workers' network calls and renders that meet run as one batch (with --workers > 1
    and --no-streams); poses equal the serial loop's to rounding. Off: it gained nothing on an H100 (fox
    x2: 13.9 queries/s with 4 workers batched by 4, 14.3 without) nor on a 2-core CPU."""
    device: Optional[str] = None
    """Torch device (default: cuda when available, else cpu; under torchrun cuda:LOCAL_RANK, modulo the GPUs)."""
    data: Optional[Path] = None
    """Dataset folder, if it moved since training."""

    def main(self) -> Optional[dict]:
        """Under torchrun each process takes a shard of the queries on its own GPU (LOCAL_RANK) and rank 0
        writes the merged outputs; other ranks return None."""
        from dataclasses import asdict

        import torch

        from ..common.cameras import Camera
        from ..common.results import write_json
        from ..landmarks.io import Landmarks
        from ..loading import load_dataparser, load_map, read_config
        from ..localization.distributed import MIN_QUERIES_FOR_PROCESSES, Shard, default_processes, launch
        from ..localization.localizer import Localizer
        from ..localization.queries import folder_queries, split_queries
        from ..localization.run import check_pipeline, describe_run, read_done, results_of, run_queries

        if self.queries != "test":  # before the map loads: a wrong folder or camera is said at once
            camera = Camera.from_hloc(self.camera) if self.camera is not None else None
            queries = folder_queries(Path(self.queries), self.intrinsics, camera)
            described = {"folder": str(Path(self.queries).resolve()),
                         "intrinsics": None if self.intrinsics is None else str(self.intrinsics.resolve()), "camera": self.camera}
        check_pipeline(self.streams, self.batch)
        processes = self.processes
        if processes is None:
            processes = 1
            if default_processes(MIN_QUERIES_FOR_PROCESSES, self.device) > 1:  # a long list would start processes: count what is left
                if self.queries == "test":
                    queries = split_queries(load_dataparser(self.load_config, self.data).get_dataparser_outputs("test"))
                done = read_done(self.output_dir)
                processes = default_processes(sum(q.name not in done for q in queries), self.device)
        if processes > 1:
            if "WORLD_SIZE" in os.environ:
                raise UserError("--processes N and torchrun do not combine: torchrun's --nproc-per-node sets the processes")
            read_config(self.load_config, self.data)  # bad inputs said once here, not by every process
            Landmarks.load(self.landmarks or _default_landmarks(self.load_config))
            launch(processes, replace(self, processes=1).main)
            return json.loads((self.output_dir / "summary.json").read_text())  # rank 0 printed it
        shard = Shard.from_env()
        device = self.device or shard.device()
        tm = load_map(self.load_config, device, self.data)
        # the dataset is read here (and for the count above, on a GPU): a folder of photos needs the run folder alone
        if self.queries == "test":
            queries, described = split_queries(tm.split_outputs("test")), {"split": "test"}
        landmarks = self.landmarks or _default_landmarks(self.load_config)
        pictures = self.output_dir / "pictures" if self.pictures else None
        loc = Localizer.from_map(tm, landmarks, self.settings, self.superpoint_weights, pictures)
        run = describe_run(asdict(self.settings), self.load_config, tm.checkpoint, tm.step, landmarks, described)
        with _progress(disable=shard.local_rank > 0) as bar:  # one bar per terminal
            task = bar.add_task(f"localizing (process {shard.rank + 1} of {shard.world_size})",
                                total=sum(shard.takes(q.index) for q in queries))
            summary = run_queries(loc, queries, self.output_dir, run, self.thresholds, self.scene_units,
                                  progress=lambda: bar.advance(task), shard=shard, workers=self.workers,
                                  read_ahead=self.read_ahead, streams=self.streams, batch=self.batch)
        shard.close()
        if summary is None:
            return None
        if device.startswith("cuda"):
            summary["peak_gpu_memory_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
            write_json(self.output_dir / "summary.json", summary)
        if pictures is not None:
            from ..evaluation.plots import error_curve

            error_curve(results_of(self.output_dir / "results.json"), pictures / "error_curve.png", self.scene_units)
        print_summary(summary, self.output_dir)
        return summary


@dataclass
class Evaluate:
    """Score an hloc-format poses file against ground truth: a run's query split (read by its dataparser;
    no checkpoint is loaded) or another poses file."""

    poses: Path
    """The poses to score: hloc's 'name qw qx qy qz tx ty tz' (world-to-camera) lines."""
    load_config: Optional[Path] = None
    """Ground truth from this run's query split."""
    gt: Optional[Path] = None
    """Ground truth as an hloc-format poses file."""
    thresholds: Literal["indoor", "outdoor"] = "indoor"
    """Recall thresholds: indoor 5cm/5deg, 2cm/2deg, 1cm/1deg; outdoor 50cm/5deg, 15cm/5deg, 10cm/5deg."""
    scene_units: bool = False
    """Report translations in scene units (datasets without metric scale) instead of cm."""
    output: Optional[Path] = None
    """Where to write the scores (default: evaluation.json beside the poses file; never localize's summary.json)."""
    data: Optional[Path] = None
    """Dataset folder, if it moved since training."""

    def main(self) -> dict:
        from ..common.poses import read_poses
        from ..common.results import write_json
        from ..evaluation.metrics import evaluate_poses

        est = read_poses(self.poses)
        if self.gt is not None:
            gt = read_poses(self.gt)
        elif self.load_config is not None:
            from ..loading import load_dataparser
            from ..localization.queries import split_queries

            gt = {q.name: q.gt_w2c for q in split_queries(load_dataparser(self.load_config, self.data).get_dataparser_outputs("test"))}
        else:
            raise UserError("evaluate needs --gt or --load-config for the ground truth")
        summary = evaluate_poses(est, gt, self.thresholds, self.scene_units, str(self.poses))
        if summary["unmatched"]:
            CONSOLE.print(f"[yellow]{len(summary['unmatched'])} of {len(est)} poses name no ground-truth image "
                          f"(e.g. {summary['unmatched'][0]!r}); they are not scored")
        out = self.output or self.poses.parent / "evaluation.json"
        if out.name == "summary.json" and (out.parent / "run.json").is_file():
            raise UserError(f"{out}: that is localize's summary; write the evaluation elsewhere (--output)")
        write_json(out, summary)
        print_summary(summary, out.parent)
        return summary


@dataclass
class Demo:
    """The whole pipeline on the embedded synthetic scene: generate, train, build landmarks, localize."""

    output_dir: Path = Path("outputs/demo")
    """Folder for the scene, the run and the localization outputs."""
    steps: Optional[int] = None
    """Training iterations (default: 3000 on a GPU, 800 with the CPU rasterizer: refinement is as good as
    the map, and at 400 CPU steps the map is too blurry for direct alignment to pay)."""
    device: Optional[str] = None
    """Torch device (default: cuda when available, else cpu)."""

    def main(self) -> dict:
        import torch

        from ..dataparsers.posed_colmap import PosedColmapDataParserConfig
        from ..synthetic import SyntheticConfig, generate, write_scene
        from ..training import make_config, train

        device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
        steps = self.steps or (3000 if device.startswith("cuda") else 800)
        t0 = time.perf_counter()
        CONSOLE.rule("1/4 synthetic scene")
        scene_dir = write_scene(generate(SyntheticConfig()), self.output_dir / "scene")
        CONSOLE.rule(f"2/4 training ulfloc for {steps} steps on {device}")
        cfg = make_config(PosedColmapDataParserConfig(data=scene_dir, cache_dir=self.output_dir / "cache"),
                          self.output_dir / "runs", max_steps=steps, device=device)
        config_path = train(cfg)
        CONSOLE.rule("3/4 landmarks")
        BuildLandmarks(config_path, device=device).main()
        CONSOLE.rule("4/4 localization (ns-localize localize's defaults)")
        summary = Localize(config_path, self.output_dir / "localization", device=device).main()
        CONSOLE.print(f"demo finished in {time.perf_counter() - t0:.0f} s; run: {config_path.parent}")
        return summary


@dataclass
class Export:
    """Write the map in the dataset's own frame: its splats (3DGS .ply, as ns-export's but not normalised),
    the landmarks (.ply, votes and views as scalar fields) and a COLMAP text model of the training cameras
    and the localized queries, with the landmarks as points."""

    load_config: Path
    """config.yml of an `ns-train ulfloc` run."""
    output_dir: Path
    """Folder for splat.ply, landmarks.ply and colmap/."""
    landmarks: Optional[Path] = None
    """Landmark file (default: landmarks.pt beside config.yml)."""
    localization: Optional[Path] = None
    """A `localize` output folder: its localized queries join the COLMAP model."""
    data: Optional[Path] = None
    """Dataset folder, if it moved since training (read only for landmark files without training cameras)."""

    def main(self) -> dict:
        from ..common.cameras import PosedCamera, split_cameras
        from ..export import base_colors, gaussians_in_dataset_frame, write_colmap_model, write_landmarks_ply, write_splat_ply
        from ..loading import load_landmarks, load_map
        from ..localization.run import results_of

        tm = load_map(self.load_config, "cpu", self.data)
        g = gaussians_in_dataset_frame(tm.model, tm.frame)
        written = {"splats": write_splat_ply(self.output_dir / "splat.ply", g)}
        lm = load_landmarks(self.landmarks or _default_landmarks(self.load_config), tm)
        rgb = base_colors(g["features_dc"][lm.gaussian_ids.long().numpy()], tm.model.features_rest.shape[1] > 0)
        xyz = lm.xyz.double().numpy()
        write_landmarks_ply(self.output_dir / "landmarks.ply", xyz, rgb, lm.votes.numpy(), lm.views.numpy())
        stored = lm.info.get("train_cameras")
        cameras = ([PosedCamera(c["name"], np.array(c["K"]), *c["size"], np.array(c["w2c"])) for c in stored]
                   if stored is not None else split_cameras(tm.train_outputs))
        written.update(landmarks=len(lm), train_cameras=len(cameras), queries=0)
        if self.localization is not None:
            names = {c.name for c in cameras}
            results = results_of(self.localization / "results.json")
            unknown = sum(r.success and r.camera is None for r in results)
            if unknown:
                CONSOLE.print(f"[yellow]{self.localization / 'results.json'}: {unknown} localized queries name no camera "
                              "(localized by an older version); they are left out of the COLMAP model")
            for r in results:
                if r.success and r.camera is not None:
                    W, H, fx, fy, cx, cy = r.camera
                    name = r.name if r.name not in names else f"query/{r.name}"
                    cameras.append(PosedCamera(name, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), int(W), int(H),
                                               r.pose_w2c))
                    written["queries"] += 1
        write_colmap_model(self.output_dir / "colmap", cameras, xyz, rgb)
        CONSOLE.print(f"{written['splats']} splats, {len(lm)} landmarks, {written['train_cameras']} training cameras "
                      f"and {written['queries']} localized queries in the dataset's frame -> {self.output_dir}")
        return written


def print_summary(summary: dict, where: Path) -> None:
    unit = summary["units"]["translation"]
    table = Table(title="localization summary")
    for col in ("stage", "queries", "failed", f"median t ({unit})", "median R (deg)", "recall"):
        table.add_column(col)
    fmt = lambda v: "-" if v is None or v == float("inf") else f"{v:.3g}"  # noqa: E731
    for stage in ("coarse", "final"):
        s = summary.get(stage)
        if s:
            rec = ", ".join(f"{k}: {100 * v:.0f}%" for k, v in s["recall"].items())
            table.add_row(stage, str(s["queries"]), str(s["failed"]), fmt(s["median_translation"]),
                          fmt(s["median_rotation"]), rec)
    CONSOLE.print(table)
    if summary.get("failures_by_kind"):
        CONSOLE.print("failed: " + ", ".join(f"{n} {k}" for k, n in summary["failures_by_kind"].items()))
    if summary.get("queries_per_second"):
        CONSOLE.print(f"{summary['queries_per_second']:.2f} queries/s ({summary['seconds_per_query']:.2f} s per query)")
    elif summary.get("seconds_per_query"):
        CONSOLE.print(f"{summary['seconds_per_query']:.2f} s per query")
    CONSOLE.print(f"outputs in {where}")


COMMANDS = {"build-landmarks": BuildLandmarks, "localize": Localize, "evaluate": Evaluate, "export": Export,
            "consistency": Consistency, "demo": Demo}


def entrypoint() -> None:
    cmd = tyro.extras.subcommand_cli_from_dict(COMMANDS, description=__doc__)
    with reported("ns-localize"):
        cmd.main()


if __name__ == "__main__":
    entrypoint()
