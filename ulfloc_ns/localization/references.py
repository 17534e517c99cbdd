"""Absolute pose from points triangulated in the real training images: the last refinement stage.

Render-and-match and direct alignment compare the query with renders, so they stop at the map's
precision (a blurry map even pulls poses into its flaws). The training images are sharp and their
poses are the map's ground truth. SIFT keypoints of the query are matched with those of the training
views nearest its pose; a query keypoint matched in two or more views is triangulated from those views'
known poses (seen under at least `min_angle`), and PnP (poselib's LO-RANSAC) on these points gives the
pose. A point is kept when it reprojects within a bound in each of its views: the tightest of
`triangulation_error` that leaves `min_points` points, since a tight bound makes precise points but
few (the scenes with fewest points lost most to a fixed 2-px bound: docs/benchmarks.md, session 10). No rendered depth enters,
so the map's geometry errors do not either; the earlier stages' pose only picks the views. Epipolar
constraints of the same matches (session 8's solve) were biased on near-planar facades and along
camera paths (docs/benchmarks.md, session 9).

Convergence rule: every `holdout`-th point stays out of a first PnP; its pose is taken only when it has
`min_inliers` inliers and the held-out points' robust reprojection cost is lower there than at the
starting pose. PnP on all points then gives the reported pose, if it passes the same held-out test.
"""

from __future__ import annotations

import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import pycolmap
import torch

from ..common.arrays import unique_rows
from ..common.blocks import ColumnArgmax, similarity_blocks
from ..common.device import to_device
from ..common.errors import UserError
from ..common.queries import Query
from .pnp import msac_cost, reprojection_errors, solve_pnp


@dataclass
class ReferenceConfig:
    views: int = 5
    """Training views matched with each query (0 turns the stage off)."""
    long_edge: int = 640
    """Query and training images are resized to this long edge for SIFT (small images are enlarged)."""
    features: int = 4096
    """SIFT keypoints per image at most."""
    ratio: float = 0.8
    """Lowe's ratio test on RootSIFT distances (0.9 did worse on fox x8 with session 8's epipolar solve)."""
    triangulation_error: Tuple[float, ...] = (1.0, 1.5, 2.0, 3.0, 4.0)
    """Bounds on a triangulated point's reprojection error in each of its views, in pixels of a 640-px
    long edge, tightest first: the first that leaves `min_points` points is used (else the last)."""
    min_points: int = 100
    """Triangulated points wanted under the tightest bound that has them."""
    min_angle: float = 1.0
    """Smallest angle in degrees between the rays of a triangulated point's views."""
    reproj: float = 1.0
    """PnP's RANSAC threshold in pixels of a 640-px long edge, and never below one query pixel."""
    min_inliers: int = 20
    """Fewest PnP inliers for a pose."""
    holdout: int = 5
    """Every `holdout`-th triangulated point only judges the first PnP (the convergence rule)."""
    cache_views: int = 64
    """Training views whose features are kept, in host memory (least recently used go first; 2 MiB of
    descriptors each at 4,096 keypoints)."""
    focal_tolerance: float = 0.015
    """The query's focal length is refitted with the pose on the triangulated points (they come from the
    training images alone); a fit more than this fraction away from the given one, and more than
    `focal_sigmas` of its standard errors, fails the query (kind `intrinsics`). With the right focal length
    the 48 fits of the four real maps' 49 test photos were within 1.54 %; given one 3 % off, castle-P30's
    poses were 0.8-1.1 m wrong, Herz-Jesus' 0.25-0.46 m (docs/benchmarks.md, sessions 26 and 27). 0: no
    test."""
    focal_sigmas: float = 6.0
    """How many standard errors (`focal_sigma`, from the fit's normal matrix) the fit must be away. With the
    right focal length: at most 8.0 (castle, 1.03 % off), and 4.3 among fits over 1.5 % off: on a flat wall
    seen square-on focal length and distance trade off, and the synthetic room's walls fit 6 to 16 % off at
    0.7 to 4.3 standard errors of 2.4 to 8.8 %. A focal length 3 % off on the real maps: 3.5 to 57."""


