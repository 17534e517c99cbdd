"""Bad input, tried as a user would: each case ends in a one-line error or a per-query failure with its
reason, the other queries still succeed, and no wrong pose is reported as a success."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from ulfloc_ns.common.errors import UserError
from ulfloc_ns.common.poses import write_poses
from ulfloc_ns.landmarks.io import Landmarks
from ulfloc_ns.scripts.localize import Evaluate, Localize, entrypoint
from ulfloc_ns.synthetic import SyntheticConfig, generate


def settings_of(localized):
    return localized[4].settings


@pytest.fixture(scope="module")
def folder(localized, synthetic_root, tmp_path_factory):
    """A query folder with good images and every kind of bad one, and its intrinsics file."""
    root = tmp_path_factory.mktemp("queries")
    q = root / "images"
    q.mkdir()
    src = synthetic_root / "images"
    shutil.copy(src / "frame_0005.png", q / "good.png")
    shutil.copy(src / "frame_0015.png", q / "my photo.png")  # a name with a space
    shutil.copy(src / "frame_0025.png", q / "no line.png")  # in the folder, not in the intrinsics file
    cv2.imwrite(str(q / "good.jpg"), cv2.imread(str(src / "frame_0010.png")), [cv2.IMWRITE_JPEG_QUALITY, 95])
    (q / "truncated.jpg").write_bytes((q / "good.jpg").read_bytes()[:1500])
    (q / "corrupt.png").write_bytes(b"not an image")
    rng = np.random.default_rng(0)
    cv2.imwrite(str(q / "noise.png"), rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    cv2.imwrite(str(q / "tiny.png"), rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
    other = generate(SyntheticConfig(seed=7, num_views=5, test_every=5))  # another room
    cv2.imwrite(str(q / "foreign.png"), cv2.cvtColor(other.images[0], cv2.COLOR_RGB2BGR))
    for name in ("zero", "negative", "nan", "opencv"):
        shutil.copy(src / "frame_0005.png", q / f"{name}.png")
    K = (synthetic_root / "sparse" / "0" / "cameras.txt").read_text().split()[2:]  # W H fx fy cx cy
    pinhole = " ".join(K)
    lines = ["\ufeff# queries of the synthetic room", f"good.png PINHOLE {pinhole}", f"my photo.png PINHOLE {pinhole}",
             "  # an indented comment", f"good.jpg PINHOLE {pinhole}", f"truncated.jpg PINHOLE {pinhole}",
             f"corrupt.png PINHOLE {pinhole}", f"noise.png PINHOLE {pinhole}", "tiny.png PINHOLE 8 8 7 7 4 4",
             f"foreign.png PINHOLE {pinhole}", f"zero.png PINHOLE 160 120 0 0 {K[4]} {K[5]}",
             f"negative.png PINHOLE 160 120 -130 -130 {K[4]} {K[5]}", f"nan.png PINHOLE 160 120 nan nan {K[4]} {K[5]}",
             f"opencv.png OPENCV {pinhole}", f"missing.png PINHOLE {pinhole}"]
    (root / "intrinsics.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return q, root / "intrinsics.txt"


@pytest.fixture(scope="module")
def folder_run_dir(localized, folder, tmp_path_factory):
    """The output folder of the query folder, localized with the serial loop."""
    config, lm = localized[0], localized[1]
    out = tmp_path_factory.mktemp("folder_run")
    Localize(config, out, landmarks=lm, queries=str(folder[0]), intrinsics=folder[1], device="cpu",
             settings=settings_of(localized), workers=1, read_ahead=0).main()
    return out


@pytest.fixture(scope="module")
def folder_run(folder_run_dir):
    return json.loads((folder_run_dir / "summary.json").read_text())


def test_good_queries_succeed_and_bad_ones_fail_with_their_reason(folder_run):
    fails, kinds = folder_run["failures"], folder_run["failures_by_kind"]
    print(json.dumps(folder_run, indent=1))
    assert "good.png" not in fails and "good.jpg" not in fails and "my photo.png" not in fails
    assert "cannot read the image" in fails["truncated.jpg"] and "cannot read the image" in fails["corrupt.png"]
    assert "too small" in fails["tiny.png"] and "no such image" in fails["missing.png"]
    assert "no line for" in fails["no line.png"]
    for name in ("zero.png", "negative.png", "nan.png"):
        assert "focal lengths must be positive" in fails[name]
    assert "OPENCV takes 8 parameters" in fails["opencv.png"] and "intrinsics.txt:14" in fails["opencv.png"]
    # Noise and a photo of another room get no pose: the coarse support or the map's render refuses them.
    assert fails["noise.png"] and fails["foreign.png"]
    assert kinds["input"] == 9 and folder_run["num_localized"] == 3 and folder_run["num_queries"] == 14


def test_a_run_folder_alone_localizes_photos(localized, folder, folder_run, tmp_path):
    """The run folder copied to where the training images are not (another machine, say): photos are
    localized as before; only what needs the dataset says so."""
    config, lm = localized[0], localized[1]
    run = tmp_path / "portable"
    shutil.copytree(config.parent, run)
    shutil.copy(lm, run / "landmarks.pt")
    moved = yaml.load((run / "config.yml").read_text(), Loader=yaml.Loader)  # as ns-train writes it, data elsewhere
    moved.pipeline.datamanager.data = moved.pipeline.datamanager.dataparser.data = Path("/elsewhere/scene")
    (run / "config.yml").write_text(yaml.dump(moved))
    out = tmp_path / "o"
    summary = Localize(run / "config.yml", out, queries=str(folder[0]), intrinsics=folder[1], device="cpu",
                       settings=settings_of(localized)).main()
    assert summary["num_localized"] == folder_run["num_localized"] == 3
    assert summary["failures"].keys() == folder_run["failures"].keys()
    with pytest.raises(UserError, match="/elsewhere/scene: the data folder does not exist"):
        Localize(run / "config.yml", tmp_path / "o2", device="cpu").main()


def test_pipelined_loop_gives_the_serial_poses(localized, folder, folder_run_dir, tmp_path):
    """Two queries at once and images read ahead (the threads share the map and the extractor): every
    result is the serial run's."""
    config, lm = localized[0], localized[1]
    Localize(config, tmp_path / "o", landmarks=lm, queries=str(folder[0]), intrinsics=folder[1], device="cpu",
             settings=settings_of(localized), workers=2, read_ahead=3).main()
    serial = json.loads((folder_run_dir / "results.json").read_text())
    piped = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [r["name"] for r in piped] == [r["name"] for r in serial]
    for a, b in zip(piped, serial):
        assert a["success"] == b["success"] and a["failure"] == b["failure"]
        if a["success"]:
            assert np.allclose(a["pose_w2c"], b["pose_w2c"], rtol=1e-6, atol=1e-9), a["name"]


