"""A query: one image to localize, its camera and (for a dataset split) its ground truth. Images are
read when a query runs (`load`), so a long list costs no memory and resuming reads nothing it skips."""

from __future__ import annotations

from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from .cameras import Distortion, undistort
from .errors import UserError
from .images import read_image

MIN_SIDE = 32
"""Smallest image side that can be localized (the extractors work on a 1/8 grid)."""


@dataclass
class Query:
    name: str
    path: Optional[Path]
    K: np.ndarray
    """[3,3] pinhole intrinsics of the image as stored (before undistortion)."""
    size: Tuple[int, int]
    """(W, H) that the intrinsics are for."""
    dist: Optional[Distortion] = None
    """The lens distortion, or None for a pinhole image."""
    gt_w2c: Optional[np.ndarray] = None
    index: int = 0
    """Position in the full query list (the order of the outputs)."""
    error: Optional[str] = None
    """A problem known before the image is read (a malformed intrinsics line, say)."""
    image: Optional[np.ndarray] = None
    """[H,W,3] uint8 RGB pixels given in memory (the Python API), instead of a file at `path`."""

    _ahead: Optional[Future] = field(default=None, repr=False, compare=False)

    @classmethod
    def invalid(cls, name: str, path: Optional[Path], error: str) -> "Query":
        """A query that fails with `error` before its image is read (it keeps its place in the outputs)."""
        return cls(name, path, np.eye(3), (0, 0), error=error)

    def read_ahead(self, executor: Executor) -> None:
        """Starts reading, decoding and undistorting in `executor`; the next `load` waits for it."""
        self._ahead = executor.submit(self._read)

    def load(self) -> Tuple[np.ndarray, np.ndarray]:
        """The undistorted image [H,W,3] uint8 RGB and its pinhole K [3,3]. An image read ahead is handed
        over and forgotten, so a long query list holds only the images in flight.

        Raises:
            UserError naming the file when it cannot be read, is smaller than the intrinsics say, or is
            too small to localize.
        """
        ahead, self._ahead = self._ahead, None
        return ahead.result() if ahead is not None else self._read()

    def _read(self) -> Tuple[np.ndarray, np.ndarray]:
        if self.error is not None:
            raise UserError(self.error)
        image = read_image(self.path) if self.image is None else self.image
        where = self.path if self.image is None else self.name
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise UserError(f"{where}: expected [H,W,3] uint8 RGB pixels, got {image.dtype} of shape {image.shape}")
        H, W = image.shape[:2]
        if (W, H) != tuple(self.size):
            # Phone photos: intrinsics of the picture as displayed, turned by its EXIF tag, not as stored.
            turned = " (images are read as stored, without their EXIF orientation)" if (H, W) == tuple(self.size) else ""
            raise UserError(f"{where}: the image is {W}x{H}, its intrinsics say {self.size[0]}x{self.size[1]}{turned}")
        if min(W, H) < MIN_SIDE:
            raise UserError(f"{where}: {W}x{H} is too small to localize (sides of at least {MIN_SIDE} px)")
        return undistort(image, self.K, self.dist)
