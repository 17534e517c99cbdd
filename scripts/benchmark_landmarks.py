"""Time landmark building (K.C. sampling + GWFF) on a synthetic map of a chosen size; writes JSON.

    python scripts/benchmark_landmarks.py --spacing 0.0087 --views 100 --width 640 --out lm_bench.json

spacing 0.0087 gives about 1,000,000 ground-truth Gaussians (the [landmarks] target: under 60 s for
1M Gaussians over 100 views on an H100). Views are rendered from the Gaussians themselves.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Iterator

import torch
import tyro

from ulfloc_ns.features import load_extractor
from ulfloc_ns.landmarks.build import LandmarkConfig, build_from_views
from ulfloc_ns.landmarks.views import View
from ulfloc_ns.render import rasterize
from ulfloc_ns.synthetic import SyntheticConfig, make_cameras, make_gaussians


class GaussianViews:
    """Views of ground-truth Gaussians rendered on demand (RGB, expected depth, alpha)."""

    def __init__(self, g, viewmats, K, width, height, device):
        self.g, self.viewmats, self.K, self.size, self.device = g, viewmats.to(device), K.to(device), (width, height), device

    def __iter__(self) -> Iterator[View]:
        g = self.g
        for vm in self.viewmats:
            with torch.no_grad():
                out, alpha, _ = rasterize(g.means, g.quats, g.scales, g.opacities, g.rgb, vm[None], self.K[None],
                                          *self.size, render_mode="RGB+ED")
            yield View(vm, self.K, out[0, ..., :3].clamp(0, 1).permute(2, 0, 1), out[0, ..., 3], alpha[0, ..., 0])


def main(spacing: float = 0.045, views: int = 40, width: int = 160, num_landmarks: int = 20000,
         out: Path = Path("lm_bench.json")) -> None:
    device = "cuda" if torch.cuda.is_available() else "cpu"
    cfg = SyntheticConfig(width=width, height=width * 3 // 4, focal=130 * width / 160, spacing=spacing, num_views=views)
    g = make_gaussians(cfg)
    g.means, g.quats, g.scales, g.opacities, g.rgb = (t.to(device) for t in (g.means, g.quats, g.scales, g.opacities, g.rgb))
    K = torch.tensor([[cfg.focal, 0, cfg.width / 2], [0, cfg.focal, cfg.height / 2], [0, 0, 1.0]])
    vs = GaussianViews(g, make_cameras(cfg), K, cfg.width, cfg.height, device)
    ext = load_extractor("xfeat", device=device)
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    res = build_from_views(g.means, g.quats, g.scales, vs, ext, LandmarkConfig(num_landmarks=num_landmarks))
    if device == "cuda":
        torch.cuda.synchronize()
    report = {
        "device": torch.cuda.get_device_name() if device == "cuda" else "cpu",
        "gaussians": int(len(g.means)), "views": views, "resolution": [cfg.width, cfg.height],
        "landmarks": int(len(res["ids"])), "seconds": time.perf_counter() - t,
        "peak_gpu_memory_mib": torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None,
    }
    out.write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    tyro.cli(main)
