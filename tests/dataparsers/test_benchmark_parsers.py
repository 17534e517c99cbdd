"""7-Scenes, 12-Scenes and Cambridge parsers on tiny fixtures in the official layouts."""

import cv2
import numpy as np
import pytest
import torch

from ulfloc_ns.dataparsers.base import DatasetError
from ulfloc_ns.dataparsers.cambridge import CambridgeDataParserConfig
from ulfloc_ns.dataparsers.rgbd_scenes import SevenScenesDataParserConfig, TwelveScenesDataParserConfig

from .fixtures import write_cambridge, write_sevenscenes, write_twelvescenes


def outputs(cfg):
    parser = cfg.setup()
    return parser.get_dataparser_outputs("train"), parser.get_dataparser_outputs("test")


def assert_round_trip(out, scene, names_to_ids):
    back = out.transform_poses_to_original_space(out.cameras.camera_to_worlds, "opencv").double()
    ids = [names_to_ids(n) for n in out.metadata["names"]]
    gt = torch.linalg.inv(scene.viewmats[ids].double())[:, :3]
    assert (back - gt).abs().max() < 1e-5


@pytest.fixture(scope="module")
def seven(synthetic_scene, tmp_path_factory):
    return write_sevenscenes(synthetic_scene, tmp_path_factory.mktemp("7scenes"))


def seven_ids(name):
    seq, k = int(name[4:6]), int(name.split("frame-")[1][:6])
    return (seq - 1) * 3 + k


def test_sevenscenes_original_and_pgt(seven, synthetic_scene):
    train, test = outputs(SevenScenesDataParserConfig(data=seven, ground_truth="original"))
    assert len(train.image_filenames) == 3 and len(test.image_filenames) == 3
    assert float(train.cameras.fx[0]) == 525.0 and float(train.cameras.cx[0]) == 320.0
    assert_round_trip(test, synthetic_scene, seven_ids)
    assert len(train.metadata["points3D_xyz"]) > 100  # back-projected depth
    train, test = outputs(SevenScenesDataParserConfig(data=seven))  # auto -> pGT files
    assert float(test.cameras.fx[0]) == pytest.approx(526.5) and test.metadata["names"][0] == "seq-02/frame-000000.color.png"
    assert_round_trip(train, synthetic_scene, seven_ids)


def test_sevenscenes_errors_name_file_and_line(seven, tmp_path):
    import shutil

    bad = tmp_path / "chess"
    shutil.copytree(seven, bad)
    (bad / "chess_train.txt").unlink()
    np.savetxt(bad / "seq-01" / "frame-000001.pose.txt", np.eye(4) * 2)
    with pytest.raises(DatasetError, match=r"frame-000001.pose.txt: the pose's rotation is not a rotation"):
        outputs(SevenScenesDataParserConfig(data=bad))
    (bad / "TestSplit.txt").write_text("sequence2\nseq3\n")
    with pytest.raises(DatasetError, match=r"TestSplit.txt:2: expected a line like 'sequence1'"):
        outputs(SevenScenesDataParserConfig(data=bad, ground_truth="original"))


def test_twelvescenes(synthetic_scene, tmp_path):
    d = write_twelvescenes(synthetic_scene, tmp_path)
    train, test = outputs(TwelveScenesDataParserConfig(data=d))
    assert test.metadata["names"] == ["frame-000000.color.jpg", "frame-000001.color.jpg"]
    assert len(train.image_filenames) == 3 and int(train.cameras.width[0]) == 320
    assert float(train.cameras.fx[0]) == pytest.approx(2 * float(synthetic_scene.K[0, 0]))
    assert_round_trip(train, synthetic_scene, lambda n: int(n[6:12]))
    assert len(train.metadata["points3D_xyz"]) > 100


def test_cambridge(synthetic_scene, tmp_path, capsys):
    d = write_cambridge(synthetic_scene, tmp_path)
    cfg = CambridgeDataParserConfig(data=d, image_size=(480, 270), downscale_factor=1)
    train, test = outputs(cfg)
    assert len(train.image_filenames) == 4 and len(test.image_filenames) == 2
    assert float(test.cameras.cx[0]) == 240.0
    assert_round_trip(train, synthetic_scene, lambda n: int(n[-9:-4]) - 1)
    assert len(train.metadata["points3D_xyz"]) == len(synthetic_scene.gaussians.means[::400])
    assert "check the pose convention" not in capsys.readouterr().out
    # A radial k1 in the NVM: images are undistorted (new pinhole K) the same way for both splits.
    nvm = d / "reconstruction.nvm"
    nvm.write_text(nvm.read_text().replace(" 0 0\n", " 0.05 0\n"))
    train, test = outputs(CambridgeDataParserConfig(data=d, image_size=(480, 270), downscale_factor=2, cache_dir=tmp_path / "c"))
    assert int(train.cameras.width[0]) == 240 and float(train.cameras.fx[0]) != pytest.approx(float(synthetic_scene.K[0, 0]))
    assert torch.equal(train.cameras.fx[0], test.cameras.fx[0])
    (d / "dataset_test.txt").write_text((d / "dataset_test.txt").read_text() + "seq1/frame00002.png 1 2 3\n")
    with pytest.raises(DatasetError, match=r"dataset_test.txt:6: expected"):
        outputs(cfg)


