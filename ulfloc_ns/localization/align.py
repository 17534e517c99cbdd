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

from dataclasses import dataclass
from typing import Callable, List, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ..common.geometry import scale_intrinsics

Render = Callable[[Tensor], Tuple[Tensor, Tensor, Tensor]]
"""Model-frame viewmat [4,4] -> rgb [3,H,W], depth [H,W], alpha [H,W] at the working resolution."""


@dataclass
class AlignConfig:
    rounds: int = 3
    """Render-and-solve rounds at most (each costs one render); 0 turns the stage off."""
    long_edge: int = 640
    """Working resolution: the query shrunk (never enlarged) to this long edge."""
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
    K: Tensor  # [3,3]
    scale: float  # working pixels per pixel of this level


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
    ys, xs = torch.nonzero(ok, as_tuple=True)
    side = max(cfg.block >> lvl, 1)
    return xs, ys, z[ok], c[:, ok].T, ((xs // side + ys // side) % 2) == 0


def query_pyramid(query: Tensor, levels: int) -> List[Tensor]:
    """[3,H,W] query -> per pyramid level its colours and gradients [9,h,w] (see `_with_gradients`)."""
    return [_with_gradients(_pool(query, lvl)) for lvl in range(levels)]


def _level(rgb: Tensor, depth: Tensor, alpha: Tensor, pyramid: List[Tensor], K: Tensor, lvl: int, cfg: AlignConfig) -> _Level:
    xs, ys, z, colours, fit = _usable(rgb, depth, alpha, lvl, cfg)
    Kl = scale_intrinsics(K, 0.5**lvl, 0.5**lvl)
    uv1 = torch.stack([xs + 0.5, ys + 0.5, torch.ones_like(z)], -1)
    points = (uv1 @ torch.linalg.inv(Kl).T) * z[:, None]
    return _Level(points, colours, fit, pyramid[lvl], Kl, 2.0**lvl)


def _rodrigues(w: Tensor) -> Tensor:
    """[3] axis-angle -> [3,3] rotation."""
    theta = torch.linalg.norm(w)
    Wx = torch.zeros(3, 3, dtype=w.dtype, device=w.device)
    Wx[0, 1], Wx[0, 2], Wx[1, 2] = -w[2], w[1], -w[0]
    Wx = Wx - Wx.T
    if theta < 1e-12:
        return torch.eye(3, dtype=w.dtype, device=w.device) + Wx
    return (torch.eye(3, dtype=w.dtype, device=w.device) + torch.sin(theta) / theta * Wx
            + (1 - torch.cos(theta)) / theta**2 * Wx @ Wx)


class _Params:
    """Pose correction (R, t: render camera -> query camera) and per-channel brightness (gain, bias)."""

    def __init__(self, device: torch.device):
        self.R = torch.eye(3, device=device)
        self.t = torch.zeros(3, device=device)
        self.gain = torch.ones(3, device=device)
        self.bias = torch.zeros(3, device=device)

    def updated(self, step: Tensor) -> "_Params":
        """Left-multiplied pose step (rotation vector, translation) and additive brightness step, [12]."""
        out = _Params(step.device)
        dR = _rodrigues(step[:3].double()).float()
        out.R, out.t = dR @ self.R, dR @ self.t + step[3:6]
        out.gain, out.bias = self.gain + step[6:9], self.bias + step[9:12]
        return out


def _project(lv: _Level, p: _Params, sel: Tensor):
    """Selected points moved by the pose correction: camera points [P,3] and their query pixels [P,2]."""
    X = lv.points[sel] @ p.R.T + p.t
    return X, (X @ lv.K.T)[:, :2] / X[:, 2:3].clamp_min(1e-9)


def _inside(X: Tensor, uv: Tensor, h: int, w: int, margin: float) -> Tensor:
    """[P] mask of points in front of the camera that project at least `margin` pixels inside h x w."""
    lo = 0.5 + margin
    return (X[:, 2] > 1e-6) & (uv[:, 0] > lo) & (uv[:, 0] < w - lo) & (uv[:, 1] > lo) & (uv[:, 1] < h - lo)


def _residuals(lv: _Level, p: _Params, sel: Tensor, jacobian: bool):
    """Residuals query(warp(x)) - (gain * render(x) + bias) [M,3] of the selected pixels that land inside
    the query, how many did not, and with `jacobian` d residual / d parameters [M,3,12] and d pixel /
    d pose [M,2,6]."""
    X, uv = _project(lv, p, sel)
    inside = _inside(X, uv, *lv.query.shape[-2:], 0.0)
    X, uv = X[inside], uv[inside]
    q = _sample(lv.query, uv)  # [M,9]
    c = lv.colours[sel][inside]
    r = q[:, :3] - (p.gain * c + p.bias)
    lost = int((~inside).sum())
    if not jacobian:
        return r, lost, None, None
    fx, fy = lv.K[0, 0], lv.K[1, 1]
    x, y, z = X.unbind(-1)
    zero = torch.zeros_like(z)
    duv_dX = torch.stack([torch.stack([fx / z, zero, -fx * x / z**2], -1),
                          torch.stack([zero, fy / z, -fy * y / z**2], -1)], 1)  # [M,2,3]
    minus_skew = torch.stack([torch.stack([zero, z, -y], -1), torch.stack([-z, zero, x], -1),
                              torch.stack([y, -x, zero], -1)], 1)  # d(w x X)/dw = -[X]x, [M,3,3]
    eye = torch.eye(3, device=X.device).expand(len(X), 3, 3)
    duv = duv_dX @ torch.cat([minus_skew, eye], -1)  # [M,2,6]
    grad = torch.stack([q[:, 3:6], q[:, 6:9]], -1)  # [M,3,2]
    return r, lost, torch.cat([grad @ duv, -torch.diag_embed(c), -eye], -1), duv


def _sample(image: Tensor, uv: Tensor) -> Tensor:
    """Bilinear read of a [C,h,w] image at continuous pixels [M,2] (centres at +0.5) -> [M,C]."""
    h, w = image.shape[-2:]
    grid = (uv / uv.new_tensor([w, h])) * 2 - 1
    return F.grid_sample(image[None], grid[None, None], mode="bilinear", align_corners=False)[0, :, 0].T


def _huber(r: Tensor, k: float) -> Tuple[Tensor, Tensor]:
    """Huber cost and IRLS weights of residuals r (any shape) at threshold k."""
    a = r.abs()
    cost = torch.where(a <= k, 0.5 * r**2, k * (a - 0.5 * k))
    return cost, torch.where(a <= k, torch.ones_like(a), k / a.clamp_min(1e-12))


def _robust_sigma(r: Tensor) -> float:
    """1.4826 x the median absolute residual (the standard deviation for Gaussian noise), at least 1e-3."""
    return max(1.4826 * float(r.abs().median()), 1e-3) if r.numel() else 1e-3


def _solve_level(lv: _Level, p: _Params, cfg: AlignConfig) -> Tuple[_Params, dict]:
    """Levenberg-Marquardt with Huber weights on the solving pixels of one level, from p. The pixels are
    those that start a few pixels inside the query; one that leaves it costs as an outlier would, so
    that the solve gains nothing by pushing badly fitting pixels out of the image."""
    X, uv = _project(lv, p, lv.fit)
    sel = lv.fit.clone()
    sel[lv.fit] = _inside(X, uv, *lv.query.shape[-2:], 2.0)
    n = int(sel.sum())
    if n < cfg.min_pixels:
        return p, {"pixels": n, "iterations": 0}
    r, lost, J, duv = _residuals(lv, p, sel, True)
    k = cfg.huber * _robust_sigma(r)

    def total(r: Tensor, lost: int) -> Tensor:
        return (_huber(r, k)[0].sum() + lost * 3 * 1.5 * k**2) / n  # a lost pixel: three residuals of 2k

    cost = total(r, lost)
    lam, it = 1e-3, 0
    for it in range(1, cfg.iterations + 1):
        wts = _huber(r, k)[1].reshape(-1, 1)
        Jf = J.reshape(-1, 12)
        H = (Jf.T @ (Jf * wts)).double()
        g = (Jf.T @ (wts * r.reshape(-1, 1))).double()[:, 0]
        step = torch.linalg.solve(H + lam * torch.diag(H.diagonal().clamp_min(1e-12)), -g).float()
        cand = p.updated(step)
        r2, lost2, J2, duv2 = _residuals(lv, cand, sel, True)
        cost2 = total(r2, lost2)
        if cost2 < cost:
            moved = float((duv @ step[:6]).norm(dim=-1).mean()) * lv.scale
            p, r, J, duv, cost, lam = cand, r2, J2, duv2, cost2, max(lam / 10, 1e-7)
            if moved < cfg.converged_px / 4:
                break
        else:
            lam *= 10
            if lam > 1e4:
                break
    return p, {"pixels": n, "iterations": it, "cost": float(cost)}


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
    p, levels = _Params(rgb.device), []
    for lvl in reversed(range(cfg.levels)):
        lv = _level(rgb, depth, alpha, pyramid, K, lvl, cfg)
        if not levels:  # brightness starts from a least-squares fit at the coarsest level
            q = _sample(lv.query[:3], _project(lv, p, lv.fit)[1])
            p.gain, p.bias = _fit_brightness(q, lv.colours[lv.fit])
        p, s = _solve_level(lv, p, cfg)
        levels.append(s)
    step = torch.eye(4, device=rgb.device)
    step[:3, :3], step[:3, 3] = p.R, p.t
    everything = torch.ones_like(lv.fit)
    moved = float((_project(lv, p, everything)[1] - _project(lv, _Params(rgb.device), everything)[1]).norm(dim=-1).mean())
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
