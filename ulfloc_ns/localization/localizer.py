"""The localizer: one query in, one `QueryResult` out.

Per query: detect keypoints, match them to the landmarks, PnP (coarse); then refinement against the map
(`refine.py`: render-and-match rounds, the training views nearest the pose, direct alignment where those
views do not replace the pose). A pose is reported only when the evidence supports it:
- coarse: at least `min_inliers` PnP inliers counted over distinct landmarks and distinct keypoints
  (many keypoints matched to one landmark count once), spread over at least `min_spread` of the image;
- refinement: a render of the map at the pose must support it: a render-and-match round's PnP finds
  `refine.min_inliers` inliers and `refine.min_inlier_ratio` of the round's dense correspondences, or
  `refine.min_inliers` of them agree with the coarse pose;
- intrinsics: the reference views' points (below) do not fit a focal length further than
  `refine.references.focal_tolerance` from the query's and `focal_sigmas` of the fit's standard errors (a
  wrong focal length renders like a wrong distance);
- confirmation: evidence of one kind can be a coincidence (repetitive facades turned upside down fit a
  wrong pose with over half of a render's dense matches). Where fewer than `refine.unconfirmed_ratio`
  of the render's correspondences fit the pose (without render-and-match: fewer than
  `min_inlier_ratio` of the coarse matches are inliers), the reference views' PnP on points
  triangulated in the training images (`references.py`) must find `refine.references.min_inliers`
  inliers too, and keep the pose within `confirm_degrees` (a pose turned further is not confirmed).
Where the image as it is fails, it is tried turned by 90, 180 and 270 degrees (`turns`), under the same
tests. Otherwise the query fails with its reason (`QueryResult.failure_kind`); it never gets a made-up pose.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Iterator, Optional, Tuple, Union

import cv2
import numpy as np
import torch

from ..common.arrays import unique_rows
from ..common.cameras import Camera, turned
from ..common.errors import UserError
from ..common.geometry import SimilarityTransform
from ..common.images import image_tensor
from ..common.queries import Query
from ..common.results import QueryResult
from ..common.timing import Stopwatch
from ..features import Extractor
from ..landmarks.io import Landmarks
from .coarse import match_landmarks
from .pnp import MAX_ITERATIONS, solve_pnp
from .references import References
from .refine import RefineConfig, Refiner, render_support
from .run import WORKERS, localized


COARSE_MIN_ITERATIONS = 100
"""RANSAC's fewest iterations for the coarse PnP (its success probability ends it later where the inliers
are few). With the paper's 1000 a PnP took 25.6 ms for the demo map's photos and 28.9 ms for fox x8's on
this project's 2-core CPU, with 100 19.1 and 14.2 ms: the same final poses and coarse medians, inlier
counts within 1 (docs/benchmarks.md, session 31)."""


@dataclass
class LocalizeConfig:
    num_keypoints: int = 2048
    """Keypoints detected in each query."""
    match_threshold: float = 0.0
    """Minimum cosine similarity of a keypoint-landmark match."""
    mutual: bool = False
    """Keep only mutual nearest neighbours between keypoints and landmarks."""
    coarse_reproj: float = 12.0
    """RANSAC threshold in pixels for a 640-px long edge (the paper's 12 px on 7-Scenes), scaled with the
    query's long edge."""
    min_inliers: int = 15
    """Fewest coarse PnP inliers for a pose, counted over distinct landmarks and keypoints."""
    min_spread: float = 0.02
    """Smallest fraction of the image that the convex hull of the coarse inliers must cover."""
    min_inlier_ratio: float = 0.25
    """Without render-and-match (`refine.iters` 0), no render checks the coarse pose, which then needs
    this fraction of the keypoint-landmark matches as PnP inliers, or the reference views' PnP on points
    triangulated in the training images `refine.references.min_inliers` inliers. Photos of another scene
    reach 1.7 to 8.5 % (34 to 175 inliers of 2,048, and pass the tests above), mirrored photos of
    redkitchen 14 %, and neither finds 20 reference-view inliers; the test queries of our maps have 10.4
    to 87 %, and the two without those inliers 61 and 63 % (docs/benchmarks.md, sessions 17, 18 and 24)."""
    confirm_degrees: float = 10.0
    """The reference views confirm a weakly supported pose (above) only where their PnP keeps it within
    this many degrees: the test queries of our maps were turned by at most 2.2 degrees, two upside-down
    castle photos by 161 and 166 (docs/benchmarks.md, session 25)."""
    turns: bool = True
    """Where the image as it is gets no pose, try it turned by 90, 180 and 270 degrees (a camera held on
    its side or upside down: XFeat is not rotation invariant). The turn whose coarse pose has the most
    distinct inliers is refined and checked as the image was, if it stands out (`turn_margin`)."""
    turn_margin: float = 2.0
    """A turn goes on to refinement only with this many times the distinct coarse inliers of the image as
    it is and of the other two turns: where none stands out, none is upright. The turn that makes a turned
    photo upright had 5.6 to 15 times as many on Herz-Jesus x4 and 1.7 to 13 on castle-P30 x4, the best
    turns of mirrored photos 1.1 to 1.5 (docs/benchmarks.md, session 25); with `turn_iterations` the wrong
    turns fit fewer by chance, and castle's 1.7 became 2.0, just enough (session 26)."""
    turn_iterations: int = 20000
    """RANSAC iterations (at most) of a turn's coarse PnP; the image as it is gets the paper's 100,000. A wrong
    turn fits 2.3 to 6.6 % of its matches by chance and runs them all (1 s on a CPU core, three times for a
    photo that gets no pose); 20,000 find a pose with 7 % inliers 999 times in 1,000, and the test queries
    of our maps have 10 to 57 % (docs/benchmarks.md, session 26)."""
    refine: RefineConfig = field(default_factory=RefineConfig)


@dataclass
class Coarse:
    """The coarse stage's outcome: the pose (None on failure), its stats and inlier keypoints [N,2]."""

    pose: Optional[np.ndarray]
    stats: dict
    keypoints: np.ndarray
    failure: Optional[Tuple[str, str]] = None  # (kind, why)
    raw: Optional[torch.Tensor] = None
    """The extractor's raw dense output over the query from its detection ([D,h,w], `Keypoints.raw`)."""


@dataclass
class Matched:
    """The coarse stage's keypoint-landmark matches: pixels [N,2], landmark ids [N], stats, the image's
    (H, W) and the extractor's raw dense output ([D,h,w]); no "matches" in stats: too few keypoints."""

    p2d: np.ndarray
    ids: np.ndarray
    stats: dict
    size: Tuple[int, int]
    raw: Optional[torch.Tensor]


@dataclass
class Attempt:
    """One image's way through the stages: the pose (None on failure), the coarse pose, per-stage stats,
    (failure kind, why) and the coarse inlier keypoints [N,2]."""

    pose: Optional[np.ndarray]
    coarse_pose: Optional[np.ndarray]
    stages: dict
    failure: Optional[Tuple[str, str]]
    keypoints: np.ndarray

    def unturned(self, R: np.ndarray, K: np.ndarray, K_turned: np.ndarray) -> "Attempt":
        """The attempt of an image turned by `turned` (R, its K) in the upright camera's terms."""
        T = np.eye(4)
        T[:3, :3] = R.T
        H = K @ R.T @ np.linalg.inv(K_turned)  # turned pixels -> upright pixels (a rotation about the axis)
        xy = np.c_[self.keypoints, np.ones(len(self.keypoints))] @ H.T
        return Attempt(None if self.pose is None else T @ self.pose,
                       None if self.coarse_pose is None else T @ self.coarse_pose,
                       self.stages, self.failure, xy[:, :2] / xy[:, 2:])


def unconfirmed(cfg: LocalizeConfig, coarse: dict, stages: dict) -> Optional[Tuple[str, str]]:
    """(failure kind, why) when a pose rests on evidence that could be a coincidence and the reference
    views do not confirm it (the confirmation rule of the module docstring), None when it is supported.
    `coarse` and `stages` are a query's stats (`QueryResult.stages`' coarse entry and the rest)."""
    if "render_and_match" in stages:
        fit, n = render_support(stages["render_and_match"]["rounds"])
        if fit >= cfg.refine.unconfirmed_ratio * n:
            return None
        kind, why = "refinement", (f"render-and-match: {fit} of {n} dense correspondences fit the pose "
                                   f"({100 * fit / n:.0f} % < {100 * cfg.refine.unconfirmed_ratio:g} %)")
    else:
        if coarse["inlier_ratio"] >= cfg.min_inlier_ratio:
            return None
        kind, why = "support", (f"coarse PnP: {coarse['inliers']} inliers are {100 * coarse['inlier_ratio']:.1f} % "
                                f"of the matches < {100 * cfg.min_inlier_ratio:g} %, and no render-and-match checks the pose")
    if "references" not in stages:
        return kind, f"{why}, and no reference views confirm it"
    found, needed = stages["references"].get("inliers", 0), cfg.refine.references.min_inliers
    if found < needed:
        return kind, f"{why}; the reference views' PnP finds {found} inliers (< {needed})"
    turn = stages["references"].get("moved", (0.0, 0.0))[1]
    if turn > cfg.confirm_degrees:
        return kind, f"{why}; the reference views' PnP turns it by {turn:.0f} degrees (> {cfg.confirm_degrees:g})"
    return None


def wrong_focal(cfg: LocalizeConfig, stages: dict, K: np.ndarray) -> Optional[Tuple[str, str]]:
    """("intrinsics", why) when the reference views' points fit a focal length further from K's [3,3] than
    `refine.references.focal_tolerance` and `focal_sigmas` standard errors of the fit: the render at a wrong
    focal length looks like the photo from a wrong distance, so nothing else refutes the pose. None
    otherwise, and where no reference views ran."""
    refs, rcfg = stages.get("references", {}), cfg.refine.references
    ratio, sigma = refs.get("focal_ratio"), refs.get("focal_sigma")
    if ratio is None or sigma is None or rcfg.focal_tolerance <= 0:
        return None
    off = abs(ratio - 1.0)
    if off <= rcfg.focal_tolerance or off <= rcfg.focal_sigmas * sigma:
        return None
    return "intrinsics", (f"the reference views' {refs['points']} points fit a focal length {ratio:.3f} times the "
                          f"camera's ({ratio * K[0, 0]:.1f} px, not {K[0, 0]:.1f}; {off / max(sigma, 1e-12):.0f} standard "
                          "errors away): check the query's intrinsics")


class Localizer:
    def __init__(self, landmarks: Landmarks, extractor: Extractor, cfg: LocalizeConfig, model=None,
                 frame: Optional[SimilarityTransform] = None, pictures: Optional[Path] = None,
                 references: Optional[References] = None):
        """`model` (a `GaussianMap` or `UlflocModel`, or anything with their `render`) and `frame` (dataset -> model
        transform) are needed for refinement; `references` (the training views) for its last stage;
        `pictures` is a folder for per-query PNGs."""
        if landmarks.descriptors.shape[1] != extractor.dim:
            raise UserError(f"the landmarks have {landmarks.descriptors.shape[1]}-D descriptors, {extractor.name} "
                            f"gives {extractor.dim}-D: localize with the extractor the landmarks were built with")
        if model is None and (cfg.refine.iters > 0 or cfg.refine.align.rounds > 0):
            raise UserError("refinement needs the map: pass the model, or set refine.iters and refine.align.rounds to 0")
        self.cfg, self.extractor, self.pictures = cfg, extractor, pictures
        self.refiner = Refiner(model, frame, extractor, cfg.refine, references) if model is not None else None
        self.lm_xyz = landmarks.xyz.double().numpy()
        self.lm_desc = landmarks.descriptors.to(extractor.device).float()
        self.long_edge = landmarks.info.get("long_edge")  # queries are detected at the map's resolution
        self._pnp_pool = ThreadPoolExecutor(3, thread_name_prefix="turn-pnp")  # the three turns' PnPs

    @property
    def device(self) -> torch.device:
        """Where the localizer's tensors live (the extractor's device)."""
        return torch.device(self.extractor.device)

    def coarse(self, image: torch.Tensor, K: np.ndarray, watch: Optional[Stopwatch] = None) -> Coarse:
        """Keypoints matched to landmarks, PnP, and the support test, for an image [3,H,W] in [0,1]."""
        watch = watch or Stopwatch()
        return self._posed(self._matched(image, watch), K, watch)

    def _matched(self, image: torch.Tensor, watch: Stopwatch) -> Matched:
        """The coarse stage up to PnP: the image's [3,H,W] keypoints matched to landmarks."""
        with watch("extract"):
            kp = self.extractor.detect_resized(image, self.long_edge)
        stats = {"keypoints": len(kp.keypoints)}
        if len(kp.keypoints) < 4:
            return Matched(np.zeros((0, 2)), np.zeros(0, dtype=np.int64), stats, tuple(image.shape[-2:]), kp.raw)
        with watch("match"):
            qi, li = match_landmarks(kp.descriptors, self.lm_desc, self.cfg.match_threshold, self.cfg.mutual)
            p2d, ids = kp.keypoints[qi].double().cpu().numpy(), li.cpu().numpy()
        stats["matches"] = len(qi)
        return Matched(p2d, ids, stats, tuple(image.shape[-2:]), kp.raw)

    def _posed(self, m: Matched, K: np.ndarray, watch: Stopwatch, iterations: int = MAX_ITERATIONS) -> Coarse:
        """The coarse stage from PnP on (at most `iterations` RANSAC iterations): the pose of matches `m` and
        its support test (thread-safe: the turns are posed concurrently)."""
        (H, W), stats, none = m.size, dict(m.stats), np.zeros((0, 2))
        if "matches" not in stats:
            return Coarse(None, stats, none, ("keypoints", f"{stats['keypoints']} keypoints"))
        with watch("pnp"):
            res = solve_pnp(m.p2d, self.lm_xyz[m.ids], K, W, H, self.cfg.coarse_reproj * max(W, H) / 640, iterations,
                            COARSE_MIN_ITERATIONS)
        if res is None:
            stats["inliers"] = 0
            return Coarse(None, stats, none, ("coarse", f"coarse PnP failed on {len(m.ids)} matches"))
        stats.update(inliers=res.num_inliers, iterations=res.iterations)
        inl = m.p2d[res.inliers]
        distinct = min(len(np.unique(m.ids[res.inliers])), len(unique_rows(np.round(inl, 1))[0]))
        hull = cv2.contourArea(cv2.convexHull(inl.astype(np.float32))) if len(inl) >= 3 else 0.0
        stats.update(distinct_inliers=distinct, spread=hull / (W * H))
        if distinct < self.cfg.min_inliers:
            kind = "coarse" if res.num_inliers < self.cfg.min_inliers else "support"
            return Coarse(None, stats, inl, (kind, f"coarse PnP: {distinct} distinct landmarks among {res.num_inliers} "
                                                   f"inliers < {self.cfg.min_inliers}"))
        if stats["spread"] < self.cfg.min_spread:
            return Coarse(None, stats, inl, ("support", f"coarse PnP: the inliers cover {100 * stats['spread']:.1f} % "
                                                        f"of the image < {100 * self.cfg.min_spread:g} %"))
        stats["inlier_ratio"] = res.num_inliers / len(m.ids)
        return Coarse(res.w2c, stats, inl, raw=m.raw)

    @classmethod
    def from_run(cls, config: Union[str, Path], landmarks: Optional[Union[str, Path]] = None,
                 settings: Optional[LocalizeConfig] = None, device: Optional[str] = None,
                 superpoint_weights: Optional[Path] = None) -> "Localizer":
        """The localizer of a trained run with `ns-localize localize`'s defaults (or `settings`).

        Args:
            config: the run's config.yml. Only the run folder is read (checkpoint,
                dataparser_transforms.json, landmarks.pt), not the training images.
            landmarks: landmark file (default: landmarks.pt beside config.yml).
            device: torch device (default: cuda when available).
            superpoint_weights: MagicLeap's superpoint_v1.pth, for landmarks built with SuperPoint.
        """
        from ..loading import load_map

        config = Path(config)
        return cls.from_map(load_map(config, device), landmarks or config.parent / "landmarks.pt", settings,
                            superpoint_weights)

    @classmethod
    def from_map(cls, tm, landmarks: Union[str, Path], settings: Optional[LocalizeConfig] = None,
                 superpoint_weights: Optional[Path] = None, pictures: Optional[Path] = None) -> "Localizer":
        """The localizer of a loaded `TrainedMap` (ulfloc_ns.loading) and its landmark file, on the map's device.
        The reference-view refinement reads the map's training images; without its dataset it is left out,
        with a warning."""
        from ..features import load_extractor
        from ..loading import load_landmarks

        settings = settings or LocalizeConfig()
        lm = load_landmarks(Path(landmarks), tm)
        extractor = load_extractor(lm.info.get("features", "xfeat"), settings.num_keypoints, superpoint_weights,
                                   str(tm.model.device))
        references = References.of_map(tm, settings.refine.references, extractor.device)
        return cls(lm, extractor, settings, tm.model, tm.frame, pictures, references)

    @staticmethod
    def _query(image: Union[np.ndarray, str, Path], camera: Optional[Union[Camera, str]], name: Optional[str]) -> Query:
        path = None if isinstance(image, np.ndarray) else Path(image)
        name = name or (path.name if path is not None else "image")
        try:
            if camera is None:
                raise UserError(f"{name}: an image needs its camera")
            camera = Camera.from_hloc(camera) if isinstance(camera, str) else camera
            K, dist = camera.calibration()
        except UserError as e:
            return Query.invalid(name, path, str(e))
        return Query(name, path, K, (camera.width, camera.height), dist,
                     image=image if path is None else None)

    def localize(self, query: Union[Query, np.ndarray, str, Path], camera: Optional[Union[Camera, str]] = None,
                 name: Optional[str] = None) -> QueryResult:
        """Localizes one query: a `Query`, or an image (file path, or [H,W,3] uint8 RGB array) with its
        `camera` (a `Camera`, or an hloc line 'MODEL W H params...'). Never raises for a bad image or camera:
        the result says why it failed. The pose is world-to-camera in the dataset's frame."""
        if not isinstance(query, Query):
            query = self._query(query, camera, name)

        out = QueryResult(query.name, gt_w2c=query.gt_w2c)
        watch = Stopwatch()
        t0 = time.perf_counter()
        self._localize(query, out, watch)
        out.timing_s = {**watch.seconds, "total": time.perf_counter() - t0}
        return out

    def localize_stream(self, images: Iterable[Union[Query, np.ndarray, str, Path]],
                        camera: Optional[Union[Camera, str]] = None, workers: int = WORKERS, read_ahead: int = 2,
                        streams: bool = True, batch: int = 1) -> Iterator[QueryResult]:
        """Localizes a stream of images (a camera's frames, a list of files) in ns-localize's pipelined
        loop (`run.localized`): each image's `localize` result, in the stream's order, while the next
        images are read and localized. Images are as for `localize`, all with `camera`; arrays are named
        by their position (`000000`, ...), files by their names. The stream is pulled `workers +
        read_ahead` images ahead of the result handed out (a live camera's frames wait that long);
        leaving the loop early finishes the images in flight and pulls no more."""
        queries = (im if isinstance(im, Query) else
                   self._query(im, camera, f"{i:06d}" if isinstance(im, np.ndarray) else None)
                   for i, im in enumerate(images))
        yield from localized(self, queries, workers, read_ahead, streams, batch)

    def _localize(self, query: Query, out: QueryResult, watch: Stopwatch) -> None:
        """Fills `out`; `watch` times the steps."""
        try:
            with watch("read"):
                img, K = query.load()
        except UserError as e:
            out.failure, out.failure_kind = str(e), "input"
            return
        out.camera = [img.shape[1], img.shape[0], K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        found = self._attempt(img, K, watch)
        if found.failure is not None and self.cfg.turns:
            found = self._turned(img, K, found, watch)
        out.stages, out.coarse_w2c = found.stages, found.coarse_pose
        if found.failure is not None:
            out.failure_kind, out.failure = found.failure
            return
        out.success, out.pose_w2c = True, found.pose
        if self.pictures is not None:
            with watch("pictures"):
                self.picture(out, img, K, found.keypoints)

    def _attempt(self, img: np.ndarray, K: np.ndarray, watch: Stopwatch,
                 done: Optional[Tuple[torch.Tensor, Coarse]] = None) -> Attempt:
        """The stages for an undistorted image [H,W,3] uint8 with pinhole K, stopping at the first failure
        (from `done`, its tensor and coarse stage, where those have been made)."""
        image, coarse = done if done is not None else (image_tensor(img, self.extractor.device), None)
        coarse = coarse or self.coarse(image, K, watch)
        stages = {"coarse": coarse.stats}
        if coarse.failure is not None:
            return Attempt(None, None, stages, coarse.failure, coarse.keypoints)
        pose = coarse.pose
        if self.refiner is not None:
            pose, refined, failure = self.refiner.refine(pose, image, img, K, watch, coarse.raw)
            stages.update(refined)
            if failure is not None:
                return Attempt(None, coarse.pose, stages, ("refinement", failure), coarse.keypoints)
        failure = wrong_focal(self.cfg, stages, K) or unconfirmed(self.cfg, coarse.stats, stages)
        return Attempt(pose if failure is None else None, coarse.pose, stages, failure, coarse.keypoints)

    def _turned(self, img: np.ndarray, K: np.ndarray, upright: Attempt, watch: Stopwatch) -> Attempt:
        """The image turned by 90, 180 and 270 degrees: the turn with the most distinct coarse inliers goes
        through the stages where it has `turn_margin` times as many as its rivals. Its attempt (pose in the
        upright camera's terms) where it succeeds, else the upright one's, with each turn's coarse stats
        and what became of the chosen one."""
        posing = []
        for quarter in (1, 2, 3):
            img_q, K_q, R = turned(img, K, quarter)
            image_q = image_tensor(img_q, self.extractor.device)
            # A failing RANSAC runs all its iterations (about 1 s on a CPU core): a turn's PnP runs while the
            # next turn is extracted and matched (poselib releases the GIL and is seeded: the same poses).
            matched = self._matched(image_q, watch)
            posing.append((quarter, img_q, image_q, K_q, R,
                           self._pnp_pool.submit(self._posed, matched, K_q, watch, self.cfg.turn_iterations)))
        turns = [(*t[:-1], t[-1].result()) for t in posing]
        tried = {"coarse": {f"{90 * q}": c.stats for q, *_, c in turns}}
        support = lambda stats: stats.get("distinct_inliers", stats.get("inliers", 0))  # noqa: E731
        quarter, img_q, image_q, K_q, R, coarse = max(turns, key=lambda t: support(t[-1].stats))
        rivals = [support(upright.stages["coarse"])] + [support(t[-1].stats) for t in turns if t[0] != quarter]
        if coarse.failure is not None or support(coarse.stats) < self.cfg.turn_margin * max(rivals):
            upright.stages["turns"] = {**tried, "chosen": None}
            return replace(upright, failure=(upright.failure[0], f"{upright.failure[1]} (turned by 90, 180 or 270 "
                                                                 "degrees: no coarse pose stands out)"))
        found = self._attempt(img_q, K_q, watch, (image_q, coarse)).unturned(R, K, K_q)
        if found.failure is None:
            found.stages["turns"] = {**tried, "chosen": 90 * quarter, "upright": upright.stages}
            return found
        upright.stages["turns"] = {**tried, "chosen": 90 * quarter, "stages": found.stages}
        return replace(upright, failure=(upright.failure[0], f"{upright.failure[1]} (turned by {90 * quarter} degrees: "
                                                             f"{found.failure[1]})"))

    def picture(self, result: QueryResult, image: np.ndarray, K: np.ndarray, keypoints: np.ndarray) -> None:
        """The query beside the render at its final pose, with the coarse inliers, titled with the errors."""
        from ..evaluation.plots import query_and_render

        render = None
        if self.refiner is not None:
            H, W = image.shape[:2]
            rgb = self.refiner.render(result.pose_w2c, K, W, H)[0]
            render = (rgb.permute(1, 2, 0).cpu().numpy() * 255).astype(np.uint8)
        name = Path(result.name.replace("/", "_")).stem + ".png"
        query_and_render(self.pictures / name, image, render, keypoints, result.error)