@pytest.mark.parametrize("kind", ["seven", "twelve", "cambridge", "colmap"])
def test_ulfloc_trains_through_every_parser(kind, synthetic_scene, synthetic_root, tmp_path):
    from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
    from ulfloc_ns.training import make_config, train

    cfgs = {
        "seven": lambda: SevenScenesDataParserConfig(data=write_sevenscenes(synthetic_scene, tmp_path), downscale_factor=4,
                                                     cache_dir=tmp_path / "c"),
        "twelve": lambda: TwelveScenesDataParserConfig(data=write_twelvescenes(synthetic_scene, tmp_path)),
        "cambridge": lambda: CambridgeDataParserConfig(data=write_cambridge(synthetic_scene, tmp_path), image_size=(480, 270),
                                                       downscale_factor=3, cache_dir=tmp_path / "c"),
        "colmap": lambda: PosedColmapDataParserConfig(data=synthetic_root),
    }
    cfg = make_config(cfgs[kind](), tmp_path / "runs", max_steps=3, device="cpu")
    config_path = train(cfg)
    assert list((config_path.parent / "nerfstudio_models").glob("step-*.ckpt"))


def test_sevenscenes_frame_list_layout(seven, synthetic_scene, tmp_path):
    """A scene without TrainSplit/TestSplit (as the redkitchen subset): splits/test.txt names the queries,
    colour images may be .color.jpg, and rotations only orthonormal to 1e-3 are projected, not refused."""
    import shutil

    d = tmp_path / "redkitchen"
    shutil.copytree(seven, d)
    for f in ("TrainSplit.txt", "TestSplit.txt", "chess_train.txt", "chess_test.txt"):
        (d / f).unlink()
    for png in d.glob("seq-*/*.color.png"):
        cv2.imwrite(str(png.with_name(png.name.replace(".png", ".jpg"))), cv2.imread(str(png)))
        png.unlink()
    pose = d / "seq-01" / "frame-000001.pose.txt"
    M = np.loadtxt(pose)
    M[:3, :3] *= 1.0004  # KinectFusion's rotations are this far from orthonormal
    np.savetxt(pose, M)
    (d / "splits").mkdir()
    (d / "splits" / "test.txt").write_text("seq-01/frame-000001.color.jpg\nseq-02/frame-000002.color.jpg\n")
    train, test = outputs(SevenScenesDataParserConfig(data=d))
    assert test.metadata["names"] == ["seq-01/frame-000001.color.jpg", "seq-02/frame-000002.color.jpg"]
    assert len(train.image_filenames) == 4 and str(train.image_filenames[0]).endswith(".color.jpg")
    assert_round_trip(test, synthetic_scene, seven_ids)
    (d / "splits" / "test.txt").write_text("seq-01/frame-000009.color.jpg\n")
    with pytest.raises(DatasetError, match=r"test.txt:1: 'seq-01/frame-000009.color.jpg' has no pose file"):
        outputs(SevenScenesDataParserConfig(data=d))


def _stairs_sample():
    """The real 7-Scenes stairs sample (../shared/data/7scenes/stairs-sample; licensed, never copied into
    the project): ULFLOC_STAIRS_SAMPLE, else beside the checkout or the workplace's shared folder."""
    import os
    from pathlib import Path

    here = Path(__file__).resolve().parents[2]
    for p in (os.environ.get("ULFLOC_STAIRS_SAMPLE"), here.parent / "shared/data/7scenes/stairs-sample",
              "/work/shared/data/7scenes/stairs-sample"):
        if p and (Path(p) / "TrainSplit.txt").is_file():
            return Path(p)
    pytest.skip("the 7-Scenes stairs sample is not on this machine (set ULFLOC_STAIRS_SAMPLE)")


def test_sevenscenes_real_stairs_sample(tmp_path):
    """Real 7-Scenes files in the original four-sequence layout: CRLF split files, tab-separated CRLF poses,
    .color.jpg frames, depth with both 0 and 65535 invalid."""
    data = _stairs_sample()
    train, test = outputs(SevenScenesDataParserConfig(data=data, seed_stride=1, cache_dir=tmp_path / "c"))
    assert test.metadata["names"] == [f"seq-0{s}/frame-00000{k}.color.jpg" for s in (1, 4) for k in range(3)]
    assert len(train.image_filenames) == 6 and {n[:6] for n in train.metadata["names"]} == {"seq-02", "seq-03"}
    K = test.cameras.get_intrinsics_matrices()[0]
    assert torch.allclose(K, torch.tensor([[525.0, 0, 320], [0, 525, 240], [0, 0, 1]]))
    for out in (train, test):
        back = out.transform_poses_to_original_space(out.cameras.camera_to_worlds, "opencv").double()
        for name, c2w in zip(out.metadata["names"], back):
            gt = np.loadtxt(data / name.replace(".color.jpg", ".pose.txt"))
            assert np.abs(c2w.numpy() - gt[:3]).max() < 1e-4, name
    # Seeds from the valid depth only (801-3975 mm in this sample): none from 0 or 65535.
    seeds = train.metadata["points3D_xyz"] / train.dataparser_scale
    centres = train.cameras.camera_to_worlds[:, :3, 3] / train.dataparser_scale
    reach = torch.cdist(seeds.double(), centres.double()).min(dim=1).values
    assert len(seeds) > 1000 and float(reach.max()) < 3.975 * 1.25
