"""`cambridge-data`: Cambridge Landmarks (PoseNet splits, VisualSFM reconstruction).

--data is one scene folder (e.g. KingsCollege) with `dataset_train.txt` / `dataset_test.txt` (three
header lines, then `seqN/frameXXXXX.png X Y Z W P Q R`: camera centre and the world-to-camera rotation
as a quaternion) and `reconstruction.nvm` (per-image focal length and radial distortion k1, and the
3D points that seed the Gaussians). The principal point is the image centre; images are undistorted
with the NVM's k1 (as COLMAP's SIMPLE_RADIAL with k = -k1, the usual conversion) for training and
queries alike. At load time the NVM points are reprojected into their measuring images with the
text-file poses, and a large error is reported, since it means a convention mismatch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Type

import numpy as np
from nerfstudio.utils.rich_utils import CONSOLE

from ..common.cameras import Distortion
from ..common.geometry import qvec_to_rotmat
from .base import DatasetError, Frame, SceneFrames, UlflocDataParser, UlflocDataParserConfig


def read_nvm(path: Path) -> Tuple[Dict[str, Tuple[float, float]], np.ndarray, np.ndarray, List[List[Tuple[str, float, float]]]]:
    """NVM_V3: {image stem: (focal, k1)}, points [M,3], colours [M,3] and per point its measurements
    (image stem, u, v) with (u, v) relative to the image centre."""
    if not path.is_file():
        raise DatasetError(f"{path}: reconstruction.nvm missing")
    lines = path.read_text().splitlines()
    i = 1
    while i < len(lines) and not lines[i].strip():
        i += 1
    try:
        n_cams = int(lines[i])
        cams, names = {}, []
        for k in range(n_cams):
            p = lines[i + 1 + k].split()
            stem = str(Path(p[0]).with_suffix(""))
            cams[stem] = (float(p[1]), float(p[9]))
            names.append(stem)
        i += 1 + n_cams
        while i < len(lines) and not lines[i].strip():
            i += 1
        n_pts = int(lines[i]) if i < len(lines) else 0
        xyz, rgb, meas = np.zeros((n_pts, 3)), np.zeros((n_pts, 3), np.uint8), []
        for k in range(n_pts):
            p = lines[i + 1 + k].split()
            xyz[k], rgb[k] = [float(v) for v in p[:3]], [int(v) for v in p[3:6]]
            m = int(p[6])
            meas.append([(names[int(p[7 + 4 * j])], float(p[9 + 4 * j]), float(p[10 + 4 * j])) for j in range(m)])
    except (ValueError, IndexError) as e:
        raise DatasetError(f"{path}:{i + 1}: malformed NVM ({e})") from e
    return cams, xyz, rgb, meas


def read_split(path: Path, cams: Dict[str, Tuple[float, float]], root: Path, mask_dir: Optional[Path],
               size: Tuple[int, int]) -> List[Frame]:
    if not path.is_file():
        raise DatasetError(f"{path}: split file missing")
    frames = []
    for i, line in enumerate(path.read_text().splitlines()[3:], start=4):
        if not line.strip() or line.startswith("#"):
            continue
        p = line.split()
        try:
            C, q = np.array([float(v) for v in p[1:4]]), np.array([float(v) for v in p[4:8]])
        except ValueError:
            C, q = np.zeros(0), np.zeros(0)
        if len(p) != 8 or not np.all(np.isfinite(np.concatenate([C, q]))) or np.linalg.norm(q) < 1e-8:
            raise DatasetError(f"{path}:{i}: expected 'seqN/frameXXXXX.png X Y Z W P Q R' (a non-zero quaternion)")
        stem = str(Path(p[0]).with_suffix(""))
        if stem not in cams:
            raise DatasetError(f"{path}:{i}: {p[0]} is not in reconstruction.nvm")
        f, k1 = cams[stem]
        R = qvec_to_rotmat(q)
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R, -R @ C
        K = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1.0]])
        mask = mask_dir / (stem + ".png") if mask_dir is not None else None
        frames.append(Frame(p[0], root / p[0], K, size[0], size[1], w2c, Distortion(np.array([-k1, 0, 0, 0])), mask))
    return frames


def reprojection_error(frames: List[Frame], xyz: np.ndarray, meas, max_points: int = 2000) -> float:
    """Median distance between NVM measurements and the points projected with the split poses (pixels,
    ignoring distortion)."""
    by_stem = {str(Path(f.name).with_suffix("")): f for f in frames}
    errs = []
    for k in range(min(len(xyz), max_points)):
        for stem, u, v in meas[k]:
            f = by_stem.get(stem)
            if f is None:
                continue
            c = f.w2c[:3, :3] @ xyz[k] + f.w2c[:3, 3]
            if c[2] > 0:
                errs.append(np.hypot(f.K[0, 0] * c[0] / c[2] - u, f.K[1, 1] * c[1] / c[2] - v))
    return float(np.median(errs)) if errs else float("nan")


@dataclass
class CambridgeDataParserConfig(UlflocDataParserConfig):
    """Cambridge Landmarks: --data is one scene folder (e.g. KingsCollege)."""

    _target: Type = field(default_factory=lambda: CambridgeDataParser)
    downscale_factor: int = 2
    """1920x1080 frames are trained at 960x540 by default."""
    mask_dir: Optional[Path] = None
    """Optional masks (`<seqN/frameXXXXX>.png`, non-zero = keep: no sky, no moving objects) used by the
    training loss, landmark building and queries."""
    image_size: Tuple[int, int] = (1920, 1080)
    """Width and height of every frame (the dataset's are all 1920x1080)."""
    max_reprojection_error: float = 10.0
    """Warn when NVM points reproject farther than this (pixels, median) with the split poses."""


class CambridgeDataParser(UlflocDataParser):
    config: CambridgeDataParserConfig

    def read_frames(self) -> SceneFrames:
        d = self.config.data
        cams, xyz, rgb, meas = read_nvm(d / "reconstruction.nvm")
        mask_dir = d / self.config.mask_dir if self.config.mask_dir is not None else None
        train = read_split(d / "dataset_train.txt", cams, d, mask_dir, self.config.image_size)
        test = read_split(d / "dataset_test.txt", cams, d, mask_dir, self.config.image_size)
        err = reprojection_error(train, xyz, meas)
        if not err <= self.config.max_reprojection_error:
            CONSOLE.print(f"[yellow]{d}: NVM points reproject {err:.1f} px (median) from their measurements with the "
                          "dataset_train.txt poses: check the pose convention")
        return SceneFrames(train, test, xyz, rgb)
