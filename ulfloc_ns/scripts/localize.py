"""`ns-localize`: build landmarks, localize queries, evaluate poses, run the demo.

    ns-localize build-landmarks --load-config outputs/.../config.yml [--features xfeat] [--num-landmarks 20000]
    ns-localize localize --load-config outputs/.../config.yml [--queries test | --queries DIR --intrinsics FILE] --output-dir DIR
    torchrun --nproc-per-node 4 -m ulfloc_ns.scripts.localize localize ...   (queries sharded over 4 GPUs)
    ns-localize evaluate --poses DIR/poses.txt --load-config outputs/.../config.yml
    ns-localize demo
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import tyro
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from typing_extensions import Annotated

from ..landmarks.build import LandmarkConfig
from ..localization.localize import LocalizeConfig

CONSOLE = Console()
Flat = tyro.conf.arg(name="")


def _progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                    console=CONSOLE)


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
    data: Optional[Path] = None
    """Dataset folder, if it moved since training."""

    def main(self) -> Path:
        from ..landmarks.build import RenderedViews, build_landmarks
        from ..loading import load_map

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
    output_dir: Path
    landmarks: Optional[Path] = None
    superpoint_weights: Optional[Path] = None
    device: Optional[str] = None
    data: Optional[Path] = None

    def main(self) -> dict:
        from ..evaluation.plots import consistency_histogram
        from ..landmarks.build import consistency_report, consistency_summary
        from ..landmarks.io import Landmarks
        from ..loading import load_map

        lm = Landmarks.load(self.landmarks or _default_landmarks(self.load_config))
        values = consistency_report(load_map(self.load_config, self.device, self.data), lm, self.device,
                                    self.superpoint_weights)
        summary = consistency_summary(values)
        self.output_dir.mkdir(parents=True, exist_ok=True)
        (self.output_dir / "consistency.json").write_text(json.dumps(summary, indent=1))
        consistency_histogram(values, self.output_dir / "consistency.png")
        CONSOLE.print(summary)
        return summary


@dataclass
class Localize:
    """Localize queries: coarse PnP against the landmarks, then render-and-match refinement."""

    load_config: Path
    output_dir: Path
    landmarks: Optional[Path] = None
    """Landmark file (default: landmarks.pt beside config.yml)."""
    queries: str = "test"
    """'test' (the dataset's query split, with ground truth) or a folder of images."""
    intrinsics: Optional[Path] = None
    """For a query folder: hloc's 'name MODEL W H params...' lines."""
    settings: Annotated[LocalizeConfig, Flat] = field(default_factory=LocalizeConfig)
    superpoint_weights: Optional[Path] = None
    thresholds: Literal["indoor", "outdoor"] = "indoor"
    """Recall thresholds: indoor 5cm/5deg, 2cm/2deg, 1cm/1deg; outdoor 50cm/5deg, 15cm/5deg, 10cm/5deg."""
    scene_units: bool = False
    """Report translations in scene units (datasets without metric scale) instead of cm."""
    pictures: bool = False
    """Also write PNGs: query beside the render at the final pose with the coarse inliers, and the error curve."""
    device: Optional[str] = None
    data: Optional[Path] = None

    def main(self) -> Optional[dict]:
        """Under torchrun each process takes a shard of the queries on its own GPU (LOCAL_RANK) and rank 0
        writes the merged outputs; other ranks return None."""
        import torch

        from ..dataparsers.base import DatasetError
        from ..features import load_extractor
        from ..landmarks.io import Landmarks
        from ..loading import load_map
        from ..localization.distributed import Shard
        from ..localization.localize import Localizer, folder_queries, run_queries, split_queries

        shard = Shard.from_env()
        device = self.device or (f"cuda:{shard.local_rank}" if torch.cuda.is_available() else "cpu")
        lm = Landmarks.load(self.landmarks or _default_landmarks(self.load_config))
        tm = load_map(self.load_config, device, self.data)
        ext = load_extractor(lm.info.get("features", "xfeat"), self.settings.num_keypoints, self.superpoint_weights, device)
        pictures = self.output_dir / "pictures" if self.pictures else None
        loc = Localizer(lm, ext, self.settings, tm.model, tm.frame, pictures)
        if self.queries == "test":
            queries = list(split_queries(tm.split_outputs("test"), shard))
        else:
            if self.intrinsics is None:
                raise DatasetError(f"{self.queries}: a query folder needs --intrinsics")
            queries = list(folder_queries(Path(self.queries), self.intrinsics, shard))
        with _progress() as bar:
            task = bar.add_task(f"localizing (process {shard.rank + 1} of {shard.world_size})", total=len(queries))
            summary = run_queries(loc, queries, self.output_dir, self.thresholds, self.scene_units,
                                  progress=lambda: bar.advance(task), shard=shard)
        shard.close()
        if summary is None:
            return None
        if device.startswith("cuda"):
            summary["peak_gpu_memory_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
            (self.output_dir / "summary.json").write_text(json.dumps(summary, indent=1))
        if pictures is not None:
            from ..evaluation.plots import error_curve

            error_curve(json.loads((self.output_dir / "results.json").read_text()), pictures / "error_curve.png",
                        self.scene_units)
        print_summary(summary, self.output_dir)
        return summary


@dataclass
class Evaluate:
    """Score an hloc-format poses file against ground truth (a run's query split, or another poses file)."""

    poses: Path
    load_config: Optional[Path] = None
    """Ground truth from this run's query split."""
    gt: Optional[Path] = None
    """Ground truth as an hloc-format poses file."""
    thresholds: Literal["indoor", "outdoor"] = "indoor"
    scene_units: bool = False
    output: Optional[Path] = None
    """summary.json to write (default: beside the poses file)."""
    data: Optional[Path] = None

    def main(self) -> dict:
        from ..dataparsers.base import DatasetError
        from ..evaluation.metrics import THRESHOLDS, pose_error, summarize
        from ..evaluation.poses import read_poses

        est = read_poses(self.poses)
        if self.gt is not None:
            gt = read_poses(self.gt)
        elif self.load_config is not None:
            from ..loading import load_map
            from ..localization.localize import split_queries

            outputs = load_map(self.load_config, "cpu", self.data).split_outputs("test")
            gt = {q.name: q.gt_w2c for q in split_queries(outputs)}
        else:
            raise DatasetError("evaluate needs --gt or --load-config for the ground truth")
        unit_scale, unit = (1.0, "units") if self.scene_units else (100.0, "cm")
        errors = [pose_error(est[n], T) if n in est else None for n, T in gt.items()]
        summary = {"refined": summarize(errors, THRESHOLDS[self.thresholds], unit_scale, unit),
                   "missing": sorted(set(gt) - set(est))}
        out = self.output or self.poses.parent / "summary.json"
        out.write_text(json.dumps(summary, indent=1))
        print_summary(summary, out.parent)
        return summary


@dataclass
class Demo:
    """The whole pipeline on the embedded synthetic scene: generate, train, build landmarks, localize."""

    output_dir: Path = Path("outputs/demo")
    steps: Optional[int] = None
    """Training iterations (default: 3000 on a GPU, 400 with the CPU rasterizer)."""
    device: Optional[str] = None

    def main(self) -> dict:
        import torch

        from ..dataparsers.posed_colmap import PosedColmapDataParserConfig
        from ..synthetic import SyntheticConfig, generate, write_scene
        from ..training import make_config, train

        device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
        steps = self.steps or (3000 if device.startswith("cuda") else 400)
        t0 = time.perf_counter()
        CONSOLE.rule("1/4 synthetic scene")
        scene_dir = write_scene(generate(SyntheticConfig()), self.output_dir / "scene")
        CONSOLE.rule(f"2/4 training ulfloc for {steps} steps on {device}")
        cfg = make_config(PosedColmapDataParserConfig(data=scene_dir, cache_dir=self.output_dir / "cache"),
                          self.output_dir / "runs", max_steps=steps, device=device)
        config_path = train(cfg)
        CONSOLE.rule("3/4 landmarks")
        BuildLandmarks(config_path, device=device).main()
        CONSOLE.rule("4/4 localization")
        # The tests' settings. On the CPU the 160x120 queries are refined at 320 px: 640-px renders of the
        # short-trained map are slow there, and were less accurate (0.65 against 0.33 deg from 2 deg off).
        settings = LocalizeConfig(mutual=True, min_inliers=10, refine_iters=2,
                                  refine_long_edge=640 if device.startswith("cuda") else 320)
        summary = Localize(config_path, self.output_dir / "localization", settings=settings, device=device).main()
        CONSOLE.print(f"demo finished in {time.perf_counter() - t0:.0f} s; run: {config_path.parent}")
        return summary


def print_summary(summary: dict, where: Path) -> None:
    table = Table(title="localization summary")
    for col in ("stage", "queries", "failed", "median t", "median R (deg)", "recall"):
        table.add_column(col)
    for stage in ("coarse", "refined"):
        s = summary.get(stage)
        if not s:
            continue
        t = next(v for k, v in s.items() if k.startswith("median_translation"))
        unit = next(k for k in s if k.startswith("median_translation")).rsplit("_", 1)[1]
        rec = ", ".join(f"{k}: {100 * v:.0f}%" for k, v in s["recall"].items())
        table.add_row(stage, str(s["num_queries"]), str(s["num_failed"]), f"{t:.2f} {unit}", f"{s['median_rotation_deg']:.2f}", rec)
    CONSOLE.print(table)
    if summary.get("seconds_per_query"):
        CONSOLE.print(f"{1 / summary['seconds_per_query']:.2f} queries/s")
    CONSOLE.print(f"outputs in {where}")


COMMANDS = {"build-landmarks": BuildLandmarks, "localize": Localize, "evaluate": Evaluate, "consistency": Consistency,
            "demo": Demo}


def entrypoint() -> None:
    from ..dataparsers.base import DatasetError
    from ..evaluation.poses import PoseFileError
    from ..landmarks.io import LandmarkFileError

    cmd = tyro.extras.subcommand_cli_from_dict(COMMANDS, description=__doc__)
    try:
        cmd.main()
    except (DatasetError, LandmarkFileError, PoseFileError, FileNotFoundError) as e:
        print(f"ns-localize: error: {e}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    entrypoint()
