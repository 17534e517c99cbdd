"""`posed-colmap-data`: any COLMAP model (text or binary) with known poses, an image folder and a query list.

Layouts it finds by itself (first match wins): the model in `sparse_gt/0`, `sparse/0`, `sfm_gt` or
`sparse`; the query list in `list_test.txt` or `splits/test_every8.txt`. Names in the list may be
relative to the image folder or to the data root (`images/0001.jpg`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Type

import numpy as np
import pycolmap

from .base import DatasetError, Frame, SceneFrames, UlflocDataParser, UlflocDataParserConfig, check_rotation

MODEL_DIRS = ("sparse_gt/0", "sparse/0", "sfm_gt", "sparse")
TEST_LISTS = ("list_test.txt", "splits/test_every8.txt")


def opencv_distortion(model: str, params: np.ndarray, where: str) -> Optional[np.ndarray]:
    """COLMAP camera model parameters -> OpenCV distortion coefficients (None for pinhole models)."""
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return None
    if model == "SIMPLE_RADIAL":
        return np.array([params[3], 0, 0, 0], dtype=np.float64)
    if model == "RADIAL":
        return np.array([params[3], params[4], 0, 0], dtype=np.float64)
    if model == "OPENCV":
        return np.asarray(params[4:8], dtype=np.float64)
    if model == "FULL_OPENCV":
        k1, k2, p1, p2, k3, k4, k5, k6 = params[4:12]
        return np.array([k1, k2, p1, p2, k3, k4, k5, k6], dtype=np.float64)
    raise DatasetError(f"{where}: camera model {model} is not supported (use a pinhole or OpenCV-type model)")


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
    """Model folder, relative to data (default: the first of sparse_gt/0, sparse/0, sfm_gt, sparse)."""
    images_path: Path = Path("images")
    """Image folder, relative to data."""
    test_list: Optional[Path] = None
    """Query list, relative to data (default: list_test.txt or splits/test_every8.txt)."""


class PosedColmapDataParser(UlflocDataParser):
    config: PosedColmapDataParserConfig

    def _find(self, given: Optional[Path], candidates, what: str) -> Path:
        paths = [given] if given is not None else [Path(c) for c in candidates]
        for p in paths:
            if (self.config.data / p).exists():
                return self.config.data / p
        raise DatasetError(f"{self.config.data}: no {what} (looked for {', '.join(map(str, paths))})")

    def read_frames(self) -> SceneFrames:
        model = self._find(self.config.colmap_path, MODEL_DIRS, "COLMAP model")
        test_list = self._find(self.config.test_list, TEST_LISTS, "query list")
        try:
            rec = pycolmap.Reconstruction(model)
        except Exception as e:  # pycolmap raises plain RuntimeErrors with the C++ message
            raise DatasetError(f"{model}: cannot read the COLMAP model ({e})") from e
        frames = frames_from_reconstruction(rec, self.config.data / self.config.images_path, str(model))
        scene = split_by_list(frames, read_name_list(test_list), str(self.config.images_path), test_list)
        if rec.num_points3D() > 0:
            pts = rec.points3D.values()
            scene.points_xyz = np.array([p.xyz for p in pts])
            scene.points_rgb = np.array([p.color for p in pts], dtype=np.uint8)
        return scene
