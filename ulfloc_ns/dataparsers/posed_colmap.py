"""`posed-colmap-data`: any COLMAP model (text or binary) with known poses, an image folder and a query list.

Layouts it finds by itself (first match wins): the model in `sparse_gt/0`, `sparse/0`, `sfm_gt`,
`sparse` or `colmap/sparse/0` (what `ns-process-data images` writes); the query list in `list_test.txt`
or `splits/test_every8.txt`. Names in the list may be relative to the image folder or to the data root
(`images/0001.jpg`). Without a query list, every 8th image (by name, from the first) is a query, as
nerfstudio's own interval split does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Type

import numpy as np
import pycolmap
from nerfstudio.data.utils.dataparsers_utils import get_train_eval_split_interval
from nerfstudio.utils.rich_utils import CONSOLE

from ..common.cameras import opencv_distortion
from .base import DatasetError, Frame, SceneFrames, UlflocDataParser, UlflocDataParserConfig, check_rotation

MODEL_DIRS = ("sparse_gt/0", "sparse/0", "sfm_gt", "sparse", "colmap/sparse/0")
TEST_LISTS = ("list_test.txt", "splits/test_every8.txt")
EVAL_INTERVAL = 8


def check_quaternions(images_txt: Path) -> None:
    """pycolmap silently turns a zero quaternion into the identity; a text model is checked line by line
    (image lines alternate with their 2D-point lines)."""
    if not images_txt.is_file():
        return
    lines = [(i, ln) for i, ln in enumerate(images_txt.read_text().splitlines(), 1) if not ln.startswith("#")]
    for i, line in lines[::2]:
        parts = line.split()
        if len(parts) >= 10 and np.linalg.norm(np.array(parts[1:5], dtype=np.float64)) < 1e-8:
            raise DatasetError(f"{images_txt}:{i}: image {parts[9]!r} has a zero quaternion")


def read_name_list(path: Path) -> List[str]:
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def frames_from_reconstruction(rec: pycolmap.Reconstruction, image_dir: Path, where: str) -> Dict[str, Frame]:
    frames = {}
    for image in rec.images.values():
        cam = rec.cameras[image.camera_id]
        w2c = np.eye(4)
        # pycolmap >= 3.12 made cam_from_world a method.
        cfw = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        w2c[:3] = cfw.matrix()
        check_rotation(w2c[:3, :3], f"{where} (image {image.name})")
        frames[image.name] = Frame(
            name=image.name,
            image=image_dir / image.name,
            K=np.asarray(cam.calibration_matrix(), dtype=np.float64),
            width=int(cam.width),
            height=int(cam.height),
            w2c=w2c,
            dist=opencv_distortion(cam.model.name, np.asarray(cam.params), f"{where} (camera {image.camera_id})"),
        )
    return frames


def split_by_list(frames: Dict[str, Frame], names: List[str], image_dir_name: str, where: Path) -> SceneFrames:
    prefix = image_dir_name.rstrip("/") + "/"
    test = []
    for i, n in enumerate(names):
        key = n if n in frames else n[len(prefix):] if n.startswith(prefix) else n
        if key not in frames:
            raise DatasetError(f"{where}:{i + 1}: image {n!r} is not in the COLMAP model")
        test.append(frames[key])
    test_names = {f.name for f in test}
    train = [f for name, f in sorted(frames.items()) if name not in test_names]
    return SceneFrames(train=train, test=test)


@dataclass
class PosedColmapDataParserConfig(UlflocDataParserConfig):
    """Any posed COLMAP scene: a model, an image folder and a query list."""

    _target: Type = field(default_factory=lambda: PosedColmapDataParser)
    colmap_path: Optional[Path] = None
    """Model folder, relative to data (default: the first of sparse_gt/0, sparse/0, sfm_gt, sparse,
    colmap/sparse/0)."""
    images_path: Path = Path("images")
    """Image folder, relative to data."""
    test_list: Optional[Path] = None
    """Query list, relative to data (default: list_test.txt or splits/test_every8.txt; without either, every
    8th image by name)."""


class PosedColmapDataParser(UlflocDataParser):
    config: PosedColmapDataParserConfig

    def _find(self, given: Optional[Path], candidates, what: str, required: bool = True) -> Optional[Path]:
        paths = [given] if given is not None else [Path(c) for c in candidates]
        for p in paths:
            if (self.config.data / p).exists():
                return self.config.data / p
        if not required and given is None:
            return None
        raise DatasetError(f"{self.config.data}: no {what} (looked for {', '.join(map(str, paths))})")

    def read_frames(self) -> SceneFrames:
        model = self._find(self.config.colmap_path, MODEL_DIRS, "COLMAP model")
        test_list = self._find(self.config.test_list, TEST_LISTS, "query list", required=False)
        check_quaternions(model / "images.txt")
        try:
            rec = pycolmap.Reconstruction(model)
        except Exception as e:  # pycolmap raises plain RuntimeErrors with the C++ message
            raise DatasetError(f"{model}: cannot read the COLMAP model ({e})") from e
        frames = frames_from_reconstruction(rec, self.config.data / self.config.images_path, str(model))
        if test_list is None:
            names = sorted(frames)
            _, i_eval = get_train_eval_split_interval(names, EVAL_INTERVAL)
            CONSOLE.print(f"{self.config.data}: no query list ({', '.join(TEST_LISTS)}); every {EVAL_INTERVAL}th image "
                          f"by name is a query ({len(i_eval)} of {len(names)})")
            scene = split_by_list(frames, [names[i] for i in i_eval], str(self.config.images_path), model)
        else:
            scene = split_by_list(frames, read_name_list(test_list), str(self.config.images_path), test_list)
        if rec.num_points3D() > 0:
            pts = rec.points3D.values()
            scene.points_xyz = np.array([p.xyz for p in pts])
            scene.points_rgb = np.array([p.color for p in pts], dtype=np.uint8)
        return scene
