"""`sevenscenes-data` (Microsoft 7-Scenes) and `twelvescenes-data` (Stanford 12-Scenes).

Both ship RGB-D frames `frame-XXXXXX.{color.png|color.jpg, depth.png, pose.txt}` with camera-to-world
4x4 poses in metres. Two ground truths:
- `original`: those poses with the dataset's colour intrinsics (7-Scenes: fx = fy = 525, cx = 320,
  cy = 240; 12-Scenes: `info.txt`);
- `pgt`: the SfM pseudo ground truth of Brachmann et al. (ICCV 2021), either per-scene text files
  `<prefix>_train.txt` / `<prefix>_test.txt` (`rgb_file qw qx qy qz tx ty tz f`, world-to-camera, principal
  point at the image centre) or a COLMAP model folder `sfm_gt/` with `list_test.txt`.
`auto` (the default) takes the pseudo ground truth when its files are there. Seed points: the SfM
points of `sfm_gt/`, otherwise depth back-projected from every `seed_stride`-th training frame.
Image sizes come from the dataset's conventions, so parsing opens no image.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Literal, Optional, Tuple, Type

import cv2
import numpy as np
import pycolmap

from ..common.images import read_image
from ..common.poses import read_pose_lines
from .base import DatasetError, Frame, SceneFrames, UlflocDataParser, UlflocDataParserConfig, check_rotation
from .posed_colmap import frames_from_reconstruction, read_name_list, split_by_list

GroundTruth = Literal["auto", "pgt", "original"]


def read_pose_matrix(path: Path) -> np.ndarray:
    """A 4x4 camera-to-world text matrix -> [4,4] OpenCV world-to-camera."""
    try:
        M = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: cannot read a 4x4 pose ({e})") from e
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise DatasetError(f"{path}: expected a finite 4x4 camera-to-world matrix")
    # KinectFusion's rotations are orthonormal only to ~4e-4: keep the camera centre, take the nearest
    # rotation (the reprojection changes by < 0.01 px).
    check_rotation(M[:3, :3], str(path), atol=2e-3)
    U, _, Vt = np.linalg.svd(M[:3, :3])
    M[:3, :3] = U @ Vt
    return np.linalg.inv(M)


def read_pgt_file(path: Path, image_root: Path, width: int, height: int) -> List[Frame]:
    """Brachmann et al.'s pseudo-ground-truth file: `rgb_file qw qx qy qz tx ty tz f` per line."""
    frames = []
    for _, name, w2c, (f,) in read_pose_lines(path, extra=1, error=DatasetError):
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        frames.append(Frame(name, image_root / name, K, width, height, w2c))
    return frames


def depth_seed_points(frames: List[Frame], depth_path, depth_K: np.ndarray, stride: int, pixel_stride: int = 8,
                      max_depth: float = 10.0) -> Tuple[np.ndarray, np.ndarray]:
    """Back-projects subsampled depth maps (uint16 mm, 0 and 65535 invalid) of every `stride`-th frame.

    The depth camera is not registered to the colour camera; using the colour pose for it is the usual
    approximation, fine for seeding Gaussians that training then moves. Frames without a depth file are
    skipped before striding (a copy may carry only some depth maps).
    """
    pts, cols = [], []
    for f in [f for f in frames if Path(depth_path(f)).is_file()][::stride]:
        d = cv2.imread(str(depth_path(f)), cv2.IMREAD_UNCHANGED)
        if d is None:
            continue
        img = read_image(f.image)
        ys, xs = np.mgrid[0 : d.shape[0] : pixel_stride, 0 : d.shape[1] : pixel_stride]
        z = d[ys, xs].astype(np.float64) / 1000.0
        ok = (z > 0) & (z < max_depth)
        uv1 = np.stack([xs[ok] + 0.5, ys[ok] + 0.5, np.ones(ok.sum())], -1)
        cam = (uv1 @ np.linalg.inv(depth_K).T) * z[ok, None]
        c2w = np.linalg.inv(f.w2c)
        pts.append(cam @ c2w[:3, :3].T + c2w[:3, 3])
        cx = np.clip((xs[ok] * img.shape[1] / d.shape[1]).astype(int), 0, img.shape[1] - 1)
        cy = np.clip((ys[ok] * img.shape[0] / d.shape[0]).astype(int), 0, img.shape[0] - 1)
        cols.append(img[cy, cx])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return np.concatenate(pts), np.concatenate(cols).astype(np.uint8)


