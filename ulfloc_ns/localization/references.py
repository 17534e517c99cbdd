"""Epipolar refinement against the real training images: the last refinement stage.

Render-and-match and direct alignment compare the query with renders, so they stop at the map's
precision (a blurry map even pulls poses into its flaws). The training images are sharp and their
poses are the map's ground truth: SIFT keypoints of the query are matched with those of the training
views nearest its pose, and the pose is solved for that puts every match on its epipolar line
(Sampson distance, Cauchy loss, Levenberg-Marquardt from the refined pose). No depth enters, so the
map's geometry errors do not either. Epipolar lines leave one thing open: where the camera sits along
the line of references that lie on one line with it (a camera path). Render-and-match's 2D-3D
correspondences (the coarse PnP's inliers when render-and-match is off) fill it, with a small weight.

Convergence rule: every `holdout`-th match stays out of the solve; the new pose is kept only when those
matches' robust cost is lower there than at the starting pose and it explains those 2D-3D
correspondences about as well as the starting pose does.
"""

from __future__ import annotations

import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import torch
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..common.errors import UserError
from ..common.queries import Query
from .pnp import count_inliers, reprojection_errors, reprojection_residuals


@dataclass
class ReferenceConfig:
    views: int = 5
    """Training views matched with each query (0 turns the stage off). On fox x8's CPU map, 5 views take
    the final error from 0.0098 units / 0.117 deg to 0.0047 / 0.048, and 3 or 8 views do worse
    (docs/benchmarks.md, session 8)."""
    long_edge: int = 640
    """Query and training images are resized to this long edge for SIFT (small images are enlarged)."""
    features: int = 4096
    """SIFT keypoints per image at most."""
    ratio: float = 0.8
    """Lowe's ratio test on RootSIFT distances (0.9 keeps more outliers and did worse on fox x8)."""
    loss_scale: float = 1.0
    """Cauchy loss scale in pixels of a 640-px long edge."""
    map_weight: float = 0.1
    """Weight of render-and-match's reprojection residuals against the epipolar ones."""
    holdout: int = 5
    """Every `holdout`-th match only judges the solve (the convergence rule)."""
    min_matches: int = 50
    """Fewest matches, over at least two views, for a solve."""
    max_evaluations: int = 200
    """Residual evaluations of the solve at most."""
    min_match_support: float = 0.8
    """The new pose is undone when it is an inlier of fewer than this fraction of the 2D-3D
    correspondences that the starting pose explains."""
    cache_views: int = 64
    """Training views whose features are kept in memory (least recently used go first)."""


def sift(image: np.ndarray, long_edge: int, n: int) -> Tuple[np.ndarray, torch.Tensor]:
    """SIFT keypoints [N,2] (pixels of `image`, centres at +0.5) and RootSIFT descriptors [N,128] (float16)
    of an [H,W,3] uint8 RGB image resized to `long_edge`."""
    H, W = image.shape[:2]
    s = long_edge / max(W, H)
    size = (max(1, round(W * s)), max(1, round(H * s)))
    small = cv2.resize(image, size, interpolation=cv2.INTER_CUBIC if s > 1 else cv2.INTER_AREA)
    kps, desc = cv2.SIFT_create(nfeatures=n).detectAndCompute(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), None)
    if desc is None:
        return np.zeros((0, 2)), torch.zeros((0, 128), dtype=torch.float16)
    xy = (np.array([k.pt for k in kps], np.float64) + 0.5) * np.array([W / size[0], H / size[1]])  # OpenCV: centre at 0
    root = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-12))
    return xy, torch.from_numpy(root).half()


def ratio_matches(a: torch.Tensor, b: torch.Tensor, ratio: float) -> Tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of unit descriptors a [N,D], b [M,D] that pass Lowe's ratio test."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    sim = a.float() @ b.float().T
    top = sim.topk(2, dim=1)
    dist = torch.sqrt((2 - 2 * top.values).clamp(min=0))
    ia = torch.nonzero(dist[:, 0] < ratio * dist[:, 1])[:, 0]
    ib = top.indices[ia, 0]
    mutual = sim.argmax(0)[ib] == ia
    return ia[mutual].cpu().numpy(), ib[mutual].cpu().numpy()