def test_query_folder_and_intrinsics_errors(localized, folder, tmp_path):
    config, lm = localized[0], localized[1]
    images, intrinsics = folder

    def run(queries, intr):
        return Localize(config, tmp_path / "o", landmarks=lm, queries=str(queries), intrinsics=intr, device="cpu").main()

    with pytest.raises(UserError, match="no such folder of query images"):
        run(tmp_path / "nowhere", intrinsics)
    with pytest.raises(UserError, match="good.png: not a folder"):
        run(images / "good.png", intrinsics)
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    with pytest.raises(UserError, match="empty.txt: no 'name MODEL W H params...' lines"):
        run(images, tmp_path / "empty.txt")
    (tmp_path / "twice.txt").write_text(intrinsics.read_text() + intrinsics.read_text().splitlines()[1] + "\n")
    with pytest.raises(UserError, match=r"twice.txt:16: 'good.png' is listed again \(first on line 2\)"):
        run(images, tmp_path / "twice.txt")


def test_one_camera_for_a_query_folder(localized, folder, folder_run_dir, tmp_path):
    """--camera for the photos that --intrinsics does not list, or for all of them: a photo gets the pose its
    line gave it, a line wins over the camera, and an unusable camera is a one-line error."""
    config, lm = localized[0], localized[1]
    images = tmp_path / "one camera"
    images.mkdir()
    for name in ("good.png", "no line.png"):
        shutil.copy(folder[0] / name, images / name)
    line = next(ln for ln in folder[1].read_text(encoding="utf-8-sig").splitlines() if ln.startswith("good.png "))
    camera = line[len("good.png "):]

    def run(out, **kw):
        return Localize(config, tmp_path / out, landmarks=lm, queries=str(images), device="cpu",
                        settings=settings_of(localized), workers=1, read_ahead=0, **kw).main()

    alone = run("camera", camera=camera)
    assert alone["num_localized"] == 2, alone["failures"]
    serial = {r["name"]: r for r in json.loads((folder_run_dir / "results.json").read_text())}
    pose = {r["name"]: r for r in json.loads((tmp_path / "camera" / "results.json").read_text())}["good.png"]["pose_w2c"]
    assert np.allclose(pose, serial["good.png"]["pose_w2c"], rtol=1e-6, atol=1e-9)
    (tmp_path / "good.txt").write_text(line + "\n")
    both = run("both", intrinsics=tmp_path / "good.txt", camera="PINHOLE 80 60 65 65 40 30")
    assert both["num_localized"] == 1 and "the image is 160x120, its intrinsics say 80x60" in both["failures"]["no line.png"]
    with pytest.raises(UserError, match="a query folder needs --intrinsics"):
        run("neither")
    with pytest.raises(UserError, match=r"camera 'PINHOLE 160': expected 'MODEL W H params...'"):
        run("bad", camera="PINHOLE 160")
    with pytest.raises(UserError, match="focal lengths must be positive"):
        run("bad", camera="PINHOLE 160 120 0 0 80 60")
    (tmp_path / "no images").mkdir()
    with pytest.raises(UserError, match="no images"):
        Localize(config, tmp_path / "o", queries=str(tmp_path / "no images"), camera=camera, device="cpu").main()


