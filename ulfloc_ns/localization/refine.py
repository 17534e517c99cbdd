"""Refinement of a coarse pose against the trained map: render-and-match, the reference views, direct alignment.

Render-and-match (the paper's dense stage): render RGB + depth at the current pose, match dense
features of render and query (`dense.py`), lift the render's pixels with its depth, PnP again. A
round's pose replaces the current one only when it has `min_inliers` PnP inliers and `min_inlier_ratio`
of the round's correspondences, and on them its robust (MSAC) reprojection cost is at most the current
pose's. Its matches live on a 1/8 grid with learned sub-cell
offsets, which leaves errors of a few tenths of a pixel.

Then `references.py` matches the query with the real training images nearest its pose and solves
PnP on the points those sharp images triangulate: past the map's precision.

Direct alignment (`align.py`) runs where that stage does not replace the pose (or is off): it starts
from whichever of the coarse and render-and-match poses a render fits best on held-out pixels and
aligns the render to the query photometrically; the reference views are then tried again from its
pose. Where they replace the pose, the pose they started from only picked the views, so aligning first
would cost the most of any stage for the same result (`AlignConfig.when`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from ..features import Extractor
from ..common.device import to_device
from ..common.geometry import SimilarityTransform, nearest_rotation, pose_error, scale_intrinsics
from ..common.timing import Stopwatch
from .align import AlignConfig, align
from .dense import DenseMatchConfig, dense_matches, lift
from .pnp import count_inliers, msac_cost, solve_pnp
from .references import ReferenceConfig, References


def render_support(rounds: List[dict]) -> Tuple[int, int]:
    """(fitting, correspondences): how many of a render's dense correspondences fit the pose, from the
    rounds' stats of `Refiner.render_and_match`: the last kept round's PnP inliers, or, when no round was
    kept, the first round's matches agreeing with the coarse pose."""
    kept = [r for r in rounds if r["accepted"]]
    return (kept[-1]["inliers"], kept[-1]["correspondences"]) if kept else \
        (rounds[0]["previous_pose_inliers"], rounds[0]["correspondences"])


