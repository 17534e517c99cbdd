"""Pure-PyTorch stand-in for `gsplat.rasterization` (pinhole, unpacked), for CPU machines and tests.

Projection and spherical harmonics (of the visible Gaussians only, as in gsplat) are gsplat's own
pure-torch helpers, so `meta` (notably `radii`, [C,N] in gsplat 1.4 and [C,N,2] in 1.5) has the installed
gsplat's layout and its DefaultStrategy densifies with it; radii get gsplat 1.5's opacity-aware bound.
Compositing is tiled like gsplat's CUDA kernel: each tile composites only the Gaussians whose box
touches it, front to back, with the kernel's constants (alpha <= 0.999, skip alpha < 1/255, stop before
transmittance would fall to 1e-4). Compositing has a hand-written backward (`_TileComposite`); projection
and SH go through autograd. Memory is bounded by processing tiles in chunks of similar Gaussian counts.
"""

from __future__ import annotations

import math
from typing import Dict, List, Literal, Optional, Tuple

import torch
from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci, _spherical_harmonics
from torch import Tensor

RenderMode = Literal["RGB", "D", "ED", "RGB+D", "RGB+ED"]

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
T_MIN = 1e-4


def _tile_intersections(
    means2d: Tensor, radii: Tensor, width: int, height: int, tile_size: int
) -> Tuple[Tensor, Tensor, int, int]:
    """Lists (tile, gaussian) pairs, with each tile's Gaussians in the order given (pre-sorted by depth).

    Args:
        means2d: [N,2] pixel centres of the visible Gaussians.
        radii: [N,2] pixel half-extents (x, y), > 0.
    Returns:
        tile_ids [M], gauss_ids [M] sorted by tile then input order, and the tile grid size (tw, th).
    """
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    x0 = ((means2d[:, 0] - radii[:, 0]) / tile_size).floor().clamp(0, tw - 1).long()
    x1 = ((means2d[:, 0] + radii[:, 0]) / tile_size).floor().clamp(0, tw - 1).long()
    y0 = ((means2d[:, 1] - radii[:, 1]) / tile_size).floor().clamp(0, th - 1).long()
    y1 = ((means2d[:, 1] + radii[:, 1]) / tile_size).floor().clamp(0, th - 1).long()
    nx, ny = x1 - x0 + 1, y1 - y0 + 1
    counts = nx * ny
    gauss_ids = torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)
    # Position of each pair inside its Gaussian's box, decoded into (dx, dy).
    starts = torch.cumsum(counts, 0) - counts
    local = torch.arange(int(counts.sum()), device=counts.device) - starts[gauss_ids]
    dx, dy = local % nx[gauss_ids], local // nx[gauss_ids]
    tile_ids = (y0[gauss_ids] + dy) * tw + x0[gauss_ids] + dx
    # Stable sort by tile keeps the depth order within a tile.
    order = torch.sort(tile_ids, stable=True).indices
    return tile_ids[order], gauss_ids[order], tw, th


def _project(
    means: Tensor, covars: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int, eps2d: float,
    near_plane: float, far_plane: float, calc_compensations: bool,
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Optional[Tensor]]:
    """gsplat's torch projection of only the Gaussians within each camera's depth range; the others get
    zero radii, means2d, conics and compensations. Projecting a Gaussian at depth ~0 overflows its 2D
    covariance to inf (det = inf - inf = NaN); masked out of the image, it still sends back
    0 x NaN = NaN through autograd and turns its parameters NaN (one Gaussian with |depth| < 1e-9
    among ~30k did so in about one CPU test run of four).

    Args:
        means [N,3], covars [N,3,3], viewmats [C,4,4], Ks [C,3,3].
    Returns:
        gsplat's (radii [C,N,2] or [C,N], means2d [C,N,2], depths [C,N], conics [C,N,3],
        compensations [C,N] or None).
    """
    C, N = viewmats.shape[0], means.shape[0]
    depths = torch.einsum("cj,nj->cn", viewmats[:, 2, :3], means) + viewmats[:, 2, 3:]
    inside = (depths.detach() > near_plane) & (depths.detach() < far_plane)
    radii = means2d = conics = compensations = None
    for c in range(C):
        ids = torch.nonzero(inside[c]).squeeze(-1)
        r, m2d, _, con, comp = _fully_fused_projection(
            means[ids], covars[ids], viewmats[c : c + 1], Ks[c : c + 1], width, height, eps2d=eps2d,
            near_plane=near_plane, far_plane=far_plane, calc_compensations=calc_compensations,
        )
        if radii is None:  # gsplat 1.4's radii are [C,N], 1.5's [C,N,2]
            radii = r.new_zeros((C, N) + r.shape[2:])
            means2d, conics = m2d.new_zeros(C, N, 2), con.new_zeros(C, N, 3)
            compensations = None if comp is None else comp.new_zeros(C, N)
        radii[c, ids], means2d[c, ids], conics[c, ids] = r[0], m2d[0], con[0]
        if compensations is not None:
            compensations[c, ids] = comp[0]
    return radii, means2d, depths, conics, compensations