def test_a_map_with_few_landmarks_gives_failures_not_poses(localized, tmp_path):
    """Nine landmarks and 2,048 keypoints: PnP finds 'inliers' that are the same few landmarks again."""
    config, lm_path = localized[0], localized[1]
    lm = Landmarks.load(lm_path)
    keep = torch.arange(9)
    few = Landmarks(lm.xyz[keep], lm.descriptors[keep], lm.votes[keep], lm.views[keep], lm.gaussian_ids[keep], lm.info)
    few.save(tmp_path / "few.pt")
    s = Localize(config, tmp_path / "o", landmarks=tmp_path / "few.pt", device="cpu").main()
    assert s["num_localized"] == 0 and set(s["failures_by_kind"]) <= {"coarse", "support"}, s["failures"]


def test_landmarks_of_another_map_are_refused(localized, tmp_path):
    config, lm_path = localized[0], localized[1]
    lm = Landmarks.load(lm_path)
    moved = Landmarks(lm.xyz + torch.tensor([0.3, 0.0, 0.0]), lm.descriptors, lm.votes, lm.views, lm.gaussian_ids, lm.info)
    moved.save(tmp_path / "moved.pt")
    with pytest.raises(UserError, match="moved.pt: built from another map or frame"):
        Localize(config, tmp_path / "o", landmarks=tmp_path / "moved.pt", device="cpu").main()


def test_map_file_errors(localized, tmp_path):
    config = localized[0]
    with pytest.raises(UserError, match="no such config file"):
        Localize(tmp_path / "config.yml", tmp_path / "o", device="cpu").main()
    with pytest.raises(UserError, match="a folder, not a run's config.yml"):
        Localize(config.parent, tmp_path / "o", device="cpu").main()
    run = tmp_path / "run"
    shutil.copytree(config.parent, run)
    ckpt = next((run / "nerfstudio_models").glob("*.ckpt"))
    ckpt.write_bytes(ckpt.read_bytes()[:4096])
    with pytest.raises(UserError, match=r"step-\d+.ckpt: cannot read the checkpoint"):
        Localize(run / "config.yml", tmp_path / "o", device="cpu").main()
    transforms = json.loads((config.parent / "dataparser_transforms.json").read_text())
    transforms["scale"] *= 1.01
    shutil.copy(config.parent / "nerfstudio_models" / ckpt.name, ckpt)
    (run / "dataparser_transforms.json").write_text(json.dumps(transforms))
    with pytest.raises(UserError, match="dataparser_transforms.json: the dataset's training poses are not the ones"):
        Localize(run / "config.yml", tmp_path / "o", device="cpu").main()
    text = (config.parent / "config.yml").read_text()
    foreign = re.sub(r"ulfloc_ns\.dataparsers\.posed_colmap\.PosedColmapDataParserConfig",
                     "nerfstudio.data.dataparsers.nerfstudio_dataparser.NerfstudioDataParserConfig", text)
    for content, error in ((foreign, "config.yml: trained with NerfstudioDataParserConfig, which keeps neither"),
                           ("steps: 3\n", "config.yml: not a nerfstudio run config"),
                           ("a: [1\n", "config.yml: not a nerfstudio config")):
        (run / "config.yml").write_text(content)
        with pytest.raises(UserError, match=error):
            Localize(run / "config.yml", tmp_path / "o", device="cpu").main()


