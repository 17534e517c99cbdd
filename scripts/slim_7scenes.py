"""Copy a 7-Scenes scene for carrying to the GPU machine: every colour image, pose and split file, but
the depth maps (the bulk of the files, used only for seed points) of every n-th frame only.

    python scripts/slim_7scenes.py ../shared/data/7scenes/redkitchen .data/redkitchen --depth-every 25

Train on the copy with `sevenscenes-data --seed-stride 1` (every carried depth map seeds points).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import tyro
from tyro.conf import Positional


def main(src: Positional[Path], dst: Positional[Path], depth_every: int = 25) -> None:
    depths = sorted(src.rglob("*.depth.png"))
    all_depths, keep = set(depths), set(depths[::depth_every])
    for f in sorted(src.rglob("*")):
        if f.is_dir() or (f in all_depths and f not in keep):
            continue
        out = dst / f.relative_to(src)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(f, out)


if __name__ == "__main__":
    tyro.cli(main)