def _opacity_aware_radii(radii: Tensor, means2d: Tensor, conics: Tensor, opacities: Tensor, width: int,
                         height: int) -> Tensor:
    """gsplat 1.5's CUDA bound (arXiv 2402.00525, B.2): a Gaussian whose opacity is below 1/255 is culled,
    the others get a box of min(3.33, sqrt(2 ln(255 opacity))) sigmas, outside which alpha < 1/255. The
    image is the same as with 3.33 sigmas (compositing skips alpha < 1/255), but fewer tiles are visited
    and radii, which the densification strategy reads, are the CUDA kernel's.

    Args:
        radii [C,N,2] or [C,N] (projection's, 0 = culled), means2d [C,N,2], conics [C,N,3] (inverse of the
        blurred 2D covariance), opacities [C,N] (with compensation).
    Returns:
        radii in the same layout and dtype.
    """
    a, b, c = conics.detach().unbind(-1)
    det = (a * c - b * b).clamp_min(1e-20)
    sigma = torch.stack([c / det, a / det], dim=-1).clamp_min(0).sqrt()  # the 2D covariance's diagonal
    op = opacities.detach()
    extend = torch.sqrt(2.0 * torch.log((op / ALPHA_MIN).clamp_min(1.0))).clamp_max(3.33)
    r = torch.ceil(extend[..., None] * sigma)
    m = means2d.detach()
    keep = (
        ((radii > 0) if radii.dim() == 3 else (radii > 0)[..., None]).all(-1)
        & (op >= ALPHA_MIN) & (r > 0).all(-1)
        & (m[..., 0] + r[..., 0] > 0) & (m[..., 0] - r[..., 0] < width)
        & (m[..., 1] + r[..., 1] > 0) & (m[..., 1] - r[..., 1] < height)
    )
    r = torch.where(keep[..., None], r, torch.zeros_like(r))
    return (r if radii.dim() == 3 else r.amax(-1)).to(radii.dtype)


