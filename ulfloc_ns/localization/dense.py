"""Dense matching of a query with a render of the map, for render-and-match refinement (`refine.py`):
match dense features coarse to fine, then lift the render's pixels with its depth.

Coarse matching is on the 1/8 grid (dual-softmax at temperature T, mutual nearest neighbours, render
cells that the model covers only); LGCV removes inconsistent coarse matches. The fine stage then
places each match inside its 8x8 cells, in one of two ways:
- `window` (the paper's): the pair of 8x8 windows is matched again at full working resolution on
  bilinearly upsampled features, dual-softmax and mutual nearest neighbours within the pair;
- `learned`: the extractor's own fine head (XFeat*'s fine matcher) predicts the sub-cell offset.
Upsampled features carry no information below the cell size, so `window` pulls matches towards the
render's own grid; `auto` uses `learned` where the extractor has one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ..features import Extractor
from ..common.blocks import block_rows
from ..common.device import small_tensor
from .lgcv import lgcv


@dataclass
class DenseMatchConfig:
    """Dense render-and-match: 1/8-grid matches, LGCV, fine offsets, lifting through the rendered depth."""

    temperature: float = 0.1
    """Dual-softmax temperature T of the coarse (1/8-grid) matching."""
    coarse_threshold: float = 0.0
    """Minimum dual-softmax confidence of a coarse match."""
    fine_threshold: float = 0.0
    """Minimum dual-softmax confidence of a match inside an 8x8 window (`fine` = window)."""
    use_lgcv: bool = True
    """Reject coarse matches with Local Geometric Consistency Verification."""
    lgcv_k: int = 8
    """LGCV: nearest neighbours each match is compared with."""
    lgcv_tau_a: float = 0.9659
    """LGCV: a triangle (the match and two neighbours) agrees in angle when the cosines of its angle at the
    match, in query and render, differ by less than 1 - tau_a."""
    lgcv_tau_s: float = 0.1
    """LGCV: a triangle agrees in scale when its three render/query side-length ratios differ by less than
    tau_s times their mean."""
    lgcv_min_support: int = 4
    """LGCV: agreeing triangles a match needs to be kept."""
    lgcv_radius: float = 50.0
    """Neighbour radius in working-resolution pixels (640-px long edge by default)."""
    fine: Literal["auto", "learned", "window", "none"] = "auto"
    """Sub-cell refinement: the extractor's learned offsets (XFeat), 8x8-window matching, or none (auto:
    learned when the extractor has them)."""
    fine_confidence: float = 0.25
    """Minimum confidence of a learned fine offset (XFeat's default)."""
    min_alpha: float = 0.5
    """Render pixels less opaque than this are not matched or lifted (their depth is not the surface's)."""


def dual_softmax_mnn(a: Tensor, b: Tensor, temperature: float, threshold: float,
                     block: Optional[int] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """Mutual nearest neighbours under dual-softmax confidence, batched.

    The confidence softmax_rows(S) * softmax_cols(S) = exp(2 S - lse_row - lse_col) is never formed: its
    argmax along a row is that of S - lse_col / 2, its maximum along a column that of S - lse_row / 2,
    and only the mutual pairs get their confidence. S is computed in blocks of rows, twice (once for the
    log-sum-exps, once for the maxima), into two reused buffers of `common.blocks`' size, 16 MB however
    large the grids (two whole [4800,4800] matrices at 640x480 were 184 MB), and faster on a CPU.

    Args:
        a: [B,N,D], b: [B,M,D] L2-normalised features.
        block: elements of S per block (at least one row of every batch; `common.blocks` by default).
    Returns:
        batch ids, row ids, column ids of the matches (ordered by batch, then row).
    """
    (B, N, _), M = a.shape, b.shape[1]
    if N == 0 or M == 0:
        empty = torch.zeros(0, dtype=torch.long, device=a.device)
        return empty, empty, empty
    step = block_rows(B * M, block)
    bias, bt = a.new_full((1, 1, 1), -1.0 / temperature), b.transpose(1, 2)
    buf, tmp = a.new_empty(B, min(step, N), M), a.new_empty(B, min(step, N), M)
    stable = 2.0 / temperature >= 80.0  # exp could underflow to 0 for a whole row

    def sim(s: int) -> Tensor:  # rows s:s+step of (S - 1) / T <= 0 for unit vectors
        return torch.baddbmm(bias, a[:, s:s + step], bt, alpha=1.0 / temperature, out=buf[:, : min(step, N - s)])

    # Each block's results go straight into their rows (`out=`): a block costs a dozen or so ops, no copies.
    lse_row = a.new_empty(B, N)
    lse_col = a.new_full((B, M), float("-inf") if stable else 0.0)
    for s in range(0, N, step):
        x = sim(s)
        if stable:
            torch.logsumexp(x, 2, out=lse_row[:, s:s + step])
            lse_col = torch.logaddexp(lse_col, torch.logsumexp(x, 1))
        else:
            e = torch.exp(x, out=tmp[:, : x.shape[1]])
            torch.sum(e, 2, out=lse_row[:, s:s + step])
            lse_col += e.sum(1)
    if not stable:
        lse_row.log_()
        lse_col.log_()
    half_row, half_col = 0.5 * lse_row, 0.5 * lse_col[:, None, :]
    best_col, s_best = a.new_empty(B, N, dtype=torch.long), a.new_empty(B, N)
    col_max = a.new_full((B, M), float("-inf"))
    for s in range(0, N, step):
        x = sim(s)
        t, best = tmp[:, : x.shape[1]], best_col[:, s:s + step]
        torch.argmax(torch.sub(x, half_col, out=t), 2, out=best)
        torch.gather(x, 2, best[..., None], out=s_best[:, s:s + step, None])
        torch.maximum(col_max, torch.sub(x, half_row[:, s:s + step, None], out=t).amax(1), out=col_max)
    # A row's value at its best column, S - lse_row / 2, is the same rounding of the same operands as in the block.
    mutual = s_best - half_row == torch.gather(col_max, 1, best_col)
    rows = torch.arange(N, device=a.device).expand_as(best_col)
    first = torch.full_like(lse_col, N, dtype=torch.long).scatter_reduce_(
        1, best_col, torch.where(mutual, rows, N), "amin")
    mutual &= torch.gather(first, 1, best_col) == rows
    conf = torch.exp(2 * s_best - lse_row - torch.gather(lse_col, 1, best_col))  # [B,N], of each row's best pair
    bi, ri = torch.nonzero(mutual & (conf > threshold), as_tuple=True)  # the one wait for a GPU
    return bi, ri, best_col[bi, ri]


def dense_matches(fq_raw: Tensor, fr_raw: Tensor, render_alpha: Tensor, cfg: DenseMatchConfig,
                  extractor: Extractor) -> Tuple[Tensor, Tensor, dict]:
    """Pixel matches between a query and a render at working resolution.

    Args:
        fq_raw, fr_raw: [D,h,w] raw dense features of query and render (1/8 of the working size H x W).
        render_alpha: [H,W] rendered opacity.
    Returns:
        query pixels [M,2], render pixels [M,2] (continuous, centres at +0.5), and counts per stage.
    """
    fq, fr = F.normalize(fq_raw, dim=0), F.normalize(fr_raw, dim=0)
    D, h, w = fq.shape
    H, W = render_alpha.shape
    sx, sy = W / w, H / h
    cell_alpha = F.interpolate(render_alpha[None, None], (h, w), mode="area")[0, 0].reshape(-1)
    covered = torch.nonzero(cell_alpha >= cfg.min_alpha)[:, 0]  # render cells that may match
    _, iq, ir = dual_softmax_mnn(fq.reshape(D, -1).T[None], fr.reshape(D, -1).T[covered][None], cfg.temperature,
                                 cfg.coarse_threshold)
    ir = covered[ir]
    stats = {"coarse_matches": len(iq)}
    cell = lambda i: torch.stack([(i % w).float(), (i // w).float()], -1)  # noqa: E731
    scale = small_tensor([sx, sy], fq)
    if cfg.use_lgcv and len(iq):
        keep = lgcv((cell(iq) + 0.5) * scale, (cell(ir) + 0.5) * scale, cfg.lgcv_k, cfg.lgcv_tau_a, cfg.lgcv_tau_s,
                    cfg.lgcv_min_support, cfg.lgcv_radius)
        keep = torch.nonzero(keep)[:, 0]
        iq, ir = iq[keep], ir[keep]
    stats["after_lgcv"] = len(iq)
    mode = cfg.fine if cfg.fine != "auto" else ("learned" if extractor.has_learned_fine else "window")
    if mode == "none" or len(iq) == 0:
        return (cell(iq) + 0.5) * scale, (cell(ir) + 0.5) * scale, stats
    if mode == "learned":
        offsets, conf = extractor.fine_offsets(fq_raw.reshape(D, -1).T[iq], fr_raw.reshape(D, -1).T[ir])
        ok = torch.nonzero(conf > cfg.fine_confidence)[:, 0]
        px = scale / 8  # working pixels per 1/8-map pixel / 8
        # The render point is the cell's pixel 3 (centre 3.5), the query point the soft-argmax bin's centre:
        # matching an image with itself shifted by known sub-pixel amounts, this convention's mean error is
        # under 0.13 px (0.52 in y on one fox view), where render points at the cell corner were off by
        # about (-0.5, -0.6) px on every image (scripts/fine_offset_bias.py, 640-px long edge).
        q_px = (cell(iq[ok]) * 8 + 4 + offsets[ok]) * px
        r_px = (cell(ir[ok]) * 8 + 3.5) * px
        stats["fine_matches"] = len(q_px)
        return q_px, r_px, stats
    wx, wy = int(round(sx)), int(round(sy))
    up = lambda f: F.normalize(F.interpolate(f[None], (h * wy, w * wx), mode="bilinear", align_corners=False)[0], dim=0)  # noqa: E731

    def windows(f: Tensor, idx: Tensor) -> Tensor:  # [D,h*wy,w*wx] -> [M, wy*wx, D]
        f = f.reshape(D, h, wy, w, wx).permute(1, 3, 2, 4, 0).reshape(h * w, wy * wx, D)
        return f[idx]

    b, pq, pr = dual_softmax_mnn(windows(up(fq), iq), windows(up(fr), ir), cfg.temperature, cfg.fine_threshold)
    off = lambda p: torch.stack([(p % wx).float(), (p // wx).float()], -1)  # noqa: E731
    win, step = small_tensor([wx, wy], fq), small_tensor([sx / wx, sy / wy], fq)
    q_px = (cell(iq[b]) * win + off(pq) + 0.5) * step
    r_px = (cell(ir[b]) * win + off(pr) + 0.5) * step
    stats["fine_matches"] = len(q_px)
    return q_px, r_px, stats


def lift(pixels: Tensor, depth: Tensor, alpha: Tensor, K: Tensor, viewmat: Tensor, min_alpha: float = 0.5) -> Tuple[Tensor, Tensor]:
    """Back-projects render pixels to world points with the rendered depth (nearest pixel).

    Args:
        pixels: [M,2] continuous pixels. depth, alpha: [H,W]. K: [3,3]. viewmat: [4,4] w2c.
    Returns:
        points [M',3] in the viewmat's world frame and the indices [M'] of the pixels with valid depth.
    """
    H, W = depth.shape
    ix, iy = pixels[:, 0].long().clamp(0, W - 1), pixels[:, 1].long().clamp(0, H - 1)
    z, a = depth[iy, ix], alpha[iy, ix]
    ok = (a >= min_alpha) & (z > 0) & torch.isfinite(z)
    idx = torch.nonzero(ok)[:, 0]  # the one wait for the device (inv_ex: no check that would wait)
    uv1 = torch.cat([pixels[idx], torch.ones_like(pixels[idx, :1])], -1)
    cam = (uv1 @ torch.linalg.inv_ex(K).inverse.T) * z[idx, None]
    c2w = torch.linalg.inv_ex(viewmat).inverse
    return cam @ c2w[:3, :3].T + c2w[:3, 3], idx
