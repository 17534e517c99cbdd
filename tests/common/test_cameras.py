"""Lens models: COLMAP's distorted and fisheye cameras undistorted to the pinhole image the core works on."""

import numpy as np
import pytest

from ulfloc_ns.common.cameras import Distortion, _rectify_maps, parse_intrinsics_line, undistort
from ulfloc_ns.common.errors import UserError

from ..lenses import pixel_centres, resample, through_lens

LENSES = {  # (COLMAP model, params after fx/f..cy) for a 160x120 image whose view lies inside the scene's
    "OPENCV": [150.0, 150.0, 81.0, 59.5, -0.1, 0.01, 0.001, -0.001],
    "OPENCV_FISHEYE": [160.0, 160.0, 79.0, 60.5, 0.05, 0.01, 0.0, 0.0],
    "RADIAL_FISHEYE": [165.0, 80.5, 60.0, 0.02, 0.01],
}


@pytest.mark.parametrize("model", LENSES)
def test_undistorted_images_show_the_scene_where_their_pinhole_says(model, synthetic_scene):
    """A view of the synthetic scene seen through the lens, undistorted, is the scene's pinhole view
    resampled at the undistorted K: pixel for pixel, and with every pixel seeing the image. A second image
    of the camera takes its undistortion maps from the cache and comes out the same."""
    ref, K_ref = synthetic_scene.images[0], synthetic_scene.K.double().numpy()
    W, H = synthetic_scene.width, synthetic_scene.height
    _, K, dist, _, _ = parse_intrinsics_line(f"q.png {model} {W} {H} {' '.join(map(str, LENSES[model]))}", "test")
    assert dist.fisheye == model.endswith("FISHEYE")
    lensed = through_lens(ref, K_ref, K, dist)
    image, K_out = undistort(lensed, K, dist)
    hits = _rectify_maps.cache_info().hits
    again, K_again = undistort(lensed, K, dist)
    assert _rectify_maps.cache_info().hits == hits + 1 and np.array_equal(again, image) and np.array_equal(K_again, K_out)
    rays = (pixel_centres(W, H) - K_out[:2, 2]) / np.diag(K_out)[:2]
    expected = resample(ref, K_ref, rays, W, H)
    err = np.abs(image.astype(float) - expected).mean()
    half_pixel_off = np.abs(image.astype(float) - resample(ref, K_ref, rays + 0.5 / K_out[0, 0], W, H)).mean()
    assert err < 1.5 and err < 0.3 * half_pixel_off, (err, half_pixel_off)  # seen: 0.83-0.88 against 5.8-6.2
    assert (image.reshape(-1, 3).max(axis=1) > 0).all()  # no black from outside the lens's image


def test_a_lens_of_180_degrees_keeps_half_its_focal_length_at_the_centre():
    """OpenCV's balance-0 camera of a fisheye that sees 180 degrees or more puts the principal point far
    outside the image; ours keeps the fisheye's and at least half its focal length, all pixels seeing it."""
    K = np.array([[286.0, 0, 424.0], [0, 286.0, 400.0], [0, 0, 1]])  # a T265-like 848x800 lens, ~163 degrees
    dist = Distortion(np.array([-0.0067, 0.041, -0.038, 0.0062]), fisheye=True)
    image, K_out = undistort(np.full((800, 848, 3), 200, np.uint8), K, dist)
    assert np.allclose(K_out[:2, 2], K[:2, 2]) and np.isclose(K_out[0, 0], 143.0, rtol=0.01)
    assert (image == 200).all()
    # an equidistant lens without coefficients is still a fisheye: it needs undistorting
    zero = Distortion(np.zeros(4), fisheye=True)
    _, K_zero = undistort(np.zeros((120, 160, 3), np.uint8), np.array([[60.0, 0, 80], [0, 60, 60], [0, 0, 1]]), zero)
    assert K_zero[0, 0] < 50


def test_unsupported_models_and_wrong_parameter_counts_are_named():
    with pytest.raises(UserError, match="MODEL one of .*OPENCV_FISHEYE"):
        parse_intrinsics_line("q.png THIN_PRISM_FISHEYE 160 120 " + " ".join(["1"] * 12), "list.txt:1")
    with pytest.raises(UserError, match="OPENCV_FISHEYE takes 8 parameters"):
        parse_intrinsics_line("q.png OPENCV_FISHEYE 160 120 100 100 80 60", "list.txt:1")
