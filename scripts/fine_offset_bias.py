"""Bias of the refinement's fine matches: each image is matched (`refine.dense_matches`, no LGCV) with a
copy of itself shifted by known sub-pixel amounts; the mean error of the matches is the bias of the
pixel convention. Writes JSON.

    python scripts/fine_offset_bias.py IMAGE [IMAGE ...] --long-edge 640 --out fine_bias.json
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import List

import numpy as np
import torch
import torch.nn.functional as F
import tyro

from ulfloc_ns.features import load_extractor
from ulfloc_ns.common.images import read_image
from ulfloc_ns.localization.dense import DenseMatchConfig, dense_matches


@dataclass
class Args:
    images: tyro.conf.Positional[List[Path]]
    long_edge: int = 640
    shifts: int = 16
    """Random shifts per image, uniform in [-4, 4] px on each axis."""
    out: Path = Path("fine_bias.json")


def shifted(image: torch.Tensor, dx: float, dy: float) -> torch.Tensor:
    """[1,3,H,W] image whose content moves by +(dx, dy) pixels (bicubic)."""
    H, W = image.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    grid = torch.stack([(xs - dx + 0.5) / W * 2 - 1, (ys - dy + 0.5) / H * 2 - 1], -1)[None]
    return F.grid_sample(image, grid, mode="bicubic", align_corners=False, padding_mode="border").clamp(0, 1)


def main(args: Args) -> None:
    ext = load_extractor("xfeat")
    rng = np.random.default_rng(0)
    rows = []
    for path in args.images:
        img = read_image(path)
        im = torch.from_numpy(img).permute(2, 0, 1).float()[None] / 255
        s = args.long_edge / max(im.shape[-2:])
        H, W = (round(n * s / 32) * 32 for n in im.shape[-2:])
        im = F.interpolate(im, (H, W), mode="bicubic", antialias=True, align_corners=False).clamp(0, 1)
        fr = ext.dense(im, raw=True)[0]
        biases = []
        for dx, dy in rng.uniform(-4, 4, (args.shifts, 2)):
            q, r, _ = dense_matches(ext.dense(shifted(im, dx, dy), raw=True)[0], fr, torch.ones(H, W),
                                    DenseMatchConfig(use_lgcv=False), ext)
            err = q - r - torch.tensor([dx, dy], dtype=q.dtype)
            biases.append(err[err.norm(dim=1) < 3].mean(0).tolist())  # gross mismatches left out
        b = np.array(biases)
        rows.append({"image": str(path), "size": [W, H], "mean_bias_px": b.mean(0).tolist(),
                     "std_over_shifts_px": b.std(0).tolist()})
        print(f"{path.name}: bias {b.mean(0).round(3)} px, std over shifts {b.std(0).round(3)} px at {W}x{H}")
    args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main(tyro.cli(Args))