def sift(image: np.ndarray, long_edge: int, n: int) -> Tuple[np.ndarray, torch.Tensor]:
    """SIFT keypoints [N,2] (pixels of `image`, centres at +0.5) and RootSIFT descriptors [N,128] of an
    [H,W,3] uint8 RGB image resized to `long_edge`; the descriptors float32 rounded to float16, the
    precision the stage was measured with."""
    H, W = image.shape[:2]
    s = long_edge / max(W, H)
    size = (max(1, round(W * s)), max(1, round(H * s)))
    small = cv2.resize(image, size, interpolation=cv2.INTER_CUBIC if s > 1 else cv2.INTER_AREA)
    kps, desc = cv2.SIFT_create(nfeatures=n).detectAndCompute(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), None)
    if desc is None:
        return np.zeros((0, 2)), torch.zeros((0, 128))
    # OpenCV's centres at 0; KeyPoint_convert reads the points in C (a Python loop held the GIL 0.7 ms for 1,900)
    xy = (cv2.KeyPoint_convert(kps).astype(np.float64) + 0.5) * np.array([W / size[0], H / size[1]])
    root = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-12))
    # rounded in NumPy (torch's rounding, to the bit): a torch op of this size runs on its intra-op threads,
    # which then spin idle for milliseconds each, cores a GPU host's localizing processes need
    return xy, torch.from_numpy(root.astype(np.float16).astype(np.float32))


def ratio_matches(a: torch.Tensor, b: torch.Tensor, counts: Sequence[int], ratio: float
                  ) -> List[Tuple[np.ndarray, np.ndarray]]:
    """Mutual nearest neighbours of float32 unit descriptors a [N,D] and those of each of V views, b
    [V,M,D] (view v's first counts[v] rows; padding after), that pass Lowe's ratio test: (indices into a,
    indices into view v's rows) per view. All views at once (the similarities in blocks of rows, padded
    columns never chosen), read back in one copy: on a GPU each boolean indexing and copy would wait for
    the device, and each op of a view's own pass is a launch issued while holding the GIL."""
    none = (np.zeros(0, int), np.zeros(0, int))
    if len(a) < 2 or b.shape[1] < 2:  # no view has two descriptors (or there is no view)
        return [none] * len(b)
    V, M = b.shape[:2]
    padded = None if min(counts) == M else to_device(torch.arange(M) >= torch.tensor(counts)[:, None], a.device)[:, None]
    top_sim, top = a.new_empty(V, len(a), 2), torch.empty(V, len(a), 2, dtype=torch.long, device=a.device)
    cols = ColumnArgmax(a, V, M)
    for rows, sim in similarity_blocks(a, b):
        if padded is not None:
            sim.masked_fill_(padded, float("-inf"))
        torch.topk(sim, 2, dim=2, out=(top_sim[:, rows], top[:, rows]))  # into the rows: no copies after
        cols.update(rows, sim)
    dist = torch.sqrt((2 - 2 * top_sim).clamp(min=0))
    first = top[..., 0]
    keep = (dist[..., 0] < ratio * dist[..., 1]) & (torch.gather(cols.arg, 1, first) == torch.arange(len(a), device=a.device))
    keep, ib = torch.stack([keep.long(), first]).cpu().numpy()
    out = []
    for v, c in enumerate(counts):
        ia = np.flatnonzero(keep[v]) if c >= 2 else np.zeros(0, int)
        out.append((ia, ib[v, ia]))
    return out


@dataclass
class ViewMatches:
    """A query's matches with training views: query pixels xq [N,2], view pixels xr [N,2], the view of each
    match ref [N] (index into poses [R,4,4] dataset w2c, Ks [R,3,3] and names [R])."""

    xq: np.ndarray
    xr: np.ndarray
    ref: np.ndarray
    poses: np.ndarray
    Ks: np.ndarray
    names: List[str]


