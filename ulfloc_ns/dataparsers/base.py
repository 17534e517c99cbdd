"""What every ulfloc dataparser shares: frames in the dataset's own frame, undistortion, normalisation.

A dataset reader returns `Frame`s (OpenCV world-to-camera poses and pixel intrinsics in the dataset's
own frame and units) for the train and test splits, plus optional seed points. This base then
1. undistorts (and downscales) images once with OpenCV into a cache, giving pinhole intrinsics that
   training, landmarks and queries all use;
2. fits nerfstudio's orientation, centring and scale on the *training* poses only, and records that
   exact transform, so `transform_poses_to_original_space` gives back the dataset's poses;
3. builds nerfstudio `Cameras` (OpenGL camera-to-world in the normalised frame).
"""

from __future__ import annotations

import hashlib
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import List, Literal, Optional, Tuple, Type

import cv2
import numpy as np
import torch
from nerfstudio.cameras import camera_utils
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataParserConfig, DataparserOutputs
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.utils.rich_utils import CONSOLE
from PIL import Image

from ..common.cameras import Distortion, has_distortion, undistort, undistorted_intrinsics
from ..common.errors import UserError
from ..common.images import DEEP_GREY, read_image
from .triangulate import IMAGE_THREADS, triangulate_pairs


class DatasetError(UserError):
    """Bad input data; the message names the file (and line) and the problem."""


@dataclass
class Frame:
    """One posed image in the dataset's own frame. w2c: [4,4] OpenCV world-to-camera. K: [3,3]."""

    name: str
    image: Path
    K: np.ndarray
    width: int
    height: int
    w2c: np.ndarray
    dist: Optional[Distortion] = None
    """The lens distortion, None for a pinhole camera."""
    mask: Optional[Path] = None


@dataclass
class SceneFrames:
    train: List[Frame]
    test: List[Frame]
    points_xyz: Optional[np.ndarray] = None  # [M,3] dataset frame
    points_rgb: Optional[np.ndarray] = None  # [M,3] uint8


def check_rotation(R: np.ndarray, where: str, atol: float = 1e-4) -> None:
    if not (np.allclose(R @ R.T, np.eye(3), atol=atol) and np.linalg.det(R) > 0):
        raise DatasetError(f"{where}: the pose's rotation is not a rotation matrix")


