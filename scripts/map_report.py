"""Summary of a trained map as JSON: Gaussians, step, PSNR on the test and train splits.

    python scripts/map_report.py outputs/.../config.yml --out map.json
"""

from __future__ import annotations

import json
from pathlib import Path

import tyro
from tyro.conf import Positional

from ulfloc_ns.evaluation.render_metrics import split_psnr
from ulfloc_ns.loading import load_map


def main(config: Positional[Path], out: Path = Path("map.json")) -> None:
    m = load_map(config)
    report = {
        "config": str(config),
        "step": m.step,
        "gaussians": m.model.num_points,
        "psnr_test": split_psnr(m, "test"),
        "psnr_train": split_psnr(m, "train"),
    }
    out.write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    tyro.cli(main)
