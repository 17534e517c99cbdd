"""posed-colmap-data on the synthetic scene: splits, intrinsics, frame round trip, seeds, errors."""

import shutil

import pycolmap

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from ulfloc_ns.common.cameras import Camera, undistort
from ulfloc_ns.common.images import read_image
from ulfloc_ns.dataparsers.base import DatasetError
from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig

from ..lenses import through_lens


def parse(root, split, **kw):
    return PosedColmapDataParserConfig(data=root, **kw).setup().get_dataparser_outputs(split=split)


def test_splits_intrinsics_and_round_trip(synthetic_root, synthetic_scene):
    train, test = parse(synthetic_root, "train"), parse(synthetic_root, "test")
    n_test = len(synthetic_scene.test_ids)
    assert len(test.image_filenames) == n_test
    assert len(train.image_filenames) == len(synthetic_scene.names) - n_test
    K = synthetic_scene.K
    assert torch.allclose(test.cameras.cx[0], K[0, 2]) and torch.allclose(test.cameras.fy[0], K[1, 1])
    # Poses come back in the dataset's frame, for both splits.
    for outputs in (train, test):
        back = outputs.transform_poses_to_original_space(outputs.cameras.camera_to_worlds, "opencv")
        ids = [synthetic_scene.names.index(n) for n in outputs.metadata["names"]]
        gt = torch.linalg.inv(synthetic_scene.viewmats[ids].double())[:, :3]
        assert (back.double() - gt).abs().max() < 1e-5
    # The normalisation is fitted on training poses only, and brings them within [-1, 1].
    assert train.cameras.camera_to_worlds[:, :3, 3].abs().max() <= 1.0 + 1e-6
    assert torch.equal(train.dataparser_transform, test.dataparser_transform)
    assert train.metadata["points3D_xyz"].shape == (30000, 3)


