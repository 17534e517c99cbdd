"""The whole pipeline on the synthetic scene: trained map -> landmarks -> localization -> evaluation."""

import json
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from ulfloc_ns.evaluation.metrics import pose_error
from ulfloc_ns.evaluation.poses import read_poses
from ulfloc_ns.features import load_extractor
from ulfloc_ns.landmarks.io import Landmarks
from ulfloc_ns.loading import load_map
from ulfloc_ns.localization.localize import Localizer, LocalizeConfig, split_queries
from ulfloc_ns.scripts.localize import BuildLandmarks, Consistency, Evaluate, Localize, entrypoint

SCENE_SIZE = 4.0  # the synthetic room is 4 x 4 x 2.5 units
REFINE_LONG_EDGE = 320  # the 160x120 queries are refined at twice their size (640 costs minutes on the CPU)


@pytest.fixture(scope="module")
def localized(trained, tmp_path_factory):
    _, config_path, _ = trained
    out = tmp_path_factory.mktemp("loc")
    lm = BuildLandmarks(config_path, output=out / "landmarks.pt", device="cpu").main()
    loc = Localize(config_path, out / "run", landmarks=lm, device="cpu", pictures=True)
    loc.settings.refine_iters = 2
    loc.settings.refine_long_edge = REFINE_LONG_EDGE
    loc.settings.mutual = True
    loc.settings.min_inliers = 10
    return config_path, lm, out / "run", loc.main(), loc


def test_coarse_then_refined_accuracy(localized):
    _, _, run, summary, _ = localized
    coarse, refined = summary["coarse"], summary["refined"]
    print(json.dumps(summary, indent=1))
    assert summary["num_localized"] >= 7, summary["failures"]
    for stage in (coarse, refined):
        assert stage["median_rotation_deg"] < 1.0 and stage["median_translation_cm"] / 100 < 0.02 * SCENE_SIZE
    # Render-and-match improves on the coarse pose (measured: 1.37 cm / 0.49 deg -> 0.59 cm / 0.18 deg).
    assert refined["median_rotation_deg"] < coarse["median_rotation_deg"]
    assert refined["median_translation_cm"] < coarse["median_translation_cm"]
    assert (run / "pictures" / "error_curve.png").is_file() and len(list((run / "pictures").glob("frame_*.png"))) >= 6


def test_refinement_recovers_perturbed_poses(localized):
    """From every query's true pose turned by 2 degrees and moved by 5 cm, two render-and-match rounds
    on the trained map come back to well under both."""
    config_path, lm, _, _, _ = localized
    tm = load_map(config_path, "cpu")
    cfg = LocalizeConfig(refine_iters=2, refine_long_edge=REFINE_LONG_EDGE, min_inliers=10)
    loc = Localizer(Landmarks.load(lm), load_extractor("xfeat"), cfg, tm.model, tm.frame)
    rng = np.random.default_rng(0)
    errors = []
    for q in split_queries(tm.split_outputs("test")):
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        nudge = np.eye(4)
        nudge[:3, :3] = cv2.Rodrigues(np.radians(2.0) * axis / np.linalg.norm(axis))[0]
        nudge[:3, 3] = 0.05 * shift / np.linalg.norm(shift)
        image = torch.from_numpy(q.image).permute(2, 0, 1).float() / 255
        pose, _ = loc.refine(nudge @ q.gt_w2c, image, q.K)
        errors.append(pose_error(pose, q.gt_w2c))
    t, r = np.median(np.array(errors), axis=0)
    print(f"refined from 5 cm / 2 deg off: median {100 * t:.2f} cm, {r:.2f} deg; {errors}")
    assert t < 0.025 and r < 1.0, errors


def test_outputs_round_trip_and_resume(localized):
    config_path, lm, run, summary, loc = localized
    results = json.loads((run / "results.json").read_text())
    poses = read_poses(run / "poses.txt")
    ok = [r for r in results if r["success"]]
    assert set(poses) == {r["name"] for r in ok}
    for r in ok:
        assert np.abs(poses[r["name"]] - np.array(r["pose_w2c"])).max() < 1e-9
    assert all(r["failure"] for r in results if not r["success"])  # failures say why, with no pose
    lines = (run / "results.jsonl").read_text().splitlines()
    again = loc.main()  # resumes: nothing is recomputed
    assert (run / "results.jsonl").read_text().splitlines() == lines
    assert again["refined"] == summary["refined"]
    ev = Evaluate(run / "poses.txt", load_config=config_path, output=run / "eval.json").main()
    assert ev["refined"]["median_translation_cm"] == pytest.approx(summary["refined"]["median_translation_cm"])


