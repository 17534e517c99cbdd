"""Image files are read as stored: an EXIF orientation tag does not turn the pixels (nerfstudio and COLMAP
ignore it too, so the cameras describe the stored pixels); 16-bit grey images as their high byte."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from ulfloc_ns.common.errors import UserError
from ulfloc_ns.common.images import read_image, read_mask
from ulfloc_ns.common.queries import Query


def tagged_jpeg(path: Path, pixels: np.ndarray, orientation: int) -> Path:
    exif = Image.Exif()
    exif[0x0112] = orientation  # 6: the viewer turns the stored pixels 90 degrees clockwise
    Image.fromarray(pixels).save(path, quality=95, exif=exif.tobytes())
    return path


def test_exif_orientation_is_ignored(tmp_path):
    pixels = np.zeros((40, 60, 3), np.uint8)
    pixels[:10, :20] = (255, 0, 0)
    plain = tmp_path / "plain.jpg"
    Image.fromarray(pixels).save(plain, quality=95)
    tagged = tagged_jpeg(tmp_path / "tagged.jpg", pixels, 6)
    assert cv2.imread(str(tagged)).shape == (60, 40, 3)  # what OpenCV's default reading would give
    image = read_image(tagged)
    assert image.shape == (40, 60, 3) and np.array_equal(image, read_image(plain))
    assert image[5, 5, 0] > 200 and image[5, 5, 2] < 50  # RGB order, the red corner top left
    mask = read_mask(tagged)
    assert mask.shape == (40, 60) and mask[5, 5] and not mask[30, 50]


def test_unreadable_image_names_the_file(tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    for read in (read_image, read_mask):
        with pytest.raises(UserError, match="bad.jpg: cannot read the image"):
            read(bad)
        with pytest.raises(UserError, match="missing.png: no such image"):
            read(tmp_path / "missing.png")


def test_intrinsics_of_the_turned_photo_are_explained(tmp_path):
    """A phone photo stored 60x40 and displayed 40x60: intrinsics for the displayed picture are refused
    with the reason."""
    tagged = tagged_jpeg(tmp_path / "phone.jpg", np.full((40, 60, 3), 128, np.uint8), 6)
    K = np.array([[50.0, 0, 20], [0, 50, 30], [0, 0, 1]])
    with pytest.raises(UserError, match=r"phone.jpg: the image is 60x40, its intrinsics say 40x60 \(images are read "
                                        r"as stored, without their EXIF orientation\)"):
        Query("phone.jpg", tagged, K, (40, 60)).load()
    image, _ = Query("phone.jpg", tagged, K[[1, 0, 2]][:, [1, 0, 2]], (60, 40)).load()
    assert image.shape == (40, 60, 3)


def test_sixteen_bit_grey_is_read_as_its_high_byte(tmp_path):
    """A mono camera's 16-bit PNG: PIL's conversion would clip it to white, nerfstudio's keep the low byte."""
    grey = (np.arange(40 * 60).reshape(40, 60) * 27).astype(np.uint16)
    path = tmp_path / "mono16.png"
    assert cv2.imwrite(str(path), grey)
    assert Image.open(path).mode.startswith("I")
    image = read_image(path)
    assert image.dtype == np.uint8 and image.shape == (40, 60, 3)
    assert np.array_equal(image[..., 0], grey >> 8) and np.array_equal(image[..., 0], image[..., 2])
    assert np.array_equal(image, cv2.imread(str(path))[..., ::-1])  # as OpenCV reads it
    assert read_mask(path).sum() == grey.size - 1  # a mask: every value but 0 is True, those under 256 too
