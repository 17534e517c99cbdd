"""Image files read as they are stored, the way nerfstudio reads training images (PIL, no EXIF rotation).

COLMAP's cameras, nerfstudio's training and the dataset's intrinsics all describe the pixels as stored. An
EXIF orientation tag (phone photos) must not turn them: OpenCV's `imread` does by default, and a landmark
set built on turned images puts every keypoint in the wrong place (cv2 turned a 60x40 tagged JPEG into
40x60 pixels while nerfstudio trained on 60x40).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from .errors import UserError


def _read(path: Path, mode: str) -> np.ndarray:
    try:
        with Image.open(path) as im:
            im.load()  # decodes everything: a truncated file raises here
            return np.array(im.convert(mode))
    except FileNotFoundError:
        raise UserError(f"{path}: no such image") from None
    except (OSError, ValueError, Image.DecompressionBombError) as e:
        raise UserError(f"{path}: cannot read the image ({e})") from None


def read_image(path: Path) -> np.ndarray:
    """[H,W,3] uint8 RGB pixels of an image file, as stored.

    Raises:
        UserError naming the file when it is missing, not an image, or truncated.
    """
    return _read(path, "RGB")


def read_mask(path: Path) -> np.ndarray:
    """[H,W] bool of a mask image file, as stored: True where it is not zero (nerfstudio's reading).

    Raises:
        UserError naming the file when it is missing, not an image, or truncated.
    """
    return _read(path, "L") > 0