def atomic_write_image(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{threading.get_ident()}-{path.name}")
    if not cv2.imwrite(str(tmp), image):
        raise DatasetError(f"{path}: could not write the cached image")
    os.replace(tmp, path)


def check_image(path: Path, width: int, height: int) -> str:
    """The image file exists, is an image (its header decodes) and has the camera's size; its PIL mode."""
    try:
        with Image.open(path) as im:
            size, mode = im.size, im.mode
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such image") from None
    except (OSError, ValueError, Image.DecompressionBombError) as e:
        raise DatasetError(f"{path}: cannot read the image ({e})") from None
    if size != (width, height):
        raise DatasetError(f"{path}: image is {size[0]}x{size[1]}, the intrinsics say {width}x{height}")
    return mode


@dataclass
class UlflocDataParserConfig(DataParserConfig):
    """Options every ulfloc dataparser has."""

    _target: Type = field(default_factory=lambda: UlflocDataParser)
    data: Path = Path()
    downscale_factor: int = 1
    """Integer image downscale, applied once into the cache (set explicitly: nerfstudio would prompt)."""
    train_stride: int = 1
    """Use every n-th training image (7-Scenes has 26,000)."""
    scale_factor: float = 1.0
    """Extra scale of nerfstudio's normalised frame (undone on every pose and point that leaves the system)."""
    orientation_method: Literal["pca", "up", "vertical", "none"] = "up"
    """nerfstudio's orientation of the normalised frame, fitted on the training poses."""
    center_method: Literal["poses", "focus", "none"] = "poses"
    """nerfstudio's centring of the normalised frame, fitted on the training poses."""
    auto_scale_poses: bool = True
    """Scale the training camera centres into [-1, 1] (splatfacto's densification thresholds assume it)."""
    cache_dir: Optional[Path] = None
    """Where undistorted/downscaled images go (default ~/.cache/ulfloc_ns/<hash of the data path>)."""
    triangulate_seeds: bool = True
    """Without SfM points or depth, triangulate SIFT matches of neighbouring training views with the
    known poses (cached); otherwise the 3DGS starts from random points."""


class UlflocDataParser(DataParser):
    """Base: subclasses implement `read_frames`."""

    config: UlflocDataParserConfig

    def read_frames(self) -> SceneFrames:
        raise NotImplementedError

    @cached_property
    def frames(self) -> SceneFrames:
        if not self.config.data.exists():
            raise DatasetError(f"{self.config.data}: the data folder does not exist")
        frames = self.read_frames()
        frames.train = frames.train[:: self.config.train_stride]
        if not frames.train:
            raise DatasetError(f"{self.config.data}: no training images")
        return frames

    @property
    def cache_root(self) -> Path:
        if self.config.cache_dir is not None:
            return self.config.cache_dir
        key = hashlib.sha1(str(self.config.data.resolve()).encode()).hexdigest()[:12]
        return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ulfloc_ns" / key

    def prepare(self, frame: Frame) -> Tuple[Path, Optional[Path], np.ndarray, int, int]:
        """The image (and mask) files the model sees, cached when undistorted, downscaled or 16-bit grey
        (nerfstudio would train on its low byte), and K, W, H."""
        d = self.config.downscale_factor
        K, w, h = undistorted_intrinsics(frame.K, frame.dist, frame.width, frame.height, d)
        plain = not has_distortion(frame.dist) and d == 1
        if plain and check_image(frame.image, frame.width, frame.height) not in DEEP_GREY:
            return frame.image, frame.mask, K, w, h
        lens = [] if frame.dist is None else [*frame.dist.coeffs, float(frame.dist.fisheye)]
        sig = hashlib.sha1(np.concatenate([frame.K.ravel(), lens, [d]]).tobytes())
        folder = self.cache_root / f"d{d}-{sig.hexdigest()[:8]}"
        out = [folder / (frame.name + ".png"), None if frame.mask is None else folder / (frame.name + ".mask.png")]
        for src, dst, nearest in ((frame.image, out[0], False), (frame.mask, out[1], True)):
            if src is None or (dst.exists() and dst.stat().st_mtime_ns >= src.stat().st_mtime_ns):
                continue  # cached, and not older than its source
            check_image(src, frame.width, frame.height)
            img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise DatasetError(f"{src}: cannot read the image")
            if img.dtype == np.uint16 and not nearest:
                img = (img >> 8).astype(np.uint8)  # the high byte, as `read_image` (a mask keeps its values)
            atomic_write_image(dst, undistort(img, frame.K, frame.dist, d, nearest)[0])
        return out[0], out[1], K, w, h

    def prepare_all(self, frames: List[Frame]) -> List[Tuple[Path, Optional[Path], np.ndarray, int, int]]:
        """`prepare` for each frame, in threads (OpenCV's decoding, remapping and encoding release the GIL)."""
        with ThreadPoolExecutor(IMAGE_THREADS) as pool:
            return list(pool.map(self.prepare, frames))

    @cached_property
    def seed_points(self) -> Tuple[np.ndarray, np.ndarray]:
        """The dataset's points, else triangulated ones (cached in the cache folder), else none."""
        if self.frames.points_xyz is not None and len(self.frames.points_xyz) > 0:
            return self.frames.points_xyz, self.frames.points_rgb
        if not self.config.triangulate_seeds:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        # Keyed by what the seeds are made of: another split, pose or image must not reuse them (seeds
        # triangulated from what are now query images would leak those views into the map), and by how
        # they are made ("v2": images read as stored; v1 turned EXIF-tagged ones and made garbage seeds).
        sig = hashlib.sha1(b"v2")
        for f in self.frames.train:
            st = f.image.stat()
            sig.update(f"{f.name} {st.st_size} {st.st_mtime_ns}".encode())
            sig.update(np.ascontiguousarray(np.concatenate([f.w2c.ravel(), f.K.ravel()]), np.float64).tobytes())
        cache = self.cache_root / f"seeds-d{self.config.downscale_factor}-{sig.hexdigest()[:12]}.npz"
        if cache.is_file():
            z = np.load(cache)
            return z["xyz"], z["rgb"]
        prepared = self.prepare_all(self.frames.train)
        with ThreadPoolExecutor(IMAGE_THREADS) as pool:
            images = list(pool.map(read_image, [p[0] for p in prepared]))
        xyz, rgb = triangulate_pairs(images, [p[2] for p in prepared], [f.w2c for f in self.frames.train])
        CONSOLE.print(f"{self.config.data}: {len(xyz)} seed points triangulated from the training views")
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_name(f".tmp-{os.getpid()}-{cache.name}")
        np.savez(tmp, xyz=xyz, rgb=rgb)
        os.replace(tmp, cache)
        return xyz, rgb

    @cached_property
    def normalisation(self) -> Tuple[torch.Tensor, float]:
        """(transform [3,4], scale) fitted on the training poses only."""
        c2w = torch.from_numpy(np.stack([opencv_to_opengl_c2w(f.w2c) for f in self.frames.train])).float()
        _, transform = camera_utils.auto_orient_and_center_poses(
            c2w, method=self.config.orientation_method, center_method=self.config.center_method
        )
        oriented = transform @ c2w
        scale = 1.0
        if self.config.auto_scale_poses:
            scale = float(1.0 / torch.max(torch.abs(oriented[:, :3, 3])).clamp_min(1e-12))
        return transform, scale * self.config.scale_factor

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        frames = self.frames.train if split == "train" else self.frames.test
        if not frames:
            raise DatasetError(f"{self.config.data}: the {split} split is empty")
        transform, scale = self.normalisation
        prepared = self.prepare_all(frames)
        c2w = torch.from_numpy(np.stack([opencv_to_opengl_c2w(f.w2c) for f in frames])).float()
        c2w = transform @ c2w
        c2w[:, :3, 3] *= scale
        Ks = np.stack([p[2] for p in prepared])
        cameras = Cameras(
            camera_to_worlds=c2w,
            fx=torch.tensor(Ks[:, 0, 0], dtype=torch.float32)[:, None],
            fy=torch.tensor(Ks[:, 1, 1], dtype=torch.float32)[:, None],
            cx=torch.tensor(Ks[:, 0, 2], dtype=torch.float32)[:, None],
            cy=torch.tensor(Ks[:, 1, 2], dtype=torch.float32)[:, None],
            width=torch.tensor([p[3] for p in prepared])[:, None],
            height=torch.tensor([p[4] for p in prepared])[:, None],
            camera_type=CameraType.PERSPECTIVE,
        )
        metadata = {"names": [f.name for f in frames]}
        pts, rgb = self.seed_points
        if len(pts) > 0:
            p = torch.from_numpy(pts).float()
            metadata["points3D_xyz"] = scale * (p @ transform[:, :3].T + transform[:, 3])
            metadata["points3D_rgb"] = torch.from_numpy(rgb).to(torch.uint8)
        elif split == "train":
            CONSOLE.print(f"[yellow]{self.config.data}: no seed points; the 3DGS starts from random points")
        masks = [p[1] for p in prepared]
        return DataparserOutputs(
            image_filenames=[p[0] for p in prepared],
            cameras=cameras,
            scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])),
            mask_filenames=masks if all(m is not None for m in masks) else None,
            dataparser_scale=scale,
            dataparser_transform=transform,
            metadata=metadata,
        )


def opencv_to_opengl_c2w(w2c: np.ndarray) -> np.ndarray:
    """[4,4] OpenCV world-to-camera -> [4,4] OpenGL camera-to-world."""
    c2w = np.linalg.inv(w2c)
    c2w[:3, 1:3] *= -1
    return c2w
