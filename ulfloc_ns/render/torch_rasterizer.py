"""Pure-PyTorch stand-in for `gsplat.rasterization` (pinhole, unpacked), for CPU machines and tests.

Projection and spherical harmonics (of the visible Gaussians only, as in gsplat) are gsplat's own
pure-torch helpers, so `meta` (notably `radii`, [C,N] in gsplat 1.4 and [C,N,2] in 1.5) has the installed
gsplat's layout and its DefaultStrategy densifies with it; radii get gsplat 1.5's opacity-aware bound.
Compositing is tiled like gsplat's CUDA kernel: each 16x16 tile composites only the Gaussians whose box
touches it, front to back, with the kernel's constants (alpha <= 0.999, skip alpha < 1/255, stop before
transmittance would fall to 1e-4). Everything is differentiable through autograd. Memory is bounded by
processing tiles in chunks of similar Gaussian counts.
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
        # The quadratic form is separable over the tile's columns x and rows y:
        # sigma[y,x] = a/2 dx^2 + c/2 dy^2 + b dx dy, so only its last two terms are [T,K,P]-sized.
        m = means2d[g]  # [T,K,2]
        dx = tx[tiles, None, None] + offs - m[..., :1]  # [T,K,S]
        dy = ty[tiles, None, None] + offs - m[..., 1:]
        a, b, c = conics[g].unbind(-1)  # [T,K]
        sx, sy = 0.5 * a[..., None] * dx * dx, 0.5 * c[..., None] * dy * dy  # [T,K,S]
        sigma = (sy[..., :, None] + sx[..., None, :] + (b[..., None] * dx)[..., None, :] * dy[..., :, None])
        sigma = sigma.flatten(-2)  # [T,K,P], rows first like the pixel layout
        # Padding entries get opacity 0, so alpha < 1/255 drops them. Clamping sigma before exp keeps
        # masked-out entries finite: exp(-sigma) of a far-off pixel would be inf, and where() would then
        # pass inf * 0 = NaN back to the parameters.
        opac = opacities[g]
        opac = torch.where(valid, opac, torch.zeros_like(opac))
        alpha = torch.clamp_max(opac[..., None] * torch.exp(-sigma.clamp_min(0)), ALPHA_MAX)
        alpha = torch.where((sigma >= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
        trans_incl = torch.cumprod(1.0 - alpha, dim=1)  # [T,K,P]
        trans_excl = torch.cat([torch.ones_like(trans_incl[:, :1]), trans_incl[:, :-1]], dim=1)
        # The kernel stops before the Gaussian that would take transmittance to T_MIN or below.
        weights = alpha * trans_excl * (trans_incl > T_MIN).to(dtype)
        out_img[tiles] = torch.einsum("tkp,tkd->tpd", weights, features[g])
        out_alpha[tiles] = weights.sum(dim=1)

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
    tile_size: int = 16,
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
        colors: [N,D] features (sh_degree None) or [N,K,3] SH coefficients.
        viewmats: [C,4,4] OpenCV world-to-camera. Ks: [C,3,3] pixel intrinsics, pixel centres at +0.5.
        backgrounds: [C,D] added to the colour channels where the image is not opaque.
        absgrad: attach `means2d.absgrad`. Autograd gives the summed gradient, not gsplat's sum of
            per-pixel absolute values, so this is |grad| (documented approximation for CPU training).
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

    campos = torch.inverse(viewmats)[:, :3, 3]

    def features(c: int, ids: Tensor) -> Tensor:
        """[len(ids), D] colours (SH evaluated, like gsplat, for the visible Gaussians only) and depths."""
        if render_mode in ("D", "ED"):
            return depths[c, ids, None]
        f = colors[ids] if sh_degree is None else torch.clamp_min(
            _spherical_harmonics(sh_degree, means[ids] - campos[c], colors[ids]) + 0.5, 0.0)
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