def test_evaluate_errors(localized, tmp_path):
    config, _, run = localized[0], localized[1], localized[2]
    gt = {n: np.eye(4) for n in ("a.png", "b.png")}
    write_poses(tmp_path / "gt.txt", gt)
    write_poses(tmp_path / "other.txt", {"x.png": np.eye(4)})
    with pytest.raises(UserError, match="none of its 1 poses names an image of the ground truth"):
        Evaluate(tmp_path / "other.txt", gt=tmp_path / "gt.txt").main()
    write_poses(tmp_path / "some.txt", {"a.png": np.eye(4), "x.png": np.eye(4)})
    s = Evaluate(tmp_path / "some.txt", gt=tmp_path / "gt.txt").main()
    assert s["unmatched"] == ["x.png"] and s["missing"] == ["b.png"] and s["final"]["failed"] == 1
    (tmp_path / "twice.txt").write_text((tmp_path / "some.txt").read_text().splitlines()[0] + "\n" +
                                        (tmp_path / "some.txt").read_text())
    with pytest.raises(UserError, match=r"twice.txt:2: 'a.png' is listed again"):
        Evaluate(tmp_path / "twice.txt", gt=tmp_path / "gt.txt").main()
    (tmp_path / "binary.txt").write_bytes(bytes(range(256)))
    with pytest.raises(UserError, match="binary.txt: not a text file"):
        Evaluate(tmp_path / "binary.txt", gt=tmp_path / "gt.txt").main()
    with pytest.raises(UserError, match="that is localize's summary"):
        Evaluate(run / "poses.txt", load_config=config, output=run / "summary.json").main()


def test_cli_errors_are_one_line_with_exit_code_2(localized, tmp_path, monkeypatch, capsys):
    config = localized[0]
    for args, message in (
        (["localize", "--load-config", str(config), "--output-dir", str(tmp_path / "o"), "--landmarks",
          str(tmp_path / "none.pt")], "none.pt: no such landmark file"),
        (["localize", "--load-config", str(tmp_path / "nothing.yml"), "--output-dir", str(tmp_path / "o")],
         "nothing.yml: no such config file"),
        (["build-landmarks", "--load-config", str(config), "--features", "superpoint"], "SuperPoint weights not found"),
        (["localize", "--load-config", str(config), "--output-dir", str(tmp_path / "o"), "--streams", "--batch", "2"],
         "--streams and --batch > 1 do not combine"),
    ):
        monkeypatch.setattr(sys, "argv", ["ns-localize", *args])
        with pytest.raises(SystemExit) as e:
            entrypoint()
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_dataparser_errors_under_ns_train_are_one_line(synthetic_root, tmp_path):
    """What `ns-train ulfloc posed-colmap-data` prints for a dataset whose query list names a missing image."""
    data = tmp_path / "scene"
    shutil.copytree(synthetic_root, data)
    (data / "list_test.txt").write_text("frame_0005.png\nframe_9999.png\n")
    ns_train = Path(sys.executable).parent / "ns-train"
    proc = subprocess.run([str(ns_train), "ulfloc", "--vis", "tensorboard", "--machine.device-type", "cpu",
                           "--output-dir", str(tmp_path / "runs"), "posed-colmap-data", "--data", str(data)],
                          capture_output=True, text=True, timeout=300)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert "list_test.txt:2: image 'frame_9999.png' is not in the COLMAP model" in err[-1]


def test_ns_train_refuses_parsers_that_keep_no_frame(tmp_path):
    """`ns-train ulfloc nerfstudio-data` would train a map whose poses nothing can localize or score."""
    ns_train = Path(sys.executable).parent / "ns-train"
    proc = subprocess.run([str(ns_train), "ulfloc", "--vis", "tensorboard", "nerfstudio-data", "--data", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert "nerfstudio-data: ulfloc maps need image names" in " ".join(proc.stderr.replace("│", " ").split())
