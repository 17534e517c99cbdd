"""Direct alignment: the last refinement stage, sub-pixel where render-and-match stops at its 1/8 grid.

The map is rendered (RGB, depth) at the current pose, and the pose correction is solved for that best
explains the query as a warp of that render: every well-covered render pixel is lifted with its
rendered depth, moved by the correction, projected into the query, and its colour compared with the
query's there after a per-channel affine brightness change (exposure and white balance differ between
map and query). Levenberg-Marquardt on the 6 pose and 6 brightness parameters, coarse to fine over an
image pyramid, with Huber weights. The warp is exact only to first order around the rendered pose, so
each round renders again at its result and solves again.

Convergence rule: the pixels are split into a checkerboard of blocks. The solve uses one colour only;
a round's pose is kept only when a fresh render there fits the query better on the other colour, the
pixels the solve never saw (brightness fitted on the first colour, residual on the second).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, List, Literal, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..common.device import small_tensor, to_device
from ..common.geometry import scale_intrinsics

Render = Callable[[Tensor], Tuple[Tensor, Tensor, Tensor]]
"""Model-frame viewmat [4,4] -> rgb [3,H,W], depth [H,W], alpha [H,W] at the working resolution."""


@dataclass
class AlignConfig:
    rounds: int = 3
    """Render-and-solve rounds at most (each costs one render); 0 turns the stage off."""
    when: Literal["fallback", "always"] = "fallback"
    """fallback: only for queries whose pose the reference-view stage does not replace from the earlier
    stages' pose (that stage then runs again from the aligned pose), and for every query without that
    stage; always: before the reference-view stage for every query. Where that stage replaces the pose,
    its start only picked the training views: on fox x3 the same 9 poses either way, on redkitchen's
    640x480 photos 0.461 cm / 0.187 deg always, 0.461 / 0.192 with the fallback (2 of 25 queries
    aligned), at 0.37 -> 0.70 queries/s on a 2-core CPU (docs/benchmarks.md, session 20)."""
    long_edge: int = 640
    """Working resolution: the query shrunk (never enlarged) to this long edge; render-and-match's working
    size (sides rounded to multiples of 32) where that has the same long edge, to share its renders."""
    levels: int = 3
    """Pyramid levels, each half the size of the one before: the coarsest one pulls in errors of a few
    pixels at full size."""
    iterations: int = 10
    """Levenberg-Marquardt iterations per level at most."""
    min_alpha: float = 0.95
    """Render pixels used: rendered opacity at least this (their colour and depth are the map's)."""
    huber: float = 1.345
    """Huber threshold, in robust standard deviations of the residuals."""
    block: int = 16
    """Side, in working pixels, of the checkerboard blocks that split solving from validation pixels."""
    min_pixels: int = 400
    """Fewest usable pixels at a level for a solve there."""
    converged_px: float = 0.01
    """A round whose correction moves the pixels by less than this (mean, working pixels) is the last."""
    min_decrease: float = 3e-3
    """A level's solve stops at a step that lowers its robust cost by less than this fraction: at the full
    level the last iterations moved pixels by a few hundredths each for a 1e-4 change in cost. On the
    redkitchen map with 640x480 queries, 69 -> 34 iterations per query with the same or better poses
    (docs/benchmarks.md, session 16)."""
    min_match_support: float = 0.8
    """The aligned pose is undone when it is an inlier of fewer than this fraction of the last
    render-and-match round's correspondences that the matched pose explains (`refine.py`)."""


@dataclass
class _Level:
    """One pyramid level of a render, ready for solving. Pixel sets: `fit` (solve) and the rest (check)."""

    points: Tensor  # [P,3] render-camera points of the usable pixels
    colours: Tensor  # [P,3] their rendered colours
    fit: Tensor  # [P] bool: in the solving colour of the checkerboard
    query: Tensor  # [9,h,w] query colours and their x and y gradients
    f: Tensor  # [2] focal lengths (fx, fy) of this level's pinhole K
    c: Tensor  # [2] principal point relative to the image centre
    half: Tensor  # [2] half the size (w / 2, h / 2): pixels are measured from the centre, in [-half, half]
    inner: Tensor  # [2] half - 0.5, |pixel| of the outermost pixel centres (kept: a kernel less per evaluation)
    scale: float  # working pixels per pixel of this level

    def sample(self, d: Tensor) -> Tensor:
        """Bilinear read of the query's colours and gradients [9,M] at continuous pixels d [M,2] from the
        image centre."""
        return F.grid_sample(self.query[None], (d / self.half)[None, None], mode="bilinear", align_corners=False)[0, :, 0]


def _pool(x: Tensor, times: int) -> Tensor:
    """[C,H,W] averaged over 2^times x 2^times blocks (pixel i covers 2^times*i ... at the finer level)."""
    for _ in range(times):
        x = F.avg_pool2d(x[None], 2)[0]
    return x


def _with_gradients(image: Tensor) -> Tensor:
    """[3,h,w] -> [9,h,w]: the image, then central-difference x and y gradients (replicated borders)."""
    p = F.pad(image[None], (1, 1, 1, 1), mode="replicate")[0]
    gx = (p[:, 1:-1, 2:] - p[:, 1:-1, :-2]) / 2
    gy = (p[:, 2:, 1:-1] - p[:, :-2, 1:-1]) / 2
    return torch.cat([image, gx, gy])


def _usable(rgb: Tensor, depth: Tensor, alpha: Tensor, lvl: int, cfg: AlignConfig):
    """The usable pixels of pyramid level `lvl` (0 = working resolution) of a render [3,H,W], depth [H,W],
    alpha [H,W]: integer x [P], y [P], depth [P], colours [P,3] and the checkerboard mask [P]."""
    a = _pool(alpha[None], lvl)[0]
    z = _pool((depth.nan_to_num(0.0) * alpha)[None], lvl)[0] / a.clamp_min(1e-6)
    c = _pool(rgb, lvl)
    ok = (a >= cfg.min_alpha) & (z > 0) & torch.isfinite(z)
    ys, xs = torch.nonzero(ok, as_tuple=True)  # the one sync: indexing by ys, xs needs none
    side = max(cfg.block >> lvl, 1)
    return xs, ys, z[ys, xs], c[:, ys, xs].T, ((xs // side + ys // side) % 2) == 0


def query_pyramid(query: Tensor, levels: int) -> List[Tensor]:
    """[3,H,W] query -> per pyramid level its colours and gradients [9,h,w] (see `_with_gradients`)."""
    return [_with_gradients(_pool(query, lvl)) for lvl in range(levels)]


def _level(rgb: Tensor, depth: Tensor, alpha: Tensor, pyramid: List[Tensor], K: Tensor, lvl: int, cfg: AlignConfig) -> _Level:
    xs, ys, z, colours, fit = _usable(rgb, depth, alpha, lvl, cfg)
    Kl = scale_intrinsics(K, 0.5**lvl, 0.5**lvl)
    uv1 = torch.stack([xs + 0.5, ys + 0.5, torch.ones_like(z)], -1)
    points = (uv1 @ torch.linalg.inv_ex(Kl).inverse.T) * z[:, None]  # inv_ex: no check that waits for a GPU
    h, w = pyramid[lvl].shape[-2:]
    half = small_tensor([w / 2, h / 2], Kl, Kl.dtype)
    return _Level(points, colours, fit, pyramid[lvl], Kl.diagonal()[:2], Kl[:2, 2] - half, half, half - 0.5, 2.0**lvl)


@dataclass(frozen=True)
class _Params:
    """Pose correction (R, t: render camera -> query camera) and per-channel brightness (gain, bias), kept
    on the host in float64: each Levenberg-Marquardt step is a 12 x 12 solve, which the host does at once
    where a GPU would take a dozen kernel launches and syncs; the device gets them as one [18] tensor."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gain: np.ndarray = field(default_factory=lambda: np.ones(3))
    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def updated(self, step: np.ndarray) -> "_Params":
        """Left-multiplied pose step (rotation vector, translation) and additive brightness step, [12]."""
        dR = cv2.Rodrigues(step[:3])[0]
        return _Params(dR @ self.R, dR @ self.t + step[3:6], self.gain + step[6:9], self.bias + step[9:12])

    def packed(self, device: torch.device) -> Tensor:
        """[18]: R row-major, t, gain, bias (float32 on `device`, one copy)."""
        return to_device(torch.from_numpy(np.concatenate([self.R.ravel(), self.t, self.gain, self.bias]).astype(np.float32)), device)


def _project(points: Tensor, P: Tensor, lv: _Level, margin: float = 0.0) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Points [M,3] moved by the packed correction P [18]: the moved points X [M,3], their 1/z [M] and
    normalised image coordinates (x/z, y/z) [M,2], query pixels from the image centre [M,2] (see
    `_Level.sample`), and whether each is in front of the camera and projects at least `margin` pixels
    inside the query [M]."""
    X = torch.addmm(P[9:12], points, P[:9].view(3, 3).T)
    inv_z = X[:, 2].clamp_min(1e-6).reciprocal()  # a point behind the camera lands far outside
    xn = X[:, :2] * inv_z[:, None]
    d = torch.addcmul(lv.c, xn, lv.f)
    inside = (d.abs() < (lv.inner - margin if margin else lv.inner)).all(-1) & (X[:, 2] > 1e-6)
    return X, inv_z, xn, d, inside


class _Problem:
    """The solving pixels of one level: those that start at least 2 pixels inside the query, fixed for the
    level's solve (one that leaves the query later costs as an outlier would, so that the solve gains nothing
    by pushing badly fitting pixels out of the image), and the robust threshold of their residuals at the start."""

    def __init__(self, lv: _Level, p: _Params, cfg: AlignConfig):
        self.lv = lv
        P = p.packed(lv.points.device)
        d, inside = _project(lv.points, P, lv, 2.0)[3:]
        keep = torch.nonzero(lv.fit & inside)[:, 0]  # the one sync of the selection
        self.points, self.colours = lv.points[keep], lv.colours[keep].T.contiguous()  # [M,3], [3,M]
        self.n = len(keep)
        # d residual / d (gain, bias) [6,3,M]: -colour and -1 on each channel's own row, the same at every
        # evaluation.
        eye = -torch.eye(3, device=lv.points.device)[:, :, None]
        self.brightness = torch.cat([eye * self.colours, eye.expand(3, 3, self.n)])
        self.k = cfg.huber * _robust_sigma(self.residuals(P, d[keep])[0])

    def residuals(self, P: Tensor, d: Tensor) -> Tuple[Tensor, Tensor]:
        """query(d) - (gain * colour + bias) [3,M] at the pixels' query positions d [M,2] (from the image
        centre), and the query samples [9,M] (colours, x and y gradients)."""
        q = self.lv.sample(d)
        return q[:3] - torch.addcmul(P[15:18, None], self.colours, P[12:15, None]), q

    def evaluate(self, p: _Params, previous: Optional[Tensor] = None) -> Tuple[Tensor, np.ndarray, float, float]:
        """The pixels' query positions [M,2] (from the image centre) at p; the normal equations [13,13]
        (J^T W J, then J^T W r in the last column, with IRLS Huber weights W); the robust cost (a pixel
        outside the query costs three residuals of 2k); the mean pixel motion from `previous` positions
        (working pixels; 0 without them). About 40 kernels and one copy to the host for all of them."""
        lv, k = self.lv, self.k
        P = p.packed(self.points.device)
        X, inv_z, xn, d, inside = _project(self.points, P, lv)
        r, q = self.residuals(P, d)
        r = r * inside
        cost, w = _huber(r, k, inside)
        # Chain rule, rows [param, channel, M]: d r / d X = grad q . d pixel / d X, where d pixel / d X is
        # f / z [1, 0, -x/z] (and likewise for y); a left-multiplied correction moves X by (omega x X + dt),
        # so d r / d omega = X x (d r / d X) and d r / d t = d r / d X.
        gxy = q[3:9].view(2, 3, -1) * (lv.f[:, None] * inv_z)[:, None]  # [2,3,M]
        dX = torch.cat([gxy, -(gxy * xn.T[:, None]).sum(0, keepdim=True)])  # [3,3,M]
        A = torch.cat([torch.linalg.cross(X.T[:, None], dX, dim=0), dX, self.brightness, r[None]]).view(13, -1)
        normal = (A * w.view(1, -1)) @ A.T
        moved = (d - previous).norm(dim=-1).sum() if previous is not None else cost.new_zeros(())
        host = torch.cat([normal.view(-1), cost.sum().view(1), inside.sum().view(1), moved.view(1)]).cpu().numpy().astype(float)
        outside = self.n - host[170]
        total = (host[169] + outside * 3 * 1.5 * k**2) / self.n
        return d, host[:169].reshape(13, 13), total, host[171] / self.n * lv.scale


def _huber(r: Tensor, k: float, scale: Union[float, Tensor] = 1.0) -> Tuple[Tensor, Tensor]:
    """Huber cost and IRLS weights (times `scale`, e.g. a mask [M] of residuals [...,M]) of residuals r at
    threshold k."""
    a = r.abs()
    m = a.clamp_max(k)  # 0.5 r^2 up to k, k (|r| - k / 2) beyond
    return m * torch.sub(a, m, alpha=0.5), (scale * k) / a.clamp_min(k)


def _robust_sigma(r: Tensor) -> float:
    """1.4826 x the median absolute residual (the standard deviation for Gaussian noise), at least 1e-3."""
    return max(1.4826 * float(r.abs().median()), 1e-3) if r.numel() else 1e-3


def _solve_level(lv: _Level, p: _Params, cfg: AlignConfig) -> Tuple[_Params, dict]:
    """Levenberg-Marquardt with Huber weights on the solving pixels of one level (`_Problem`), from p: one
    device-to-host copy per iteration."""
    problem = _Problem(lv, p, cfg)
    if problem.n < cfg.min_pixels:
        return p, {"pixels": problem.n, "iterations": 0}
    d, normal, cost, _ = problem.evaluate(p)
    lam, it = 1e-3, 0
    for it in range(1, cfg.iterations + 1):
        H, g = normal[:12, :12], normal[:12, 12]
        step = np.linalg.solve(H + lam * np.diag(np.maximum(H.diagonal(), 1e-12)), -g)
        cand = p.updated(step)
        d2, normal2, cost2, moved = problem.evaluate(cand, d)
        if cost2 < cost:
            small = cost - cost2 < cfg.min_decrease * cost
            p, d, normal, cost, lam = cand, d2, normal2, cost2, max(lam / 10, 1e-7)
            if moved < cfg.converged_px / 4 or small:
                break
        else:
            lam *= 10
            if lam > 1e4:
                break
    return p, {"pixels": problem.n, "iterations": it, "cost": cost}


def _fit_brightness(q: Tensor, c: Tensor) -> Tuple[Tensor, Tensor]:
    """Per-channel least-squares gain and bias with q ~ gain * c + bias; q, c: [M,3]."""
    cm, qm = c.mean(0), q.mean(0)
    var = ((c - cm) ** 2).mean(0)
    gain = torch.where(var > 1e-8, ((c - cm) * (q - qm)).mean(0) / var.clamp_min(1e-8), torch.ones_like(var))
    return gain, qm - gain * cm


def held_out(rgb: Tensor, depth: Tensor, alpha: Tensor, query: Tensor, cfg: AlignConfig) -> Tuple[Tensor, Tensor, Tensor]:
    """The validation pixels of a render [3,H,W] (y [M], x [M]) and their residuals [M,3] against the
    query [3,H,W] after a brightness fitted on the solving pixels. No warp: the render is at the pose
    being judged."""
    xs, ys, _, colours, fit = _usable(rgb, depth, alpha, 0, cfg)
    q = query[:, ys, xs].T
    gain, bias = _fit_brightness(q[fit], colours[fit])
    return ys[~fit], xs[~fit], q[~fit] - (gain * colours[~fit] + bias)


def cost_map(held: Tuple[Tensor, Tensor, Tensor], shape: Tuple[int, int], k: float) -> Tensor:
    """[H,W] Huber costs (threshold k) of `held_out` residuals; NaN where there is none."""
    ys, xs, r = held
    out = torch.full(shape, float("nan"), device=r.device)
    out[ys, xs] = _huber(r, k)[0].sum(-1)
    return out


def compare(costs: Sequence[Tensor], min_pixels: int) -> List[float]:
    """Mean validation cost of each render over the pixels valid in all of them (renders at different
    poses cover different pixels: a mean over each one's own pixels would reward losing bad ones);
    inf for all when fewer than `min_pixels` are common."""
    common = torch.stack([torch.isfinite(c) for c in costs]).all(0)
    if int(common.sum()) < min_pixels:
        return [float("inf")] * len(costs)
    return [float(c[common].mean()) for c in costs]


def solve(rgb: Tensor, depth: Tensor, alpha: Tensor, pyramid: List[Tensor], K: Tensor, cfg: AlignConfig) -> Tuple[Tensor, dict]:
    """The pose correction [4,4] (render camera -> query camera) that best warps a render into the query
    (given as its `query_pyramid`), coarse to fine; stats: per level the pixels, iterations and cost; the mean pixel motion."""
    p, levels = _Params(), []
    for lvl in reversed(range(cfg.levels)):
        lv = _level(rgb, depth, alpha, pyramid, K, lvl, cfg)
        if not levels:  # brightness starts from a least-squares fit at the coarsest level
            fit = torch.nonzero(lv.fit)[:, 0]
            q = lv.sample(_project(lv.points[fit], p.packed(rgb.device), lv)[3])[:3].T
            gain, bias = _fit_brightness(q, lv.colours[fit])
            p = _Params(gain=gain.double().cpu().numpy(), bias=bias.double().cpu().numpy())
        p, s = _solve_level(lv, p, cfg)
        levels.append(s)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = p.R, p.t
    step = to_device(torch.from_numpy(T).float(), rgb.device)
    d = [_project(lv.points, q.packed(rgb.device), lv)[3] for q in (p, _Params())]
    moved = float((d[0] - d[1]).norm(dim=-1).mean())
    return step, {"levels": levels, "moved_px": moved, "gain": p.gain.tolist(), "bias": p.bias.tolist()}


@torch.no_grad()
def align(render: Render, query: Tensor, K: Tensor, starts: Sequence[Tensor], cfg: AlignConfig) -> Tuple[Tensor, dict]:
    """Direct alignment of a query to the map.

    Args:
        render: renders the map at a model-frame viewmat (see `Render`).
        query: [3,H,W] image in [0,1] at the working resolution; K: [3,3] its pinhole intrinsics.
        starts: model-frame w2c [4,4] candidates (the earlier stages' poses); the one whose render fits the
            validation pixels best is the start, so that no earlier stage's regression is kept either.
    Returns:
        the final viewmat [4,4] and stats: the validation cost of each start, then per round the solve's
        levels and pixel motion, the validation cost of the render at its result and whether the round
        was kept; why the stage stopped.
    """
    pyramid = query_pyramid(query, cfg.levels)  # the same for every round
    renders = [render(v) for v in starts]
    held = [held_out(*r, query, cfg) for r in renders]
    if len(held[0][0]) < cfg.min_pixels:
        return starts[-1], {"rounds": [], "stopped": f"{len(held[0][0])} validation pixels < {cfg.min_pixels}"}
    k = cfg.huber * _robust_sigma(held[0][2])  # one threshold for every render, so that costs compare
    shape = query.shape[-2:]
    maps = [cost_map(h, shape, k) for h in held]
    costs = compare(maps, cfg.min_pixels)
    best = min(range(len(starts)), key=costs.__getitem__)
    view, current, (rgb, depth, alpha) = starts[best], maps[best], renders[best]
    stats: dict = {"start_costs": costs, "start": best, "rounds": [], "stopped": "round limit"}
    for _ in range(cfg.rounds):
        step, s = solve(rgb, depth, alpha, pyramid, K, cfg)
        new_view = step @ view
        rgb2, depth2, alpha2 = render(new_view)
        new_map = cost_map(held_out(rgb2, depth2, alpha2, query, cfg), shape, k)
        before, after = compare([current, new_map], cfg.min_pixels)
        s.update(validation_cost_before=before, validation_cost=after, kept=after < before)
        stats["rounds"].append(s)
        if not s["kept"]:
            stats["stopped"] = "validation residual rose"
            break
        view, current, rgb, depth, alpha = new_view, new_map, rgb2, depth2, alpha2
        if s["moved_px"] < cfg.converged_px:
            stats["stopped"] = "converged"
            break
    return view, stats