class References:
    """The map's training views (sharp images with known poses), their SIFT features computed when first
    needed and cached."""

    def __init__(self, views: Sequence[Query], cfg: ReferenceConfig, device: Union[str, torch.device] = "cpu"):
        """`views`: the training split (`split_queries`), poses in the dataset's frame; descriptors are
        matched on `device`."""
        self.views, self.cfg, self.device = list(views), cfg, torch.device(device)
        w2c = np.stack([v.gt_w2c for v in self.views])
        self.centres = -np.einsum("nji,nj->ni", w2c[:, :3, :3], w2c[:, :3, 3])
        self.axes = w2c[:, 2, :3]
        self._cache: "OrderedDict[int, Optional[Tuple[np.ndarray, torch.Tensor, np.ndarray]]]" = OrderedDict()
        self._lock = threading.Lock()

    @classmethod
    def of_map(cls, tm, cfg: ReferenceConfig, device: Union[str, torch.device] = "cpu") -> Optional["References"]:
        """The training views of a `TrainedMap`; None, with a warning, when its dataset cannot be read
        (a run folder moved without it), and when the stage is off."""
        from .queries import split_queries

        if cfg.views <= 0:
            return None
        try:
            return cls(split_queries(tm.train_outputs), cfg, device)
        except UserError as e:
            warnings.warn(f"no reference-view refinement (it needs the map's training images): {e}", stacklevel=2)
            return None

    def nearest(self, w2c: np.ndarray, n: int) -> List[int]:
        """The n views nearest a pose: camera-centre distance (relative to the median) plus 1 per 30 degrees
        between the viewing directions."""
        c = -w2c[:3, :3].T @ w2c[:3, 3]
        d = np.linalg.norm(self.centres - c, axis=1)
        angle = np.degrees(np.arccos(np.clip(self.axes @ w2c[2, :3], -1, 1)))
        return [int(i) for i in np.argsort(d / max(np.median(d), 1e-12) + angle / 30)[:n]]

    def features(self, i: int) -> Optional[Tuple[np.ndarray, torch.Tensor, np.ndarray]]:
        """View i's keypoints [N,2], descriptors [N,128] (in host memory: `match` copies a query's views
        to the device together) and pinhole K [3,3]; None if its image is unreadable."""
        with self._lock:
            if i in self._cache:
                self._cache.move_to_end(i)
                return self._cache[i]
        try:
            image, K = self.views[i].load()
            xy, desc = sift(image, self.cfg.long_edge, self.cfg.features)
            feats = (xy, desc, K)
        except UserError:
            feats = None
        with self._lock:
            self._cache[i] = feats
            while len(self._cache) > self.cfg.cache_views:
                self._cache.popitem(last=False)
        return feats

    def query_features(self, image: np.ndarray) -> Tuple[np.ndarray, torch.Tensor]:
        """A query's SIFT keypoints [N,2] and descriptors [N,128] (on the matching device), of an [H,W,3]
        uint8 image: computed once for every `refine` of that query."""
        xy, desc = sift(image, self.cfg.long_edge, self.cfg.features)
        return xy, to_device(desc, self.device)

    def match(self, pose: np.ndarray, query: Tuple[np.ndarray, torch.Tensor]) -> ViewMatches:
        """Matches of a query's `query_features` with the `views` training views nearest `pose` (dataset w2c)."""
        xq_all, dq = query
        found = [(i, f) for i in self.nearest(pose, self.cfg.views) if (f := self.features(i)) is not None]
        if not found:
            return ViewMatches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int), np.zeros((0, 4, 4)), np.zeros((0, 3, 3)), [])
        # the views' descriptors padded into one [V,M,128] on the host (pinned for a GPU: copied over at
        # once, without waiting), filled by NumPy (no torch op on the host: see `sift`)
        counts = [len(f[1]) for _, f in found]
        descs = torch.empty(len(found), max(counts), dq.shape[1], pin_memory=self.device.type == "cuda")
        host = descs.numpy()
        for k, (_, f) in enumerate(found):
            host[k, : counts[k]] = f[1].numpy()
            host[k, counts[k]:] = 0.0
        pairs = ratio_matches(dq, to_device(descs, self.device), counts, self.cfg.ratio)
        xq, xr, ref = [], [], []
        for k, ((_, (xt, _, _)), (iq, it)) in enumerate(zip(found, pairs)):
            xq.append(xq_all[iq])
            xr.append(xt[it])
            ref.append(np.full(len(iq), k))
        return ViewMatches(np.concatenate(xq), np.concatenate(xr), np.concatenate(ref),
                           np.stack([self.views[i].gt_w2c for i, _ in found]), np.stack([f[2] for _, f in found]),
                           [self.views[i].name for i, _ in found])

    def refine(self, pose: np.ndarray, query: Tuple[np.ndarray, torch.Tensor], K: np.ndarray, W: int, H: int
               ) -> Tuple[np.ndarray, dict]:
        """`match`, then `solve`, for a W x H query with pinhole K, given as its `query_features`."""
        return solve(pose, K, W, H, self.match(pose, query), self.cfg)