def _tile_chunks(per_tile: Tensor, pixels_per_tile: int, max_pairs: int, fill: float = 0.8) -> List[Tensor]:
    """Groups the non-empty tiles, most Gaussians first, into chunks of similar counts: a chunk is padded
    to its first tile's count, so each chunk's smallest tile keeps at least `fill` of it (padding to one
    maximum wasted ~40 % of the work on a 384x256 view), and holds at most max_pairs (Gaussian, pixel) pairs.

    Args:
        per_tile: [n_tiles] Gaussians per tile.
    Returns:
        the chunks' tile indices.
    """
    counts, order = torch.sort(per_tile, descending=True)
    counts = counts.tolist()
    chunks, i = [], 0
    while i < len(counts) and counts[i] > 0:
        k_max = counts[i]
        j = i + 1
        limit = min(len(counts), i + max(1, max_pairs // (k_max * pixels_per_tile)))
        while j < limit and counts[j] >= fill * k_max:
            j += 1
        chunks.append(order[i:j])
        i = j
    return chunks


def _alphas(dx: Tensor, dy: Tensor, conics: Tensor, opac: Tensor) -> Tensor:
    """alpha [T,K,P] of each Gaussian at each pixel of its tile (formula in `_TileComposite`), for
    `composite_tiles`' arguments."""
    # Full-size [T,K,P] work is done in place: on a CPU it is bound by memory traffic.
    a, b, c = conics.unbind(-1)
    sx, sy = dx.square().mul_(0.5 * a[..., None]), dy.square().mul_(0.5 * c[..., None])  # [T,K,S]
    sigma = torch.add(sy[..., :, None], sx[..., None, :])
    sigma = sigma.addcmul_((b[..., None] * dx)[..., None, :], dy[..., :, None]).flatten(-2)
    alpha = sigma.clamp_min(0).neg_().exp_().mul_(opac[..., None]).clamp_max_(ALPHA_MAX)
    return alpha.masked_fill_((sigma < 0) | (alpha < ALPHA_MIN), 0.0)


def composite_tiles(dx: Tensor, dy: Tensor, conics: Tensor, opac: Tensor, feats: Tensor) -> Tuple[Tensor, Tensor]:
    """Front-to-back compositing of a chunk of tiles (`_TileComposite`, whose backward it has when a
    gradient is wanted).

    Args:
        dx, dy: [T,K,S] (S = tile size) pixel-centre offsets from each Gaussian's mean along the tile's
            columns and rows. conics: [T,K,3] (a, b, c). opac: [T,K] (0 for padding). feats: [T,K,D].
    Returns:
        image [T,P,D] and alpha [T,P], P = S*S pixels, rows first.
    """
    if torch.is_grad_enabled() and any(x.requires_grad for x in (dx, dy, conics, opac, feats)):
        return _TileComposite.apply(dx, dy, conics, opac, feats)
    # Renders for localization keep nothing for a backward: w_k = T_k - T_{k+1} is one pass over the
    # products, where the training forward's separate T_k and w_k = alpha_k T_k take four (15-20 % of a
    # 640x480 render on a CPU).
    trans = _alphas(dx, dy, conics, opac).neg_().add_(1.0).cumprod_(dim=1)  # after each Gaussian
    weights = torch.empty_like(trans)
    weights[:, :1] = 1.0 - trans[:, :1]
    torch.sub(trans[:, :-1], trans[:, 1:], out=weights[:, 1:])
    weights.masked_fill_(trans <= T_MIN, 0.0)  # the kernel stops before such a Gaussian
    return torch.einsum("tkp,tkd->tpd", weights, feats), weights.sum(dim=1)


class _TileComposite(torch.autograd.Function):
    """Front-to-back compositing of a chunk of tiles, each with K Gaussians in depth order, with a
    hand-written backward (as gsplat's kernel has): autograd through cumprod, exp and the masks kept
    a dozen [T,K,P] tensors per chunk and took most of a training step's time.

    Forward, per pixel p of a tile and Gaussian k (kernel constants, see the module docstring):
        sigma = a/2 dx^2 + c/2 dy^2 + b dx dy (separable over the tile's columns x and rows y)
        alpha_k = min(opacity_k exp(-sigma_k), ALPHA_MAX), set to 0 where sigma < 0 or alpha < ALPHA_MIN
        w_k = alpha_k prod_{j<k} (1 - alpha_j), set to 0 from the Gaussian that takes it to T_MIN or below
        image = sum_k w_k f_k, alpha = sum_k w_k
    Backward, with v_k = dL/dimage . f_k + dL/dalpha:
        dL/df_k = sum_p w_k dL/dimage,
        dL/dalpha_k = v_k T_k - sum_{j>k} v_j w_j / (1 - alpha_k)   (T_k the transmittance before k)
    and through alpha only where it was neither clamped nor dropped (autograd's gradients of the same
    forward, to rounding)."""

    @staticmethod
    def forward(ctx, dx: Tensor, dy: Tensor, conics: Tensor, opac: Tensor, feats: Tensor) -> Tuple[Tensor, Tensor]:
        """`composite_tiles`' arguments and results, with what the backward needs saved."""
        alpha = _alphas(dx, dy, conics, opac)
        trans_incl = torch.rsub(alpha, 1.0).cumprod_(dim=1)
        trans = torch.ones_like(alpha)
        trans[:, 1:] = trans_incl[:, :-1]
        trans.masked_fill_(trans_incl <= T_MIN, 0.0)  # T_k, 0 once the kernel stops
        weights = alpha * trans
        ctx.save_for_backward(dx, dy, conics, opac, feats, alpha, trans)
        return torch.einsum("tkp,tkd->tpd", weights, feats), weights.sum(dim=1)

    @staticmethod
    def backward(ctx, g_img: Tensor, g_alpha: Tensor):
        dx, dy, conics, opac, feats, alpha, trans = ctx.saved_tensors
        weights = alpha * trans
        g_feats = torch.einsum("tkp,tpd->tkd", weights, g_img)
        v = torch.einsum("tkd,tpd->tkp", feats, g_img).add_(g_alpha[:, None, :])
        vw = weights.mul_(v)
        # sum_{j>k} v_j w_j, as the suffix sum less its own term: that term carries T_k, so the difference
        # loses no precision that matters next to it.
        later = vw.flip(1).cumsum_(1).flip(1).sub_(vw)
        g = v.mul_(trans).sub_(later.div_(torch.rsub(alpha, 1.0)))
        # dL/dlog(alpha), through alpha = opacity exp(-sigma) where it was neither dropped (alpha = 0,
        # so the product is 0) nor clamped to ALPHA_MAX.
        g.mul_(alpha).masked_fill_(alpha >= ALPHA_MAX, 0.0)
        g_opac = g.sum(-1) / torch.where(opac > 0, opac, torch.ones_like(opac))
        S = dx.shape[-1]
        g = g.unflatten(-1, (S, S))  # -dL/dsigma [T,K,S(y),S(x)]
        a, b, c = conics.unbind(-1)
        col, row = g.sum(-2), g.sum(-1)  # [T,K,S]: summed over rows (per column x), over columns (per row y)
        g_dx_row = torch.einsum("tkyx,tkx->tky", g, dx)  # sum_x g dx, per row
        g_dy_col = torch.einsum("tkyx,tky->tkx", g, dy)  # sum_y g dy, per column
        g_conics = -torch.stack([0.5 * (col * dx * dx).sum(-1), (g_dx_row * dy).sum(-1), 0.5 * (row * dy * dy).sum(-1)], -1)
        g_dx = -(a[..., None] * dx * col + b[..., None] * g_dy_col)
        g_dy = -(c[..., None] * dy * row + b[..., None] * g_dx_row)
        return g_dx, g_dy, g_conics, g_opac, g_feats


def _composite_one_camera(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    features: Tensor,
    depth_order: Tensor,
    radii: Tensor,
    width: int,
    height: int,
    tile_size: int,
    max_pairs: int,
) -> Tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of one camera's visible Gaussians.

    Args:
        means2d [N,2], conics [N,3], opacities [N], features [N,D]: visible Gaussians.
        depth_order: [N] indices sorting the Gaussians front to back.
        radii: [N,2] pixel half-extents.
    Returns:
        image [H,W,D] (sum of weights x features) and alpha [H,W,1].
    """
    D = features.shape[-1]
    device, dtype = features.device, features.dtype
    tile_ids, local_ids, tw, th = _tile_intersections(
        means2d[depth_order], radii[depth_order], width, height, tile_size
    )
    gauss_ids = depth_order[local_ids]
    n_tiles, P = tw * th, tile_size * tile_size
    per_tile = torch.bincount(tile_ids, minlength=n_tiles)
    tile_start = torch.cumsum(per_tile, 0) - per_tile
    # Pixel centres along one tile's rows and columns, and each tile's corner.
    offs = torch.arange(tile_size, device=device, dtype=dtype) + 0.5
    tx = (torch.arange(n_tiles, device=device) % tw).to(dtype) * tile_size
    ty = (torch.arange(n_tiles, device=device) // tw).to(dtype) * tile_size

    out_img = features.new_zeros(n_tiles, P, D)
    out_alpha = features.new_zeros(n_tiles, P)
    for tiles in _tile_chunks(per_tile, P, max_pairs):
        k = torch.arange(int(per_tile[tiles[0]]), device=device)
        valid = k[None, :] < per_tile[tiles, None]  # [T,K]
        idx = (tile_start[tiles, None] + k[None, :]).clamp(max=max(len(gauss_ids) - 1, 0))
        g = gauss_ids[idx]  # [T,K]
        m = means2d[g]  # [T,K,2]
        img, alpha_sum = composite_tiles(
            tx[tiles, None, None] + offs - m[..., :1],  # dx [T,K,S]: along the tile's columns
            ty[tiles, None, None] + offs - m[..., 1:],  # dy [T,K,S]: along its rows
            conics[g], torch.where(valid, opacities[g], opacities.new_zeros(())), features[g])  # padding: opacity 0
        out_img[tiles], out_alpha[tiles] = img, alpha_sum

    def untile(x: Tensor) -> Tensor:
        x = x.reshape(th, tw, tile_size, tile_size, -1).permute(0, 2, 1, 3, 4)
        return x.reshape(th * tile_size, tw * tile_size, -1)[:height, :width]

    return untile(out_img), untile(out_alpha)


def rasterization(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = False,
    tile_size: int = 8,
    backgrounds: Optional[Tensor] = None,
    render_mode: RenderMode = "RGB",
    absgrad: bool = False,
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    max_pairs: int = 1 << 23,
    **_unused: object,
) -> Tuple[Tensor, Tensor, Dict]:
    """Renders Gaussians like `gsplat.rasterization` (pinhole camera, `packed=False` semantics).

    Args:
        means [N,3], quats [N,4] (wxyz, any norm), scales [N,3], opacities [N]: activated parameters.
        colors: [N,D] or [C,N,D] features (sh_degree None) or [N,K,3] SH coefficients.
        viewmats: [C,4,4] OpenCV world-to-camera. Ks: [C,3,3] pixel intrinsics, pixel centres at +0.5.
        backgrounds: [C,D] added to the colour channels where the image is not opaque.
        absgrad: attach `means2d.absgrad`. Autograd gives the summed gradient, not gsplat's sum of
            per-pixel absolute values, so this is |grad| (documented approximation for CPU training).
        tile_size: pixels per tile side. The image does not depend on it; 8 (gsplat's kernel uses 16) is
            1.3-1.7x faster on a CPU, as fewer of a tile's pixels lie outside its small Gaussians.
        max_pairs: bound on (Gaussian, pixel) pairs held at once; memory grows linearly with it.
    Returns:
        render [C,H,W,X], alphas [C,H,W,1], meta with gsplat's keys (means2d retains its grad).
    """
    C = viewmats.shape[0]
    covars, _ = _quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False)
    radii, means2d, depths, conics, compensations = _project(
        means, covars, viewmats, Ks, width, height, eps2d, near_plane, far_plane, rasterize_mode == "antialiased"
    )
    opac = opacities[None].expand(C, -1)
    if compensations is not None:
        opac = opac * compensations
    radii = _opacity_aware_radii(radii, means2d, conics, opac, width, height)
    visible = radii > 0 if radii.dim() == 2 else (radii > 0).all(dim=-1)  # [C,N]

    campos = torch.inverse(viewmats)[:, :3, 3] if sh_degree is not None else None

    def features(c: int, ids: Tensor) -> Tensor:
        """[len(ids), D] colours (SH evaluated, like gsplat, for the visible Gaussians only) and depths."""
        if render_mode in ("D", "ED"):
            return depths[c, ids, None]
        if sh_degree is None:
            f = colors[c, ids] if colors.dim() == 3 else colors[ids]
        else:
            f = torch.clamp_min(_spherical_harmonics(sh_degree, means[ids] - campos[c], colors[ids]) + 0.5, 0.0)
        return torch.cat([f, depths[c, ids, None]], dim=-1) if render_mode in ("RGB+D", "RGB+ED") else f

    renders, alphas = [], []
    for c in range(C):
        ids = torch.nonzero(visible[c]).squeeze(-1)
        r_xy = radii[c, ids] if radii.dim() == 3 else radii[c, ids, None].expand(-1, 2)
        order = torch.argsort(depths[c, ids].detach())
        img, alpha = _composite_one_camera(
            means2d[c, ids], conics[c, ids], opac[c, ids], features(c, ids), order, r_xy.to(means2d.dtype),
            width, height, tile_size, max_pairs,
        )
        renders.append(img)
        alphas.append(alpha)
    render, alpha = torch.stack(renders), torch.stack(alphas)

    if backgrounds is not None and render_mode not in ("D", "ED"):
        n_rgb = backgrounds.shape[-1]
        bg = backgrounds[:, None, None, :] * (1.0 - alpha)
        render = torch.cat([render[..., :n_rgb] + bg, render[..., n_rgb:]], dim=-1)
    if render_mode in ("ED", "RGB+ED"):
        render = torch.cat([render[..., :-1], render[..., -1:] / alpha.clamp(min=1e-10)], dim=-1)

    if absgrad and means2d.requires_grad:
        means2d.register_hook(lambda g: setattr(means2d, "absgrad", g.abs()))
    meta = {
        "batch_ids": None, "camera_ids": None, "gaussian_ids": None, "radii": radii, "means2d": means2d,
        "depths": depths, "conics": conics, "opacities": opac, "width": width, "height": height,
        "tile_size": tile_size, "n_batches": 1, "n_cameras": C,
    }
    return render, alpha, meta