@dataclass
class RefineConfig:
    iters: int = 1
    """Render-and-match rounds (the first one that is not kept ends them). A second round, rendered at the
    first one's pose, improved render-and-match's own result (session 7), but not the reference views'
    after it: on seven maps one round gave medians within 0.5 % of two rounds' and the same or higher
    recall, at 30 to 40 % more queries/s on a CPU (docs/benchmarks.md, session 20)."""
    long_edge: int = 640
    """Working resolution of render-and-match (sides rounded to multiples of 32). Smaller queries are
    enlarged and the map rendered at this size: the 1/8 matching grid errs by a few pixels whatever the
    size (on the synthetic scene's true Gaussians, 160x120 queries refine to 0.6 deg at their own size
    and to 0.13 deg at 640)."""
    reproj: float = 8.0
    """RANSAC threshold of render-and-match in pixels for a 640-px working long edge, scaled likewise."""
    min_inliers: int = 30
    """Fewest PnP inliers for a render-and-match round's pose, and fewest dense matches agreeing with the
    coarse pose for a render to support it. Wrong poses (blurred noise, photos of another scene) reached
    16 and 11 (the rounds' correspondences are LGCV's locally consistent clusters, which a wrong pose can
    fit); our maps' test queries 111 to 924, and 72 to 924 agreeing with their coarse poses
    (docs/benchmarks.md, session 17)."""
    min_inlier_ratio: float = 0.5
    """Smallest fraction of a round's correspondences that its pose must have as inliers: wrong poses had
    25 to 50 %, the rounds of our maps' test queries 68 to 100 %."""
    unconfirmed_ratio: float = 0.8
    """Fraction of the render's dense correspondences fitting the pose (the last kept round's PnP inliers,
    or, when no round was kept, the first round's matches agreeing with the coarse pose) with which the
    render supports the pose alone; under it the reference views' PnP must also find
    `references.min_inliers` inliers. Upside-down photos of Strecha's repetitive facades reached 42 to
    65 % (40 to 105 matches) with 5 to 14 reference-view inliers; the test queries of our maps have 71 to
    100 %, and those under 80 % 59 to 125 reference-view inliers (docs/benchmarks.md, session 24)."""
    dense: DenseMatchConfig = field(default_factory=DenseMatchConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    """Direct alignment (after the render-and-match rounds)."""
    references: ReferenceConfig = field(default_factory=ReferenceConfig)
    """The last stage: PnP on points triangulated in the training images nearest the pose."""
    background: float = 0.5
    """Grey level behind the render (uncovered pixels never match: their cells are masked)."""


Renders = Dict[bytes, Tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
"""One query's renders (RGB, depth, alpha) by viewmat, intrinsics and size (`_render_key`)."""


def _render_key(view: torch.Tensor, K: torch.Tensor, W: int, H: int) -> bytes:
    """The exact float32 model-frame viewmat [4,4] and K [3,3] and the size: equal keys, equal renders."""
    return view.float().cpu().numpy().tobytes() + K.float().cpu().numpy().tobytes() + np.array([W, H]).tobytes()


class Refiner:
    def __init__(self, model, frame: SimilarityTransform, extractor: Extractor, cfg: RefineConfig,
                 references: Optional[References] = None):
        """`model` renders the map like `GaussianMap.render` (model-frame OpenCV viewmats); `frame` maps
        dataset poses and points to the model's frame; `references`, the training views with the stage's
        settings (`References.of_map(tm, cfg.references)`; None when it is off), enable the last stage."""
        self.model, self.frame, self.extractor, self.cfg = model, frame, extractor, cfg
        self.references = references

    def working_size(self, W: int, H: int) -> Tuple[int, int]:
        """Render-and-match resolution: long edge `long_edge`, sides multiples of 32."""
        s = self.cfg.long_edge / max(W, H)
        return max(32, round(W * s / 32) * 32), max(32, round(H * s / 32) * 32)

    def render(self, pose: np.ndarray, K: np.ndarray, W: int, H: int, renders: Optional[Renders] = None):
        """The map seen from `pose` (dataset w2c) with pinhole K at W x H: RGB [3,H,W] on a grey
        background, depth [H,W] (model units), alpha [H,W], and the model-frame viewmat [4,4]. The
        render is kept in `renders` when given (and taken from there when it is already in it)."""
        view = to_device(self.frame.viewmat_to_model(torch.from_numpy(pose)).float(), self.extractor.device)
        return (*self.render_view(view, torch.as_tensor(K).float(), W, H, renders, keep=True), view)

    def render_view(self, view: torch.Tensor, K: torch.Tensor, W: int, H: int, renders: Optional[Renders] = None,
                    keep: bool = False):
        """`render` at a model-frame viewmat [4,4]: RGB [3,H,W], depth [H,W], alpha [H,W]; taken from
        `renders` when this query's render-and-match already made it, and with `keep` added there."""
        key = None if renders is None else _render_key(view, K, W, H)
        if key is not None and key in renders:
            return renders[key]
        with torch.no_grad():
            render, alpha, _ = self.model.render(view[None], K[None], W, H, "RGB+ED")
        rgb = (render[0, ..., :3] + (1 - alpha[0]) * self.cfg.background).clamp(0, 1).permute(2, 0, 1)
        out = rgb, render[0, ..., 3], alpha[0, ..., 0]
        if keep and key is not None:
            renders[key] = out
        return out

    def needed_inliers(self, correspondences: int) -> int:
        """PnP inliers a render-and-match round's pose needs among its correspondences."""
        return max(self.cfg.min_inliers, math.ceil(self.cfg.min_inlier_ratio * correspondences))

    def match_once(self, pose: np.ndarray, fq: torch.Tensor, K: np.ndarray, W: int, H: int, watch: Stopwatch,
                   renders: Optional[Renders] = None):
        """One render-and-match round from `pose` (dataset w2c), its render kept in `renders`. Returns the
        new pose (None when not accepted), stats and the round's correspondences: query pixels [N,2],
        points [N,3] (dataset frame) and the RANSAC threshold in query pixels."""
        dev = self.extractor.device
        Ww, Hw = self.working_size(W, H)
        Kw = scale_intrinsics(torch.from_numpy(K), Ww / W, Hw / H)
        with watch("render"):
            rgb, depth, alpha, view = self.render(pose, Kw.numpy(), Ww, Hw, renders)
        with watch("extract"):
            fr = self.extractor.dense(rgb[None], raw=True)[0]
        with watch("match"):
            q_px, r_px, stats = dense_matches(fq, fr, alpha, self.cfg.dense, self.extractor)
            X, valid = lift(r_px.double(), depth.double(), alpha.double(), to_device(Kw.double(), dev), view.double(),
                         self.cfg.dense.min_alpha)
            p3d = self.frame.points_to_dataset(X.cpu()).numpy()
            p2d = (q_px[valid].double().cpu() * torch.tensor([W / Ww, H / Hw], dtype=torch.float64)).numpy()
        thr = self.cfg.reproj * max(Ww, Hw) / 640 * W / Ww  # in query pixels
        stats["correspondences"] = len(p2d)
        with watch("pnp"):
            res = solve_pnp(p2d, p3d, K, W, H, thr, max_iterations=1000, min_iterations=100)
            stats["previous_pose_inliers"] = count_inliers(pose, p2d, p3d, K, thr)
            stats["previous_pose_cost"] = msac_cost(pose, p2d, p3d, K, thr)
        stats["inliers"] = 0 if res is None else res.num_inliers
        # Inlier counts tie when the threshold is loose (2,547 against 2,549 on the demo map, for a pose
        # 30 % closer to the truth): the robust cost that PnP minimises decides instead.
        stats["accepted"] = False
        if res is not None:
            stats["pose_w2c"], stats["cost"] = res.w2c.tolist(), msac_cost(res.w2c, p2d, p3d, K, thr)
            stats["accepted"] = (res.num_inliers >= self.needed_inliers(len(p2d))
                                 and stats["cost"] <= stats["previous_pose_cost"])
        return (res.w2c if stats["accepted"] else None), stats, (p2d, p3d, thr)

    def render_and_match(self, pose: np.ndarray, image: torch.Tensor, K: np.ndarray, watch: Optional[Stopwatch] = None,
                         renders: Optional[Renders] = None, raw: Optional[torch.Tensor] = None):
        """`iters` rounds from `pose` (dataset w2c) for an image [3,H,W] in [0,1] with pinhole K: the final
        pose, each round's stats and the last round's correspondences (see `match_once`); the rounds'
        renders are kept in `renders`. `raw`: the extractor's raw dense output over the whole image from
        the detection (`Keypoints.raw`), used when its grid is the working size's, as for queries detected
        at the landmarks' 640-px long edge (640x480 as it is, 160x120 enlarged to 640x480, 1080x1920 shrunk
        to 360x640, which the network rounds to 352x640)."""
        H, W = image.shape[-2:]
        Ww, Hw = self.working_size(W, H)
        watch = watch or Stopwatch()
        if raw is not None and tuple(raw.shape[-2:]) == (Hw // 8, Ww // 8):
            fq = raw
        else:
            with watch("extract"):
                resized = F.interpolate(image[None], (Hw, Ww), mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
                fq = self.extractor.dense(resized, raw=True)[0]
        rounds = []
        for _ in range(self.cfg.iters):
            new, stats, matches = self.match_once(pose, fq, K, W, H, watch, renders)
            rounds.append(stats)
            if new is None:
                break  # a round from the same pose would render, match and solve the same again
            pose = new
        return pose, rounds, matches

    def align(self, image: torch.Tensor, K: np.ndarray, poses: List[np.ndarray],
              renders: Optional[Renders] = None) -> Tuple[np.ndarray, dict]:
        """Direct alignment of an image [3,H,W] in [0,1] with pinhole K, from the best fitting of the
        earlier stages' poses (dataset w2c); at most `align.long_edge` pixels (never enlarged), at
        render-and-match's working size when that has the same long edge. A start that render-and-match
        rendered at this size is not rendered again (`renders`)."""
        H, W = image.shape[-2:]
        s = min(1.0, self.cfg.align.long_edge / max(W, H))
        Wa, Ha = max(1, round(W * s)), max(1, round(H * s))
        Ww, Hw = self.working_size(W, H)
        if self.cfg.iters > 0 and max(Ww, Hw) == max(Wa, Ha):
            # render-and-match's long edge too, its sides rounded to multiples of 32 (360x640 -> 352x640):
            # aligning at its size shares its renders of the starts
            Wa, Ha = Ww, Hw
        query = image if (Wa, Ha) == (W, H) else F.interpolate(image[None], (Ha, Wa), mode="area")[0]
        Ka = to_device(scale_intrinsics(torch.from_numpy(K), Wa / W, Ha / H).float(), image.device)
        views = [to_device(self.frame.viewmat_to_model(torch.from_numpy(p)).float(), image.device) for p in poses]
        view, stats = align(lambda v: self.render_view(v, Ka, Wa, Ha, renders), query, Ka, views, self.cfg.align)
        return nearest_rotation(self.frame.viewmat_to_dataset(view.double().cpu()).numpy()), stats

    def refine(self, pose: np.ndarray, image: torch.Tensor, pixels: np.ndarray, K: np.ndarray,
               watch: Optional[Stopwatch] = None, raw: Optional[torch.Tensor] = None) -> Tuple[np.ndarray, dict, Optional[str]]:
        """The stages from a coarse pose (dataset w2c) for an image [3,H,W] in [0,1] with pinhole K;
        `pixels` is the same image as [H,W,3] uint8, which the reference views' SIFT reads; `raw` as in
        `render_and_match`.

        Returns:
            the refined pose; per stage its stats, how far it moved the pose (distance, degrees) and its
            time in seconds (when direct alignment ran, the reference views' try before it is under
            `references.before_align`, and where alignment kept the pose that try's result is reused:
            `references.reused`); and, when the renders do not support the pose, why (the pose is
            then not to be reported): no render-and-match round found `min_inliers`, and the first
            round's dense correspondences agree with the coarse pose fewer times.
        """
        out: dict = {}
        coarse, matches, renders = pose, None, {}
        watch = watch or Stopwatch()
        if self.cfg.iters > 0:
            t0 = time.perf_counter()
            pose, rounds, matches = self.render_and_match(pose, image, K, watch, renders, raw)
            out["render_and_match"] = {"rounds": rounds, "moved": pose_error(pose, coarse),
                                       "seconds": time.perf_counter() - t0}
            if not any(r["accepted"] for r in rounds) and rounds[0]["previous_pose_inliers"] < self.cfg.min_inliers:
                r = rounds[0]
                return coarse, out, (f"render at the coarse pose: {r['previous_pose_inliers']} of {r['correspondences']} "
                                     f"dense matches agree with it (< {self.cfg.min_inliers}), PnP finds {r['inliers']} "
                                     f"(< {self.needed_inliers(r['correspondences'])})")
        H, W = pixels.shape[:2]
        query_sift, first, first_from = None, None, pose
        if self.references is not None and self.cfg.align.rounds > 0 and self.cfg.align.when == "fallback":
            # the reference views first, alignment only if they keep the pose (see the module docstring)
            t0 = time.perf_counter()
            with watch("references"):
                query_sift = self.references.query_features(pixels)
                new, first = self.references.refine(pose, query_sift, K, W, H)
            first.update(moved=pose_error(new, pose), seconds=time.perf_counter() - t0)
            if first["replaced"]:
                out["references"] = first
                return new, out, None
        if self.cfg.align.rounds > 0:
            t0 = time.perf_counter()
            before = pose
            with watch("align"):
                pose, stats = self.align(image, K, [coarse, pose] if self.cfg.iters > 0 else [coarse], renders)
            if matches is not None:
                # The matches are evidence the photometric fit never saw: a pose that explains far fewer
                # of them than the matched pose has drifted into a flaw of the map.
                with watch("pnp"):
                    support = [count_inliers(p, matches[0], matches[1], K, matches[2]) for p in (pose, before)]
                stats["match_support"] = support
                if support[0] < self.cfg.align.min_match_support * support[1]:
                    pose, stats["stopped"] = before, stats["stopped"] + "; undone: contradicts the matches"
            out["align"] = {**stats, "moved": pose_error(pose, before), "seconds": time.perf_counter() - t0}
        if first is not None and np.array_equal(pose, first_from):
            # alignment kept the pose the first try started from: a second try would repeat it
            out["references"] = {**first, "seconds": 0.0, "reused": True, "before_align": first}
        elif self.references is not None:
            t0 = time.perf_counter()
            before = pose
            with watch("references"):
                if query_sift is None:  # else the try before alignment made it
                    query_sift = self.references.query_features(pixels)
                pose, stats = self.references.refine(pose, query_sift, K, W, H)
            out["references"] = {**stats, "moved": pose_error(pose, before), "seconds": time.perf_counter() - t0}
            if first is not None:
                out["references"]["before_align"] = first
        return pose, out, None