def triangulate(views: ViewMatches, min_angle: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The query keypoints matched in two or more views, triangulated (DLT) from the views' poses: query
    pixels [T,2], points [T,3] (dataset frame) and each point's largest reprojection error in its views
    [T] (pixels), only those in front of their views and with rays at least `min_angle` degrees apart."""
    # A keypoint's matches carry the very same coordinates. SIFT puts keypoints of several orientations
    # at one place, so one place can be matched twice in a view: its first match there is kept.
    first = unique_rows(np.concatenate([views.xq, views.ref[:, None]], 1))[1]
    if len(first) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0)
    xr, ref = views.xr[first], views.ref[first]
    xq, _, track, counts = unique_rows(views.xq[first])
    order = np.argsort(track, kind="stable")
    slot = np.empty(len(track), int)
    slot[order] = np.arange(len(track)) - np.repeat(np.cumsum(counts) - counts, counts)
    # DLT in normalised coordinates: rows x * P[2] - P[0] and y * P[2] - P[1] per observation, zero padded.
    P = views.poses[ref, :3, :]  # [N,3,4]
    # K^-1 [x,y,1] of an upper-triangular K written out: LAPACK's inverse of the views' [R,3,3] took 4.5 ms
    # a call here, holding the GIL (OpenBLAS's threads waking beside torch's on a 2-core CPU).
    K = views.Ks[ref]
    yn = (xr[:, 1] - K[:, 1, 2]) / K[:, 1, 1]
    xn = np.stack([(xr[:, 0] - K[:, 0, 2] - K[:, 0, 1] * yn) / K[:, 0, 0], yn], 1)
    A = np.zeros((len(xq), len(views.names), 2, 4))
    A[track, slot, 0] = xn[:, :1] * P[:, 2] - P[:, 0]
    A[track, slot, 1] = xn[:, 1:2] * P[:, 2] - P[:, 1]
    Xh = np.linalg.svd(A.reshape(len(xq), -1, 4))[2][:, -1]
    X = Xh[:, :3] / np.where(np.abs(Xh[:, 3:]) > 1e-12, Xh[:, 3:], np.nan)
    cam = np.einsum("nij,nj->ni", P[:, :, :3], X[track]) + P[:, :, 3]
    uv = np.einsum("nij,nj->ni", views.Ks[ref], cam)
    err = np.zeros(len(xq))
    np.maximum.at(err, track, np.where(cam[:, 2] > 0, np.linalg.norm(uv[:, :2] / uv[:, 2:] - xr, axis=1), np.inf))
    ray = cam / np.linalg.norm(cam, axis=1, keepdims=True)
    ray = np.einsum("nji,nj->ni", P[:, :, :3], ray)  # world-frame ray directions
    rays, seen = np.zeros((len(xq), len(views.names), 3)), np.zeros((len(xq), len(views.names)), bool)
    rays[track, slot], seen[track, slot] = ray, True
    cos = np.where(seen[:, :, None] & seen[:, None, :], np.einsum("tai,tbi->tab", rays, rays), 1.0)
    good = (counts >= 2) & np.isfinite(X).all(1) & np.isfinite(err) & (cos.min((1, 2)) < np.cos(np.radians(min_angle)))
    return xq[good], X[good], err[good]


def solve(pose: np.ndarray, K: np.ndarray, W: int, H: int, views: ViewMatches, cfg: ReferenceConfig) -> Tuple[np.ndarray, dict]:
    """The pose of a W x H query with pinhole K from its matches with training views, starting from
    `pose` (dataset w2c), which it replaces only under the convergence rule (see the module docstring).

    Returns:
        the pose and the stage's stats (`replaced`: whether the pose is new).
    """
    counts = np.bincount(views.ref, minlength=len(views.names))
    stats: dict = {"views": views.names, "matches": counts.tolist(), "replaced": False}
    s = max(W, H) / 640
    p2d, p3d, err = triangulate(views, cfg.min_angle)
    bound = next((b for b in cfg.triangulation_error if (err < b * s).sum() >= cfg.min_points), cfg.triangulation_error[-1])
    p2d, p3d = p2d[err < bound * s], p3d[err < bound * s]
    thr = cfg.reproj * max(s, 1.0)
    stats["points"], stats["triangulation_error"] = len(p2d), bound
    if len(p2d) < cfg.min_inliers:
        stats["stopped"] = f"{len(p2d)} triangulated points (< {cfg.min_inliers})"
        return pose, stats
    held = np.arange(len(p2d)) % cfg.holdout == 0

    def judged(T: np.ndarray) -> float:
        return msac_cost(T, p2d[held], p3d[held], K, thr)

    first = solve_pnp(p2d[~held], p3d[~held], K, W, H, thr)
    stats["inliers"] = 0 if first is None else first.num_inliers
    if first is None or first.num_inliers < cfg.min_inliers:
        stats["stopped"] = f"PnP on {int((~held).sum())} points: {stats['inliers']} inliers (< {cfg.min_inliers})"
        return pose, stats
    stats["holdout_cost"] = [judged(first.w2c), judged(pose)]
    if stats["holdout_cost"][0] >= stats["holdout_cost"][1]:
        stats["stopped"] = "undone: the held-out points fit the new pose no better"
    else:
        full = solve_pnp(p2d, p3d, K, W, H, thr)
        if full is not None and judged(full.w2c) < stats["holdout_cost"][1]:
            stats.update(inliers=full.num_inliers, stopped="converged", replaced=True)
            pose = full.w2c
        else:
            stats.update(stopped="converged (held-out points left out)", replaced=True)
            pose = first.w2c
    fit = focal_fit(pose, p2d, p3d, K, W, H, thr)
    if fit is not None:
        stats["focal_ratio"], stats["focal_gain"], stats["focal_sigma"] = fit
    return pose, stats


def focal_fit(w2c: np.ndarray, p2d: np.ndarray, p3d: np.ndarray, K: np.ndarray, W: int, H: int, thr: float
              ) -> Optional[Tuple[float, float, float]]:
    """The focal length that [N,2] pixels of points [N,3] fit best, refined with the pose w2c [4,4] (COLMAP's
    robust refinement, loss scale `thr` px), over the one in K [3,3]; how many times lower the points' MSAC
    cost is with it than with K's (the pose refined either way); and the fit's standard error over the
    focal length (`focal_sigma`). None where a refinement fails."""
    costs, ratio = [], 1.0
    for free in (False, True):
        camera = pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        options = pycolmap.AbsolutePoseRefinementOptions()
        options.refine_focal_length, options.loss_function_scale = free, thr
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:3, :3]), w2c[:3, 3])
        fit = pycolmap.refine_absolute_pose(pose, p2d, p3d, np.ones(len(p2d), bool), camera, options)
        if fit is None:
            return None
        T, K_fit = np.eye(4), K.copy()
        T[:3] = fit["cam_from_world"].matrix()
        K_fit[0, 0], K_fit[1, 1] = camera.params[0], camera.params[1]
        costs.append(msac_cost(T, p2d, p3d, K_fit, thr))
        ratio = float(camera.params[0] / K[0, 0])
    return ratio, costs[0] / max(costs[1], 1e-12), focal_sigma(T, p2d, p3d, K_fit, thr)


def focal_sigma(w2c: np.ndarray, p2d: np.ndarray, p3d: np.ndarray, K: np.ndarray, thr: float) -> float:
    """Standard error of a pose-and-focal-length fit's focal length, over the focal length, from the normal
    matrix of its inliers' reprojection residuals (Gauss-Newton, pose and focal length together): large where
    focal length and distance trade off (a flat wall seen square-on), small where the points' depths differ.
    inf with fewer than 8 inliers."""
    inl = reprojection_errors(w2c, p2d, p3d, K) < thr
    if inl.sum() < 8:
        return float("inf")
    x, X = p2d[inl], p3d[inl]

    def residuals(d: np.ndarray) -> np.ndarray:  # d [7]: rotation vector, translation, log focal scale
        R = cv2.Rodrigues(d[:3])[0] @ w2c[:3, :3]
        cam = X @ R.T + w2c[:3, 3] + d[3:6]
        uv = np.exp(d[6]) * np.diag(K)[:2] * cam[:, :2] / cam[:, 2:] + K[:2, 2]
        return (uv - x).ravel()

    eps = 1e-6
    J = np.stack([(residuals(e) - residuals(-e)) / (2 * eps) for e in np.eye(7) * eps], axis=1)  # [2n,7]
    r = residuals(np.zeros(7))
    dof = max(len(r) - 7, 1)
    try:
        cov = np.linalg.inv(J.T @ J) * (r @ r / dof)
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.sqrt(max(cov[6, 6], 0.0)))