@dataclass
class RGBDScenesDataParserConfig(UlflocDataParserConfig):
    ground_truth: GroundTruth = "auto"
    """Poses to train and score with: original (the dataset's), pgt (SfM pseudo ground truth) or auto
    (pgt when its files are there)."""
    pgt_dir: Optional[Path] = None
    """Folder of the pseudo-ground-truth text files (default: the scene folder)."""
    pgt_prefix: Optional[str] = None
    """Their prefix, `<prefix>_train.txt` (default: the scene's folder name)."""
    sfm_gt_path: Optional[Path] = None
    """A pseudo-ground-truth COLMAP folder with list_test.txt (default: <data>/sfm_gt if present)."""
    seed_stride: int = 50
    """Back-project the depth of every n-th training frame for seed points."""


class RGBDScenesDataParser(UlflocDataParser):
    """What 7-Scenes and 12-Scenes share; subclasses say where frames are and what their camera is."""

    config: RGBDScenesDataParserConfig
    width: int
    height: int

    def original_split(self) -> Tuple[List[Path], List[Path]]:
        """Pose files of the train and test frames."""
        raise NotImplementedError

    def colour_K(self) -> np.ndarray:
        raise NotImplementedError

    def depth_K(self) -> np.ndarray:
        raise NotImplementedError

    def image_of(self, pose_file: Path) -> Path:
        raise NotImplementedError

    @property
    def image_root(self) -> Path:
        return self.config.data

    def name_of(self, image: Path) -> str:
        return str(image.relative_to(self.image_root))

    def depth_of(self, frame: Frame) -> Path:
        return Path(re.sub(r"\.color\.(png|jpg)$", ".depth.png", str(frame.image)))

    def _pgt_files(self) -> Optional[Tuple[Path, Path]]:
        d = self.config.pgt_dir or self.config.data
        prefix = self.config.pgt_prefix or self.config.data.name
        files = (d / f"{prefix}_train.txt", d / f"{prefix}_test.txt")
        return files if all(f.is_file() for f in files) else None

    def _sfm_gt(self) -> Optional[Path]:
        p = self.config.sfm_gt_path or self.config.data / "sfm_gt"
        return p if (p / "list_test.txt").is_file() else None

    def read_frames(self) -> SceneFrames:
        gt = self.config.ground_truth
        sfm, pgt = self._sfm_gt(), self._pgt_files()
        if gt == "pgt" and sfm is None and pgt is None:
            raise DatasetError(f"{self.config.data}: ground_truth=pgt but neither sfm_gt/list_test.txt nor "
                               f"{self.config.pgt_prefix or self.config.data.name}_{{train,test}}.txt is there")
        if gt != "original" and sfm is not None:
            rec = pycolmap.Reconstruction(sfm)
            frames = frames_from_reconstruction(rec, self.image_root, str(sfm))
            scene = split_by_list(frames, read_name_list(sfm / "list_test.txt"), "", sfm / "list_test.txt")
            if rec.num_points3D() > 0:
                scene.points_xyz = np.array([p.xyz for p in rec.points3D.values()])
                scene.points_rgb = np.array([p.color for p in rec.points3D.values()], dtype=np.uint8)
                return scene
        elif gt != "original" and pgt is not None:
            scene = SceneFrames(*(read_pgt_file(f, self.image_root, self.width, self.height) for f in pgt))
        else:
            K = self.colour_K()
            train, test = self.original_split()

            def frame(p: Path) -> Frame:
                img = self.image_of(p)
                return Frame(self.name_of(img), img, K, self.width, self.height, read_pose_matrix(p))

            scene = SceneFrames([frame(p) for p in train], [frame(p) for p in test])
        scene.points_xyz, scene.points_rgb = depth_seed_points(
            scene.train[:: self.config.train_stride], self.depth_of, self.depth_K(), self.config.seed_stride
        )
        return scene


@dataclass
class SevenScenesDataParserConfig(RGBDScenesDataParserConfig):
    """Microsoft 7-Scenes: --data is one scene folder (e.g. 7scenes/chess) with its seq-XX folders."""

    _target: Type = field(default_factory=lambda: SevenScenesDataParser)
    test_list: Optional[Path] = None
    """Query list of `seq-XX/frame-XXXXXX.color.*` names, relative to data, for the original poses when
    the scene has no TrainSplit.txt / TestSplit.txt (default: splits/test.txt or list_test.txt); every
    other frame of the scene's sequences is a mapping frame."""


