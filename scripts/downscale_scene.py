"""Copy a posed COLMAP scene at a lower resolution (for carrying real scenes to the GPU machine).

    python scripts/downscale_scene.py ../shared/data/fox .data/fox2 --factor 2

Images are resized with INTER_AREA; the model's focal lengths and principal points scale with the
image (pixel centres at +0.5, so cx' = cx * s); distortion coefficients are unchanged. The split files
and the model go along; nothing is written into the source.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import pycolmap
import tyro
from tyro.conf import Positional

from ulfloc_ns.dataparsers.posed_colmap import MODEL_DIRS


def main(src: Positional[Path], dst: Positional[Path], factor: int = 2, images: str = "images") -> None:
    model_dir = next(d for d in MODEL_DIRS if (src / d).exists())
    rec = pycolmap.Reconstruction(src / model_dir)
    for cam in rec.cameras.values():
        w, h = cam.width // factor, cam.height // factor
        cam.rescale(w, h)
    (dst / model_dir).mkdir(parents=True, exist_ok=True)
    rec.write_text(dst / model_dir)
    for image in rec.images.values():
        img = cv2.imread(str(src / images / image.name), cv2.IMREAD_UNCHANGED)
        cam = rec.cameras[image.camera_id]
        out = dst / images / image.name
        out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
    for extra in ("splits", "list_test.txt"):
        if (src / extra).is_dir():
            shutil.copytree(src / extra, dst / extra, dirs_exist_ok=True)
        elif (src / extra).is_file():
            shutil.copy(src / extra, dst / extra)


if __name__ == "__main__":
    tyro.cli(main)