def sampson(w2c: np.ndarray, refs: np.ndarray, Kq: np.ndarray, Kr: np.ndarray, xq: np.ndarray, xr: np.ndarray,
            ref: np.ndarray) -> np.ndarray:
    """Signed Sampson distances [N] (pixels) of matches xq [N,2] (query) <-> xr [N,2] (reference `ref` [N]),
    for a query pose w2c [4,4] and reference poses refs [R,4,4] with intrinsics Kq [3,3], Kr [R,3,3]."""
    rel = w2c @ np.linalg.inv(refs)  # reference camera -> query camera
    R, t = rel[:, :3, :3], rel[:, :3, 3]
    tx = np.zeros_like(R)
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    tx -= tx.transpose(0, 2, 1)
    F = np.linalg.inv(Kq).T @ (tx @ R) @ np.linalg.inv(Kr)
    F = F[ref]
    a = np.concatenate([xr, np.ones_like(xr[:, :1])], 1)
    b = np.concatenate([xq, np.ones_like(xq[:, :1])], 1)
    Fa, Ftb = np.einsum("nij,nj->ni", F, a), np.einsum("nji,nj->ni", F, b)
    return np.sum(b * Fa, 1) / np.sqrt(Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2 + 1e-30)


def perturb(x: np.ndarray, w2c: np.ndarray) -> np.ndarray:
    """The pose exp(x) w2c: x[:3] a rotation vector and x[3:] a translation, in the camera frame."""
    D = np.eye(4)
    D[:3, :3], D[:3, 3] = Rotation.from_rotvec(x[:3]).as_matrix(), x[3:]
    return D @ w2c


def cauchy_cost(r: np.ndarray, scale: float) -> float:
    return float(np.sum(np.log1p((r / scale) ** 2)))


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
            warnings.warn(f"no epipolar refinement (it needs the map's training images): {e}", stacklevel=2)
            return None

    def nearest(self, w2c: np.ndarray, n: int) -> List[int]:
        """The n views nearest a pose: camera-centre distance (relative to the median) plus 1 per 30 degrees
        between the viewing directions."""
        c = -w2c[:3, :3].T @ w2c[:3, 3]
        d = np.linalg.norm(self.centres - c, axis=1)
        angle = np.degrees(np.arccos(np.clip(self.axes @ w2c[2, :3], -1, 1)))
        return [int(i) for i in np.argsort(d / max(np.median(d), 1e-12) + angle / 30)[:n]]

    def features(self, i: int) -> Optional[Tuple[np.ndarray, torch.Tensor, np.ndarray]]:
        """View i's keypoints [N,2], descriptors [N,128] and pinhole K [3,3]; None if its image is unreadable."""
        with self._lock:
            if i in self._cache:
                self._cache.move_to_end(i)
                return self._cache[i]
        try:
            image, K = self.views[i].load()
            xy, desc = sift(image, self.cfg.long_edge, self.cfg.features)
            feats = (xy, desc.to(self.device), K)
        except UserError:
            feats = None
        with self._lock:
            self._cache[i] = feats
            while len(self._cache) > self.cfg.cache_views:
                self._cache.popitem(last=False)
        return feats

    def match(self, pose: np.ndarray, image: np.ndarray) -> ViewMatches:
        """SIFT matches of an [H,W,3] uint8 image with the `views` training views nearest `pose` (dataset w2c)."""
        xq_all, dq = sift(image, self.cfg.long_edge, self.cfg.features)
        dq = dq.to(self.device)
        xq, xr, ref, poses, Ks, names = [], [], [], [], [], []
        for i in self.nearest(pose, self.cfg.views):
            feats = self.features(i)
            if feats is None:
                continue
            xt, dt, Kt = feats
            iq, it = ratio_matches(dq, dt, self.cfg.ratio)
            xq.append(xq_all[iq])
            xr.append(xt[it])
            ref.append(np.full(len(iq), len(names)))
            poses.append(self.views[i].gt_w2c)
            Ks.append(Kt)
            names.append(self.views[i].name)
        if not names:
            return ViewMatches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int), np.zeros((0, 4, 4)), np.zeros((0, 3, 3)), [])
        return ViewMatches(np.concatenate(xq), np.concatenate(xr), np.concatenate(ref), np.stack(poses), np.stack(Ks), names)

    def refine(self, pose: np.ndarray, image: np.ndarray, K: np.ndarray,
               matches: Tuple[np.ndarray, np.ndarray, float]) -> Tuple[np.ndarray, dict]:
        """`match`, then `solve`, for an [H,W,3] uint8 image with pinhole K."""
        return solve(pose, K, image.shape[1], image.shape[0], self.match(pose, image), matches, self.cfg)


