"""Image files read as they are stored, the way nerfstudio reads training images (PIL, no EXIF rotation).

COLMAP's cameras, nerfstudio's training and the dataset's intrinsics all describe the pixels as stored. An
EXIF orientation tag (phone photos) must not turn them: OpenCV's `imread` does by default, and a landmark
set built on turned images puts every keypoint in the wrong place (cv2 turned a 60x40 tagged JPEG into
40x60 pixels while nerfstudio trained on 60x40). 16-bit grey images are read as their high byte.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch
from PIL import Image

from .device import to_device
from .errors import UserError


DEEP_GREY = ("I;16", "I;16B", "I;16L", "I;16N", "I")
"""PIL's modes of 16-bit grey images (mono cameras): its `convert` clips every value over 255 to white, and
nerfstudio's `np.array(image, dtype="uint8")` keeps the low byte; they are read as their high byte, as
OpenCV reads them and as PIL reads 16-bit colour images."""


def eight_bit_grey(im: Image.Image) -> Image.Image:
    """An image of a `DEEP_GREY` mode as 8-bit grey (its high byte); other images as they are."""
    if im.mode not in DEEP_GREY:
        return im
    return Image.fromarray((np.asarray(im, dtype=np.int64) >> 8).clip(0, 255).astype(np.uint8))


def _read(path: Path, pixels: Callable[[Image.Image], np.ndarray]) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()  # decodes everything: a truncated file raises here
            return pixels(im)
    except FileNotFoundError:
        raise UserError(f"{path}: no such image") from None
    except (OSError, ValueError, Image.DecompressionBombError) as e:
        raise UserError(f"{path}: cannot read the image ({e})") from None


def read_image(path: Path) -> np.ndarray:
    """[H,W,3] uint8 RGB pixels of an image file, as stored.

    Raises:
        UserError naming the file when it is missing, not an image, or truncated.
    """
    return _read(path, lambda im: np.array(eight_bit_grey(im).convert("RGB")))


def read_mask(path: Path) -> np.ndarray:
    """[H,W] bool of a mask image file, as stored: True where it is not zero (nerfstudio's reading).

    Raises:
        UserError naming the file when it is missing, not an image, or truncated.
    """
    return _read(path, lambda im: np.array(im.convert("L")) > 0)  # L clips 16-bit values: nonzero stays nonzero


def image_tensor(image: np.ndarray, device: str | torch.device) -> torch.Tensor:
    """[3,H,W] float in [0,1] on `device`, of an [H,W,3] uint8 image (as `read_image` gives)."""
    return to_device(torch.from_numpy(image), device).permute(2, 0, 1).float() / 255.0
