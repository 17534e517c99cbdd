"""Parity of our torch rasterizer with gsplat's CUDA kernels (run on a GPU machine), and of
`render_gaussians`' colours evaluated before rasterizing (`sh_colors`) with gsplat's own SH evaluation;
writes JSON.

    python scripts/gpu_parity.py --out parity.json
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import gsplat
import torch
import tyro

from ulfloc_ns.render.gaussians import sh_colors
from ulfloc_ns.render.torch_rasterizer import rasterization as torch_rasterization
from ulfloc_ns.synthetic import SyntheticConfig, make_cameras, make_gaussians


def scene(device: str, sh_degree: int = 3):
    cfg = SyntheticConfig()
    g = make_gaussians(cfg)
    n = len(g.means)
    gen = torch.Generator().manual_seed(0)
    sh = torch.zeros(n, (sh_degree + 1) ** 2, 3)
    sh[:, 0] = (g.rgb - 0.5) / 0.28209479177387814
    sh[:, 1:] = 0.05 * torch.randn(n, sh.shape[1] - 1, 3, generator=gen)
    viewmats = make_cameras(cfg)[:4]
    K = torch.tensor([[cfg.focal, 0, cfg.width / 2 + 1.5], [0, cfg.focal, cfg.height / 2 - 1.0], [0, 0, 1.0]])
    args = dict(means=g.means, quats=g.quats, scales=g.scales, opacities=g.opacities * 0.8, colors=sh,
                viewmats=viewmats, Ks=K.expand(4, 3, 3).contiguous(), width=cfg.width, height=cfg.height)
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in args.items()}


def compare(mode: str, device: str) -> dict:
    args = scene(device)
    bg = torch.rand(4, 3, device=device, generator=torch.Generator(device).manual_seed(1))
    kw = dict(sh_degree=3, render_mode="RGB+ED", rasterize_mode=mode, backgrounds=bg, packed=False)
    a, alpha_a, meta_a = gsplat.rasterization(**args, **kw)
    torch.cuda.synchronize()
    t = time.perf_counter()
    b, alpha_b, meta_b = torch_rasterization(**args, **kw)
    torch.cuda.synchronize()
    t_torch = time.perf_counter() - t
    rgb = (a[..., :3] - b[..., :3]).abs()
    valid = alpha_a[..., 0] > 0.5
    depth = (a[..., 3] - b[..., 3]).abs()[valid]
    # Radii drive densification: ours follow the kernel's opacity-aware bound.
    radii_a, radii_b = meta_a["radii"].long(), meta_b["radii"].long()
    return {
        "rasterize_mode": mode,
        "max_rgb_diff": float(rgb.max()),
        "mean_rgb_diff": float(rgb.mean()),
        "max_alpha_diff": float((alpha_a - alpha_b).abs().max()),
        "median_depth_diff": float(depth.median()),
        "radii_equal_fraction": float((radii_a == radii_b).float().mean()),
        "max_radii_diff": int((radii_a - radii_b).abs().max()),
        "visible_gsplat_torch": [int((radii_a > 0).all(-1).sum()), int((radii_b > 0).all(-1).sum())],
        "torch_rasterizer_seconds_4_views": t_torch,
        "gaussians": int(args["means"].shape[0]),
        "resolution": [args["width"], args["height"]],
    }


def compare_sh(device: str) -> dict:
    """gsplat's render and gradients with its SH evaluation (`sh_degree`) and with `sh_colors`' [C,N,3]."""
    args = scene(device)
    sh, means = args.pop("colors").requires_grad_(), args.pop("means").requires_grad_()
    kw = dict(render_mode="RGB+ED", rasterize_mode="antialiased", packed=False)
    out = {}
    for name, colors, degree in (("gsplat", lambda: sh, 3), ("sh_colors", lambda: sh_colors(3, sh, means, args["viewmats"], "gsplat"), None)):
        render, alpha, _ = gsplat.rasterization(means=means, colors=colors(), sh_degree=degree, **args, **kw)
        out[name] = (render.detach(), *torch.autograd.grad(render.sum() + alpha.sum(), [means, sh]))
    (a, ga_m, ga_sh), (b, gb_m, gb_sh) = out["gsplat"], out["sh_colors"]
    rel = lambda x, y: float((x - y).abs().max() / y.abs().max())  # noqa: E731
    return {"render_equal": bool(torch.equal(a, b)), "max_render_diff": float((a - b).abs().max()),
            "means_grad_max_relative_diff": rel(gb_m, ga_m), "sh_grad_max_relative_diff": rel(gb_sh, ga_sh)}


def main(out: Path = Path("parity.json")) -> None:
    res = {"gsplat": gsplat.__version__, "torch": torch.__version__, "gpu": torch.cuda.get_device_name(),
           "results": [compare(m, "cuda") for m in ("classic", "antialiased")], "sh_colors": compare_sh("cuda")}
    out.write_text(json.dumps(res, indent=2))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    tyro.cli(main)