def test_bad_queries_fail_alone(localized, synthetic_root, tmp_path):
    config_path, lm, _, _, _ = localized
    q = tmp_path / "queries"
    q.mkdir()
    shutil.copy(synthetic_root / "images" / "frame_0005.png", q / "good.png")
    shutil.copy(synthetic_root / "images" / "frame_0010.png", q / "small.png")
    (q / "corrupt.png").write_bytes(b"not an image")
    K = (synthetic_root / "sparse" / "0" / "cameras.txt").read_text().split()[2:]
    (tmp_path / "intrinsics.txt").write_text(
        f"good.png PINHOLE {' '.join(K)}\ncorrupt.png PINHOLE {' '.join(K)}\nsmall.png PINHOLE 320 240 {' '.join(K[2:])}\n"
        "broken.png PINHOLE x\n")
    summary = Localize(config_path, tmp_path / "out", landmarks=lm, queries=str(q), intrinsics=tmp_path / "intrinsics.txt",
                       device="cpu").main()
    fails = summary["failures"]
    assert summary["num_localized"] == 1 and set(fails) == {"corrupt.png", "small.png", "broken.png"}
    assert "corrupt.png: cannot read the image" in fails["corrupt.png"]
    assert "intrinsics say 320x240" in fails["small.png"] and "intrinsics.txt:4" in fails["broken.png"]


def test_cli_reports_missing_landmarks_in_one_line(localized, tmp_path, monkeypatch, capsys):
    config_path = localized[0]
    monkeypatch.setattr(sys, "argv", ["ns-localize", "localize", "--load-config", str(config_path),
                                      "--output-dir", str(tmp_path / "o"), "--landmarks", str(tmp_path / "none.pt")])
    with pytest.raises(SystemExit) as e:
        entrypoint()
    assert e.value.code == 1
    err = capsys.readouterr().err
    assert "none.pt: no such landmark file" in err and len(err.strip().splitlines()) == 1


def test_feature_consistency_diagnostic(localized, tmp_path):
    config_path, lm, _, _, _ = localized
    summary = Consistency(config_path, tmp_path, landmarks=lm, device="cpu").main()
    assert (tmp_path / "consistency.png").is_file()
    assert summary["gwff"]["landmarks"] > 100
    # Each fused descriptor is a (weighted) mean of the view features it is compared with.
    assert 0 < summary["gwff"]["median"] < 0.5 and 0 < summary["mean"]["median"] < 0.5


def test_torchrun_shards_merge_to_single_process_outputs(localized, tmp_path):
    """Two gloo processes on the CPU, each localizing half of the queries, give rank 0 the same outputs
    as the single-process run."""
    config_path, lm, run, _, _ = localized
    out = tmp_path / "sharded"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "ulfloc_ns.scripts.localize", "localize", "--load-config", str(config_path), "--landmarks", str(lm),
           "--output-dir", str(out), "--device", "cpu", "--refine-iters", "2", "--refine-long-edge", str(REFINE_LONG_EDGE),
           "--mutual", "--min-inliers", "10"]
    # As many threads per process as the single run had (torchrun would set 1): the same float reductions,
    # so that no near-tie (a top-k keypoint, a RANSAC sample) can go the other way.
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    single, merged = json.loads((run / "results.json").read_text()), json.loads((out / "results.json").read_text())
    assert [r["name"] for r in merged] == [r["name"] for r in single]
    assert [r["success"] for r in merged] == [r["success"] for r in single]
    a, b = read_poses(run / "poses.txt"), read_poses(out / "poses.txt")
    assert list(a) == list(b)
    for name in a:
        assert np.abs(a[name] - b[name]).max() < 1e-5, name
    assert sorted(p.name for p in out.glob("results*")) == ["results.json", "results.jsonl"]
    assert len((out / "results.jsonl").read_text().splitlines()) == len(single)
    s1, s2 = json.loads((run / "summary.json").read_text()), json.loads((out / "summary.json").read_text())
    for stage in ("coarse", "refined"):
        assert s2[stage]["recall"] == s1[stage]["recall"]
        for key in ("median_translation_cm", "median_rotation_deg"):
            assert s2[stage][key] == pytest.approx(s1[stage][key], rel=1e-4)  # from poses equal to 1e-5