class SevenScenesDataParser(RGBDScenesDataParser):
    config: SevenScenesDataParserConfig
    width, height = 640, 480

    def original_split(self):
        if not (self.config.data / "TrainSplit.txt").is_file() and not (self.config.data / "TestSplit.txt").is_file():
            return self._split_by_list()
        out = []
        for split in ("TrainSplit.txt", "TestSplit.txt"):
            path = self.config.data / split
            if not path.is_file():
                raise DatasetError(f"{path}: split file missing")
            files = []
            for i, line in enumerate(path.read_text().splitlines()):
                if not line.strip():
                    continue
                m = re.fullmatch(r"\s*sequence(\d+)\s*", line)
                if not m:
                    raise DatasetError(f"{path}:{i + 1}: expected a line like 'sequence1'")
                seq = self.config.data / f"seq-{int(m.group(1)):02d}"
                if not seq.is_dir():
                    raise DatasetError(f"{path}:{i + 1}: {seq} does not exist")
                files += sorted(seq.glob("frame-*.pose.txt"))
            out.append(files)
        return out[0], out[1]

    def colour_K(self):
        return np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])

    def depth_K(self):
        return np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])

    def _split_by_list(self) -> Tuple[List[Path], List[Path]]:
        """Sequence folders without split files: the frames named in a query list are the test split."""
        lists = [self.config.test_list] if self.config.test_list else [Path("splits/test.txt"), Path("list_test.txt")]
        path = next((self.config.data / p for p in lists if (self.config.data / p).is_file()), None)
        if path is None:
            raise DatasetError(f"{self.config.data}: no TrainSplit.txt / TestSplit.txt and no query list "
                               f"(looked for {', '.join(map(str, lists))}; or pass --test-list)")
        files = sorted(self.config.data.glob("seq-*/frame-*.pose.txt"))
        if not files:
            raise DatasetError(f"{self.config.data}: no seq-XX/frame-XXXXXX.pose.txt files")
        by_name = {re.sub(r"\.pose\.txt$", "", str(f.relative_to(self.config.data))): f for f in files}
        test = []
        for i, name in enumerate(read_name_list(path)):
            key = re.sub(r"\.color\.(png|jpg)$", "", name)
            if key not in by_name:
                raise DatasetError(f"{path}:{i + 1}: {name!r} has no pose file in {self.config.data}")
            test.append(by_name.pop(key))
        return sorted(by_name.values()), test

    def image_of(self, pose_file: Path) -> Path:
        """The frame's colour image: the release's .color.png, or .color.jpg where a copy re-encoded it."""
        png = pose_file.with_name(pose_file.name.replace(".pose.txt", ".color.png"))
        jpg = png.with_name(png.name.replace(".color.png", ".color.jpg"))
        return jpg if not png.is_file() and jpg.is_file() else png


def read_info(path: Path) -> Dict[str, str]:
    """12-Scenes `info.txt`: `key = value` lines."""
    if not path.is_file():
        raise DatasetError(f"{path}: info.txt missing")
    out = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            out[k.strip()] = v.strip()
    return out


@dataclass
class TwelveScenesDataParserConfig(RGBDScenesDataParserConfig):
    """Stanford 12-Scenes: --data is one room folder (e.g. 12scenes/apt1/kitchen); the test split is the
    first sequence (from split.txt, else `num_test_frames`)."""

    _target: Type = field(default_factory=lambda: TwelveScenesDataParser)
    num_test_frames: Optional[int] = None
    """Queries = the first this many frames (the first sequence), when the room has no split.txt."""


class TwelveScenesDataParser(RGBDScenesDataParser):
    config: TwelveScenesDataParserConfig

    def __init__(self, config):
        super().__init__(config)
        info_path = config.data / "info.txt"
        self.info = read_info(info_path)
        try:
            self.width, self.height = int(self.info["m_colorWidth"]), int(self.info["m_colorHeight"])
        except (KeyError, ValueError):
            raise DatasetError(f"{info_path}: m_colorWidth / m_colorHeight missing") from None

    def _intrinsics(self, key: str) -> np.ndarray:
        try:
            v = np.array([float(x) for x in self.info[key].split()]).reshape(4, 4)
        except (KeyError, ValueError):
            raise DatasetError(f"{self.config.data / 'info.txt'}: {key} is not 16 numbers") from None
        return v[:3, :3]

    def colour_K(self):
        return self._intrinsics("m_calibrationColorIntrinsic")

    def depth_K(self):
        return self._intrinsics("m_calibrationDepthIntrinsic")

    def image_of(self, pose_file: Path) -> Path:
        return pose_file.with_name(pose_file.name.replace(".pose.txt", ".color.jpg"))

    @property
    def image_root(self) -> Path:
        return self.config.data / "data"

    def original_split(self):
        files = sorted((self.config.data / "data").glob("frame-*.pose.txt"))
        if not files:
            raise DatasetError(f"{self.config.data / 'data'}: no frame-*.pose.txt")
        split = self.config.data / "split.txt"
        n = self.config.num_test_frames
        if n is None and split.is_file():
            m = re.search(r"frames=(\d+)", split.read_text())
            n = int(m.group(1)) if m else None
        if n is None:
            raise DatasetError(f"{split}: missing; pass --num-test-frames (the length of the first sequence)")
        # Some 12-Scenes frames have no valid pose (inf); they are left out of both splits.
        valid = [f for f in files if np.all(np.isfinite(np.loadtxt(f)))]
        first = set(files[:n])
        return [f for f in valid if f not in first], [f for f in valid if f in first]