def test_missing_and_corrupt_inputs_name_the_file(synthetic_root, tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        parse(tmp_path / "nowhere", "train")
    bad = tmp_path / "bad"
    shutil.copytree(synthetic_root, bad)
    (bad / "list_test.txt").write_text("frame_0000.png\nnot_there.png\n")
    with pytest.raises(DatasetError, match=r"list_test.txt:2: .*not_there.png"):
        parse(bad, "train")
    (bad / "list_test.txt").write_text("frame_0000.png\n")
    (bad / "sparse" / "0" / "images.txt").write_text("1 1 0 0 0 0 0 garbage\n")
    with pytest.raises(DatasetError, match="images.txt|sparse/0"):
        parse(bad, "train")


def test_distorted_camera_is_undistorted_once_for_all_splits(synthetic_root, synthetic_scene, tmp_path):
    root = tmp_path / "distorted"
    shutil.copytree(synthetic_root, root)
    K = synthetic_scene.K.numpy().astype(np.float64)
    dist = np.array([0.05, -0.02, 0.001, -0.001])
    cams = root / "sparse" / "0" / "cameras.txt"
    w, h = synthetic_scene.width, synthetic_scene.height
    cams.write_text(f"1 OPENCV {w} {h} {K[0,0]} {K[1,1]} {K[0,2]} {K[1,2]} {' '.join(map(str, dist))}\n")
    train, test = parse(root, "train", cache_dir=tmp_path / "cache"), parse(root, "test", cache_dir=tmp_path / "cache")
    assert torch.equal(train.cameras.fx[0], test.cameras.fx[0]) and torch.equal(train.cameras.cx[0], test.cameras.cx[0])
    assert all(str(p).startswith(str(tmp_path / "cache")) for p in train.image_filenames + test.image_filenames)
    assert not torch.isclose(train.cameras.fx[0, 0], torch.tensor(K[0, 0], dtype=torch.float32))


def test_fisheye_images_are_trained_on_their_pinhole_views(synthetic_root, synthetic_scene, tmp_path):
    """An OPENCV_FISHEYE camera's images reach nerfstudio undistorted, with the pinhole K that
    `common.cameras.undistort` gives (tests/common/test_cameras.py checks its geometry)."""
    root = tmp_path / "fisheye"
    shutil.copytree(synthetic_root, root)
    w, h = synthetic_scene.width, synthetic_scene.height
    camera = Camera("OPENCV_FISHEYE", w, h, [160.0, 160.0, 79.0, 60.5, 0.05, 0.01, 0.0, 0.0])
    K, dist = camera.calibration()
    path = root / "images" / "frame_0001.png"
    photo = through_lens(read_image(path), synthetic_scene.K.double().numpy(), K, dist)
    Image.fromarray(photo).save(path)
    (root / "sparse" / "0" / "cameras.txt").write_text(f"1 OPENCV_FISHEYE {w} {h} {' '.join(map(str, camera.params))}\n")
    train = parse(root, "train", cache_dir=tmp_path / "cache")
    expected, K_out = undistort(photo, K, dist)
    i = next(i for i, p in enumerate(train.image_filenames) if p.name.startswith("frame_0001"))
    assert np.array_equal(read_image(train.image_filenames[i]), expected)
    assert np.allclose([train.cameras.fx[i, 0], train.cameras.cx[i, 0]], [K_out[0, 0], K_out[0, 2]], atol=1e-3)


def test_sixteen_bit_grey_images_are_trained_on_their_high_byte(synthetic_root, tmp_path):
    """nerfstudio reads a 16-bit grey image with `np.array(image, dtype="uint8")`, its low byte: such images
    go through the cache as 8-bit PNGs, which it reads right."""
    root = tmp_path / "mono16"
    shutil.copytree(synthetic_root, root)
    path = root / "images" / "frame_0001.png"
    grey = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257
    assert cv2.imwrite(str(path), grey)
    train = parse(root, "train", cache_dir=tmp_path / "cache")
    cached = next(p for p in train.image_filenames if p.name.startswith("frame_0001"))
    assert str(cached).startswith(str(tmp_path / "cache"))
    assert np.array_equal(np.array(Image.open(cached), dtype="uint8"), grey >> 8)
    assert all(not str(p).startswith(str(tmp_path / "cache")) for p in train.image_filenames if p != cached)


def test_scene_without_points_gets_triangulated_seeds(synthetic_root, synthetic_scene, tmp_path):
    root = tmp_path / "nopoints"
    shutil.copytree(synthetic_root, root)
    (root / "sparse" / "0" / "points3D.txt").write_text("")
    parser = PosedColmapDataParserConfig(data=root, cache_dir=tmp_path / "cache").setup()
    xyz, rgb = parser.seed_points
    assert len(xyz) > 500 and rgb.dtype == np.uint8
    # Triangulated from exact poses they lie near the surfaces. At 160x120 (f = 130 px) a 1-px error at a
    # few degrees of triangulation angle is several cm of depth, hence the loose bound (random: ~0.5).
    d = torch.cdist(torch.from_numpy(xyz).float(), synthetic_scene.gaussians.means).min(dim=1).values
    assert float(d.median()) < 0.1, float(d.median())
    assert len(parser.get_dataparser_outputs("train").metadata["points3D_xyz"]) == len(xyz)
    assert len(list((tmp_path / "cache").glob("seeds-*.npz"))) == 1
    # Another split must not reuse them: the new query frame_0001 (a training view before) is left out.
    (root / "list_test.txt").write_text("frame_0001.png\n")
    resplit = PosedColmapDataParserConfig(data=root, cache_dir=tmp_path / "cache").setup()
    fresh = PosedColmapDataParserConfig(data=root, cache_dir=tmp_path / "fresh").setup()
    assert np.array_equal(resplit.seed_points[0], fresh.seed_points[0]) and len(resplit.seed_points[0]) != len(xyz)
    assert len(list((tmp_path / "cache").glob("seeds-*.npz"))) == 2


def test_image_files_are_checked_before_training(synthetic_root, tmp_path):
    """A missing, resized or corrupt image and a zero quaternion are errors naming the file, not tracebacks
    (nor, for the quaternion, an identity pose)."""
    bad = tmp_path / "bad"
    shutil.copytree(synthetic_root, bad)
    img = bad / "images" / "frame_0001.png"
    img.unlink()
    with pytest.raises(DatasetError, match="frame_0001.png: no such image"):
        parse(bad, "train")
    cv2.imwrite(str(img), np.zeros((60, 80, 3), np.uint8))
    with pytest.raises(DatasetError, match="frame_0001.png: image is 80x60, the intrinsics say 160x120"):
        parse(bad, "train")
    img.write_bytes(b"\x89PNG garbage")
    with pytest.raises(DatasetError, match="frame_0001.png: cannot read the image"):
        parse(bad, "train")
    shutil.copy(synthetic_root / "images" / "frame_0001.png", img)
    images = bad / "sparse" / "0" / "images.txt"
    lines = images.read_text().splitlines()
    lines[2] = " ".join([lines[2].split()[0], "0", "0", "0", "0", *lines[2].split()[5:]])
    images.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"images.txt:3: image 'frame_0001.png' has a zero quaternion"):
        parse(bad, "train")


def test_ns_process_data_layout_with_nerfstudio_interval_split(synthetic_root, synthetic_scene, tmp_path):
    """`ns-process-data images` output: a binary model in colmap/sparse/0, transforms.json, no query list.
    Every 8th image by name is a query."""
    root = tmp_path / "processed"
    shutil.copytree(synthetic_root / "images", root / "images")
    (root / "colmap" / "sparse" / "0").mkdir(parents=True)
    pycolmap.Reconstruction(synthetic_root / "sparse" / "0").write(root / "colmap" / "sparse" / "0")
    (root / "transforms.json").write_text("{}")
    test = parse(root, "test", cache_dir=tmp_path / "cache")
    names = sorted(synthetic_scene.names)
    assert test.metadata["names"] == names[::8]
    assert len(parse(root, "train", cache_dir=tmp_path / "cache").image_filenames) == len(names) - len(names[::8])