def solve(pose: np.ndarray, K: np.ndarray, W: int, H: int, views: ViewMatches,
          matches: Tuple[np.ndarray, np.ndarray, float], cfg: ReferenceConfig) -> Tuple[np.ndarray, dict]:
    """The epipolar solve from `pose` (dataset w2c) for a W x H query with pinhole K.

    Args:
        views: the query's matches with training views.
        matches: render-and-match's correspondences, or the coarse PnP's inliers when render-and-match
            is off (query pixels [M,2], points [M,3], RANSAC threshold in pixels), which weigh in with
            `map_weight` and judge the result.
    Returns:
        the pose (the starting one when the solve is not kept) and the stage's stats.
    """
    counts = np.bincount(views.ref, minlength=len(views.names))
    stats: dict = {"views": views.names, "matches": counts.tolist()}
    if np.sum(counts >= 5) < 2 or counts.sum() < cfg.min_matches:
        stats["stopped"] = f"{counts.sum()} matches in {np.sum(counts >= 5)} views (< {cfg.min_matches} in 2)"
        return pose, stats
    held = np.arange(len(views.xq)) % cfg.holdout == 0
    fit = ~held
    scale = cfg.loss_scale * max(W, H) / 640
    p2d, p3d, thr = matches
    keep = reprojection_errors(pose, p2d, p3d, K) < thr
    # Both kinds of residual are in pixels; the map's are down-weighted, and normalised by their count
    # against the matches', so that they decide only what epipolar geometry leaves open.
    w = cfg.map_weight * np.sqrt(fit.sum() / max(keep.sum(), 1))

    def epipolar(T: np.ndarray, sel: np.ndarray) -> np.ndarray:
        return sampson(T, views.poses, K, views.Ks, views.xq[sel], views.xr[sel], views.ref[sel])

    def residuals(x: np.ndarray) -> np.ndarray:
        T = perturb(x, pose)
        return np.concatenate([epipolar(T, fit), w * reprojection_residuals(T, p2d[keep], p3d[keep], K)[0].ravel()])

    sol = least_squares(residuals, np.zeros(6), loss="cauchy", f_scale=scale, x_scale="jac", method="trf",
                        max_nfev=cfg.max_evaluations)
    new = perturb(sol.x, pose)
    cost = [cauchy_cost(epipolar(T, held), scale) for T in (new, pose)]
    support = [count_inliers(T, p2d, p3d, K, thr) for T in (new, pose)]
    stats.update(holdout_cost=cost, match_support=support, evaluations=int(sol.nfev),
                 inliers=int(np.sum(np.abs(epipolar(new, np.ones_like(held))) < 2 * scale)))
    if cost[0] >= cost[1]:
        stats["stopped"] = "undone: the held-out matches fit the new pose no better"
        return pose, stats
    if support[0] < cfg.min_match_support * support[1]:
        stats["stopped"] = "undone: contradicts the 2D-3D correspondences"
        return pose, stats
    stats["stopped"] = "converged" if sol.status > 0 else "evaluation limit"
    return new, stats
