"""Localize queries against a landmark file and (for refinement) the trained map; write hloc-style outputs.

Per query: detect keypoints, match them to the landmarks, PnP (coarse); then `refine_iters` rounds of
render-and-match (see `refine.py`). A round's pose replaces the current one only when, on that round's
dense correspondences, it has at least as many inliers as the current pose. A query that cannot be
localized is reported as failed with its reason; it never gets a made-up pose.

Outputs (all in the dataset's frame and units): `results.jsonl` (one line per finished query, appended
and flushed, which is what resuming reads), then `results.json`, `poses.txt` (hloc) and `summary.json`.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, Iterator, List, Literal, Optional, Tuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs

from ..dataparsers.base import DatasetError, undistort
from ..dataparsers.posed_colmap import opencv_distortion
from ..evaluation.metrics import THRESHOLDS, pose_error, summarize
from ..evaluation.poses import write_poses
from ..features import Extractor
from ..landmarks.io import Landmarks
from ..render.geometry import SimilarityTransform, scale_intrinsics
from .coarse import match_landmarks
from .distributed import Shard
from .pnp import count_inliers, solve_pnp
from .refine import DenseMatchConfig, dense_matches, lift


@dataclass
class LocalizeConfig:
    num_keypoints: int = 2048
    match_threshold: float = 0.0
    """Minimum cosine similarity of a keypoint-landmark match."""
    mutual: bool = False
    coarse_reproj: float = 12.0
    """RANSAC threshold in pixels for a 640-px long edge (the paper's 12 px on 7-Scenes), scaled with the
    query's long edge."""
    min_inliers: int = 15
    refine_iters: int = 1
    refine_long_edge: int = 640
    """Working resolution of the refinement (sides rounded to multiples of 32). Smaller queries are
    enlarged and the map rendered at this size: the 1/8 matching grid errs by a few pixels whatever the
    size (on the synthetic scene's true Gaussians, 160x120 queries refine to 0.6 deg at their own size
    and to 0.13 deg at 640)."""
    refine_reproj: float = 8.0
    """RANSAC threshold of the refinement in pixels for a 640-px working long edge, scaled likewise."""
    dense: DenseMatchConfig = field(default_factory=DenseMatchConfig)
    background: float = 0.5
    """Grey level behind the render (uncovered pixels never match: their cells are masked)."""


@dataclass
class Query:
    name: str
    image: Optional[np.ndarray]  # [H,W,3] uint8 RGB, undistorted; None when unreadable
    K: np.ndarray  # [3,3] pinhole
    gt_w2c: Optional[np.ndarray] = None
    error: Optional[str] = None  # why the query cannot be used
    path: Optional[Path] = None
    index: int = 0  # position in the full query list (the order of the outputs)


def _to_list(T: Optional[np.ndarray]):
    return None if T is None else np.asarray(T).tolist()


class Localizer:
    def __init__(self, landmarks: Landmarks, extractor: Extractor, cfg: LocalizeConfig, model=None,
                 frame: Optional[SimilarityTransform] = None, pictures: Optional[Path] = None):
        """`model` (an UlflocModel) and `frame` (dataset -> model transform) are needed for refinement;
        `pictures` is a folder for per-query PNGs."""
        self.cfg, self.extractor, self.model, self.frame, self.pictures = cfg, extractor, model, frame, pictures
        self._inlier_keypoints = np.zeros((0, 2))
        dev = extractor.device
        self.lm_xyz = landmarks.xyz.double().numpy()
        self.lm_desc = landmarks.descriptors.to(dev).float()
        self.long_edge = landmarks.info.get("long_edge")  # queries are detected at the map's resolution
        if self.lm_desc.shape[1] != extractor.dim:
            raise ValueError(f"landmarks have {self.lm_desc.shape[1]}-D descriptors, {extractor.name} gives {extractor.dim}-D")

    def coarse(self, image: torch.Tensor, K: np.ndarray):
        kp = self.extractor.detect_resized(image, self.long_edge)
        H, W = image.shape[-2:]
        out = {"keypoints": len(kp.keypoints)}
        if len(kp.keypoints) < 4:
            return None, out, "too few keypoints"
        qi, li = match_landmarks(kp.descriptors, self.lm_desc, self.cfg.match_threshold, self.cfg.mutual)
        out["matches"] = len(qi)
        res = solve_pnp(kp.keypoints[qi].double().cpu().numpy(), self.lm_xyz[li.cpu().numpy()], K, W, H,
                        self.cfg.coarse_reproj * max(W, H) / 640)
        out["inliers"] = 0 if res is None else res.num_inliers
        if res is not None:
            self._inlier_keypoints = kp.keypoints[qi].cpu().numpy()[res.inliers]
        if res is None or res.num_inliers < self.cfg.min_inliers:
            return None, out, f"coarse PnP: {out['inliers']} inliers < {self.cfg.min_inliers}"
        out["pose_w2c"] = _to_list(res.w2c)
        return res.w2c, out, None

    def working_size(self, W: int, H: int):
        """Refinement resolution: long edge `refine_long_edge`, sides multiples of 32."""
        s = self.cfg.refine_long_edge / max(W, H)
        return max(32, round(W * s / 32) * 32), max(32, round(H * s / 32) * 32)

    def render(self, pose: np.ndarray, K: np.ndarray, W: int, H: int):
        """The map seen from `pose` (dataset w2c) with pinhole K at W x H: RGB [3,H,W] on a grey
        background, depth [H,W] (model units), alpha [H,W], and the model-frame viewmat [4,4]."""
        dev = self.extractor.device
        view = self.frame.viewmat_to_model(torch.from_numpy(pose)).float().to(dev)
        with torch.no_grad():
            render, alpha, _ = self.model.render(view[None], torch.as_tensor(K).float().to(dev)[None], W, H, "RGB+ED")
        rgb = (render[0, ..., :3] + (1 - alpha[0]) * self.cfg.background).clamp(0, 1).permute(2, 0, 1)
        return rgb, render[0, ..., 3], alpha[0, ..., 0], view

    def refine_once(self, pose: np.ndarray, fq: torch.Tensor, K: np.ndarray, W: int, H: int):
        """One render-and-match round from `pose` (dataset w2c). Returns (new pose or None, stats)."""
        dev = self.extractor.device
        Ww, Hw = self.working_size(W, H)
        Kw = scale_intrinsics(torch.from_numpy(K), Ww / W, Hw / H)
        rgb, depth, alpha, view = self.render(pose, Kw.numpy(), Ww, Hw)
        fr = self.extractor.dense(rgb[None], raw=True)[0]
        q_px, r_px, stats = dense_matches(fq, fr, alpha, self.cfg.dense, self.extractor)
        X, ok = lift(r_px.double(), depth.double(), alpha.double(), Kw.double().to(dev), view.double(),
                     self.cfg.dense.min_alpha)
        p3d = self.frame.points_to_dataset(X.cpu()).numpy()
        p2d = (q_px[ok].double().cpu() * torch.tensor([W / Ww, H / Hw], dtype=torch.float64)).numpy()
        thr = self.cfg.refine_reproj * max(Ww, Hw) / 640 * W / Ww  # in query pixels
        stats["correspondences"] = len(p2d)
        res = solve_pnp(p2d, p3d, K, W, H, thr, max_iterations=1000, min_iterations=100)
        stats["inliers"] = 0 if res is None else res.num_inliers
        if res is None or res.num_inliers < self.cfg.min_inliers:
            stats["accepted"] = False
            return None, stats
        stats["previous_pose_inliers"] = count_inliers(pose, p2d, p3d, K, thr)
        stats["accepted"] = res.num_inliers >= stats["previous_pose_inliers"]
        stats["pose_w2c"] = _to_list(res.w2c)
        return (res.w2c if stats["accepted"] else None), stats

    def refine(self, pose: np.ndarray, image: torch.Tensor, K: np.ndarray) -> Tuple[np.ndarray, List[dict]]:
        """`refine_iters` rounds from `pose` (dataset w2c) for an image [3,H,W] in [0,1] with pinhole K:
        the final pose and each round's stats."""
        H, W = image.shape[-2:]
        Ww, Hw = self.working_size(W, H)
        resized = F.interpolate(image[None], (Hw, Ww), mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
        fq = self.extractor.dense(resized, raw=True)[0]
        rounds = []
        for _ in range(self.cfg.refine_iters):
            new, stats = self.refine_once(pose, fq, K, W, H)
            rounds.append(stats)
            pose = new if new is not None else pose
        return pose, rounds

    def localize(self, query: Query) -> dict:
        t0 = time.perf_counter()
        out: dict = {"name": query.name, "success": False, "failure": query.error}
        if query.gt_w2c is not None:
            out["gt_w2c"] = _to_list(query.gt_w2c)
        if query.error is not None:
            return out
        H, W = query.image.shape[:2]
        image = torch.from_numpy(query.image).to(self.extractor.device).permute(2, 0, 1).float() / 255.0
        pose, out["coarse"], out["failure"] = self.coarse(image, query.K)
        out["timing_s"] = {"coarse": time.perf_counter() - t0}
        if pose is None:
            return out
        out["refine"] = []
        if self.cfg.refine_iters > 0 and self.model is not None:
            t1 = time.perf_counter()
            pose, out["refine"] = self.refine(pose, image, query.K)
            out["timing_s"]["refine"] = time.perf_counter() - t1
        out.update(success=True, pose_w2c=_to_list(pose))
        out["timing_s"]["total"] = time.perf_counter() - t0
        if self.pictures is not None:
            from ..evaluation.plots import query_and_render

            render = None
            if self.model is not None:
                rgb = self.render(pose, query.K, W, H)[0]
                render = (rgb.permute(1, 2, 0).cpu().numpy() * 255).astype(np.uint8)
            query_and_render(self.pictures / (query.name.replace("/", "_") + ".png"), query.image, render,
                             self._inlier_keypoints)
        if query.gt_w2c is not None:
            out["error_coarse"] = pose_error(np.array(out["coarse"]["pose_w2c"]), query.gt_w2c)
            out["error"] = pose_error(pose, query.gt_w2c)
        return out


def read_image_rgb(path: Path) -> Optional[np.ndarray]:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def split_queries(outputs: DataparserOutputs, shard: Shard = Shard()) -> Iterator[Query]:
    """A dataparser split as queries (undistorted images, pinhole K, ground truth in the dataset frame);
    only the shard's images are read."""
    c2w = outputs.transform_poses_to_original_space(outputs.cameras.camera_to_worlds, "opencv").double().numpy()
    Ks = outputs.cameras.get_intrinsics_matrices().double().numpy()
    for i, (name, path, P, K) in enumerate(zip(outputs.metadata["names"], outputs.image_filenames, c2w, Ks)):
        if not shard.takes(i):
            continue
        T = np.eye(4)
        T[:3] = P
        img = read_image_rgb(path)
        yield Query(name, img, K, np.linalg.inv(T), None if img is not None else f"{path}: cannot read the image",
                    Path(path), i)


def _folder_query(folder: Path, line: str, where: str) -> Query:
    parts = line.split()
    try:
        name, model, W, H = parts[0], parts[1], int(parts[2]), int(parts[3])
        params = np.array([float(v) for v in parts[4:]])
        f = params[:2] if model in ("PINHOLE", "OPENCV", "FULL_OPENCV") else params[:1].repeat(2)
        c = params[2:4] if model in ("PINHOLE", "OPENCV", "FULL_OPENCV") else params[1:3]
        K = np.array([[f[0], 0, c[0]], [0, f[1], c[1]], [0, 0, 1.0]])
        dist = opencv_distortion(model, params, where)
    except (ValueError, IndexError) as e:
        return Query(parts[0], None, np.eye(3), error=f"{where}: malformed intrinsics ({e})")
    except DatasetError as e:
        return Query(name, None, np.eye(3), error=str(e))
    img = read_image_rgb(folder / name)
    if img is None:
        return Query(name, None, K, error=f"{folder / name}: cannot read the image")
    if img.shape[:2] != (H, W):
        return Query(name, None, K, error=f"{where}: intrinsics say {W}x{H}, {folder / name} is {img.shape[1]}x{img.shape[0]}")
    img, K = undistort(img, K, dist)
    return Query(name, img, K)


def folder_queries(folder: Path, intrinsics: Path, shard: Shard = Shard()) -> Iterator[Query]:
    """Images of a folder with hloc's `name MODEL W H params...` intrinsics lines; undistorted here."""
    if not intrinsics.is_file():
        raise DatasetError(f"{intrinsics}: no such intrinsics file")
    lines = [(i, ln) for i, ln in enumerate(intrinsics.read_text().splitlines()) if ln.strip() and not ln.startswith("#")]
    for j, (i, line) in enumerate(lines):
        if shard.takes(j):
            q = _folder_query(folder, line, f"{intrinsics}:{i + 1}")
            q.index = j
            yield q


def _read_done(output_dir: Path) -> Dict[str, dict]:
    """Finished queries of every earlier run in `output_dir`, single-process or sharded."""
    done = {}
    for path in [output_dir / "results.jsonl", *sorted(output_dir.glob("results.rank*.jsonl"))]:
        if not path.is_file():
            continue
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
                done[r["name"]] = r
            except (json.JSONDecodeError, KeyError):
                continue  # a line cut by an interruption: that query runs again
    return done


def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def run_queries(localizer: Localizer, queries: Iterable[Query], output_dir: Path,
                thresholds: Literal["indoor", "outdoor"] = "indoor", scene_units: bool = False,
                progress=None, shard: Shard = Shard()) -> Optional[dict]:
    """Localizes every query not already finished in `output_dir`, then writes the outputs.

    Under torchrun `queries` is this process's shard: each process appends to its own
    `results.rank<r>.jsonl`; rank 0 then merges every file into the outputs a single process writes
    (results.jsonl among them) and removes the per-rank files.

    Returns:
        the summary (also in summary.json); None on ranks other than 0.
    """
    output_dir.mkdir(parents=True, exist_ok=True)
    done = _read_done(output_dir)
    log = output_dir / ("results.jsonl" if shard.world_size == 1 else f"results.rank{shard.rank}.jsonl")
    order: List[Tuple[int, str]] = []
    with log.open("a") as f:
        for q in queries:
            order.append((q.index, q.name))
            if q.name not in done:
                done[q.name] = localizer.localize(q)
                f.write(json.dumps(done[q.name]) + "\n")
                f.flush()
                os.fsync(f.fileno())
            if progress:
                progress()
    names = shard.gather_order(order)
    if names is None:
        return None
    if shard.world_size > 1:  # the other ranks' results are in their files
        done = _read_done(output_dir)
    results = [done[n] for n in names]
    if shard.world_size > 1:
        tmp = output_dir / f".tmp-{os.getpid()}-results.jsonl"
        tmp.write_text("".join(json.dumps(r) + "\n" for r in results))
        os.replace(tmp, output_dir / "results.jsonl")
        for part in output_dir.glob("results.rank*.jsonl"):
            part.unlink()
    write_poses(output_dir / "poses.txt", {r["name"]: np.array(r["pose_w2c"]) for r in results if r["success"]})
    _atomic_json(output_dir / "results.json", results)
    summary = summarize_results(results, thresholds, scene_units)
    _atomic_json(output_dir / "summary.json", summary)
    return summary


def summarize_results(results: List[dict], thresholds: str, scene_units: bool) -> dict:
    unit_scale, unit = (1.0, "units") if scene_units else (100.0, "cm")
    thr = THRESHOLDS[thresholds]
    out = {}
    for stage, key in (("refined", "error"), ("coarse", "error_coarse")):  # the peer has no coarse stage
        if results and all("gt_w2c" in r for r in results) and all(key in r for r in results if r["success"]):
            out[stage] = summarize([tuple(r[key]) if r["success"] else None for r in results], thr, unit_scale, unit)
    times = [r["timing_s"]["total"] for r in results if r.get("timing_s", {}).get("total")]
    out.update(num_queries=len(results), num_localized=sum(r["success"] for r in results),
               seconds_per_query=float(np.mean(times)) if times else None,
               failures={r["name"]: r["failure"] for r in results if not r["success"]})
    return out
