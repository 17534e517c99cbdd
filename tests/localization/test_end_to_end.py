"""The whole pipeline on the synthetic scene: trained map -> landmarks -> localization -> evaluation."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from ulfloc_ns.common.geometry import pose_error
from ulfloc_ns.common.poses import read_poses
from ulfloc_ns.features import load_extractor
from ulfloc_ns.landmarks.io import Landmarks
from ulfloc_ns.loading import load_map
from ulfloc_ns.localization.localizer import Localizer, LocalizeConfig
from ulfloc_ns.localization.queries import split_queries
from ulfloc_ns.localization.refine import RefineConfig
from ulfloc_ns.scripts.localize import Consistency, Evaluate
from ulfloc_ns.synthetic import SyntheticConfig, generate

from ..conftest import REFINE_LONG_EDGE

SCENE_SIZE = 4.0  # the synthetic room is 4 x 4 x 2.5 units


def test_coarse_then_refined_accuracy(localized):
    _, _, run, summary, _ = localized
    coarse, final = summary["coarse"], summary["final"]
    print(json.dumps(summary, indent=1))
    assert summary["num_localized"] >= 7, summary["failures"]
    for stage in (coarse, final):
        assert stage["median_rotation"] < 1.0 and stage["median_translation"] / 100 < 0.02 * SCENE_SIZE
    # Refinement improves on the coarse pose: in translation and in the share within 1 cm / 1 deg. Both
    # stages' median rotations lie within a query pixel (0.44 deg at 160x120) of the truth, where the
    # median of 8 queries swings with the machine the map was trained on (0.43 -> 0.23 deg on one,
    # 0.26 -> 0.32 on another), so rotation is held to staying within a pixel of the coarse pose.
    assert final["median_translation"] < coarse["median_translation"]
    assert final["recall"]["1cm/1deg"] > coarse["recall"]["1cm/1deg"]
    pixel_deg = np.degrees(1 / SyntheticConfig().focal)
    assert final["median_rotation"] < coarse["median_rotation"] + pixel_deg
    pictures = sorted((run / "pictures").glob("frame_*.png"))
    assert (run / "pictures" / "error_curve.png").is_file() and len(pictures) >= 6
    assert all(p.name.count(".") == 1 for p in pictures)  # frame_0000.png, not frame_0000.png.png


def test_refinement_recovers_perturbed_poses(localized):
    """From every query's true pose turned by 2 degrees and moved by 5 cm, two render-and-match rounds
    on the trained map come back to well under both."""
    config_path, lm, _, _, _ = localized
    tm = load_map(config_path, "cpu")
    cfg = LocalizeConfig(min_inliers=10, refine=RefineConfig(iters=2, long_edge=REFINE_LONG_EDGE, min_inliers=10))
    loc = Localizer(Landmarks.load(lm), load_extractor("xfeat"), cfg, tm.model, tm.frame)
    rng = np.random.default_rng(0)
    errors = []
    for q in split_queries(tm.split_outputs("test")):
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        nudge = np.eye(4)
        nudge[:3, :3] = cv2.Rodrigues(np.radians(2.0) * axis / np.linalg.norm(axis))[0]
        nudge[:3, 3] = 0.05 * shift / np.linalg.norm(shift)
        img, K = q.load()
        image = torch.from_numpy(img).permute(2, 0, 1).float() / 255
        pose, _, failure = loc.refiner.refine(nudge @ q.gt_w2c, image, img, K)
        assert failure is None
        errors.append(pose_error(pose, q.gt_w2c))
    t, r = np.median(np.array(errors), axis=0)
    print(f"refined from 5 cm / 2 deg off: median {100 * t:.2f} cm, {r:.2f} deg; {errors}")
    assert t < 0.025 and r < 1.0, errors


def test_outputs_round_trip_and_resume(localized, monkeypatch):
    config_path, lm, run, summary, loc = localized
    results = json.loads((run / "results.json").read_text())
    poses = read_poses(run / "poses.txt")
    ok = [r for r in results if r["success"]]
    assert set(poses) == {r["name"] for r in ok}
    for r in ok:
        assert np.abs(poses[r["name"]] - np.array(r["pose_w2c"])).max() < 1e-9
        assert {"coarse", "render_and_match", "references"} <= set(r["stages"])
        references = r["stages"]["references"]
        assert len(references["views"]) == 5 and references["stopped"]
        # direct alignment only where the reference views did not replace the matched pose
        first = references.get("before_align", references)
        assert ("align" in r["stages"]) == ("before_align" in references) == (not first["replaced"])
    assert all(r["failure"] and r["failure_kind"] for r in results if not r["success"])  # failures say why, no pose
    run_json = json.loads((run / "run.json").read_text())
    assert run_json["settings"]["refine"]["iters"] == RefineConfig().iters and len(run_json["landmarks"]["sha256"]) == 64
    lines = (run / "results.jsonl").read_text().splitlines()
    # As on a GPU, where enough queries would start processes, --processes's default counts the queries
    # left: none when resuming a finished run.
    asked = []
    monkeypatch.setattr("ulfloc_ns.localization.distributed.default_processes",
                        lambda n, device: asked.append(n) or (4 if n >= 500 else 1))
    again = loc.main()  # resumes: nothing is recomputed
    assert asked == [500, 0] and (run / "results.jsonl").read_text().splitlines() == lines
    assert again["final"] == summary["final"]
    ev = Evaluate(run / "poses.txt", load_config=config_path).main()
    assert (run / "evaluation.json").is_file() and json.loads((run / "summary.json").read_text())["final"] == summary["final"]
    assert ev["final"]["median_translation"] == pytest.approx(summary["final"]["median_translation"])


def test_feature_consistency_diagnostic(localized, tmp_path):
    config_path, lm, _, _, _ = localized
    summary = Consistency(config_path, tmp_path, landmarks=lm, device="cpu").main()
    assert (tmp_path / "consistency.png").is_file()
    assert summary["gwff"]["landmarks"] > 100
    # Each fused descriptor is a (weighted) mean of the view features it is compared with.
    assert 0 < summary["gwff"]["median"] < 0.5 and 0 < summary["mean"]["median"] < 0.5


@pytest.mark.parametrize("launcher", ["torchrun", "processes"])
def test_shards_merge_to_single_process_outputs(localized, tmp_path, launcher):
    """Two gloo processes on the CPU, each localizing half of the queries, give rank 0 the same outputs
    as the single-process run: launched by torchrun, or by `--processes 2`."""
    config_path, lm, run, _, _ = localized
    out = tmp_path / "sharded"
    args = ["-m", "ulfloc_ns.scripts.localize", "localize", "--load-config", str(config_path), "--landmarks", str(lm),
            "--output-dir", str(out), "--device", "cpu", "--refine.long-edge", str(REFINE_LONG_EDGE),
            "--refine.min-inliers", "10", "--mutual", "--min-inliers", "10"]
    # As many threads per process as the single run had (torchrun would set 1; --processes shares the
    # parent's out): the same float reductions, so that no near-tie (a top-k keypoint, a RANSAC sample)
    # can go the other way.
    threads = torch.get_num_threads()
    if launcher == "torchrun":
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", *args]
    else:
        cmd, threads = [sys.executable, *args, "--processes", "2"], 2 * threads
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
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
    for stage in ("coarse", "final"):
        assert s2[stage]["recall"] == s1[stage]["recall"]
        for key in ("median_translation", "median_rotation"):
            assert s2[stage][key] == pytest.approx(s1[stage][key], rel=1e-4)  # from poses equal to 1e-5


@pytest.mark.parametrize("references", [False, True])
def test_another_scene_fails_without_render_and_match(localized, references):
    """Without render-and-match no render checks a coarse pose: photos of another room (the generator's
    seed 1), whose RANSAC still finds a few dozen inliers among the wrong matches, fail on the inlier
    fraction, where the map's own queries pass. With the reference views (the fast path) and an inlier
    fraction that no query reaches, the map's queries pass on the reference views' PnP instead, and the
    other room's photos, which the training views do not see, still fail."""
    config_path, lm, _, _, _ = localized
    cfg = LocalizeConfig(min_inliers=10, mutual=True, refine=RefineConfig(iters=0),
                         min_inlier_ratio=1.0 if references else 0.1)
    cfg.refine.align.rounds = 0
    if not references:
        cfg.refine.references.views = 0
    tm = load_map(config_path, "cpu")
    loc = Localizer.from_map(tm, lm, cfg)
    own = [loc.localize(q) for q in split_queries(tm.split_outputs("test"))]
    other = generate(SyntheticConfig(seed=1, num_views=8, test_every=1))
    fx, fy, cx, cy = other.K[0, 0], other.K[1, 1], other.K[0, 2], other.K[1, 2]
    camera = f"PINHOLE {other.width} {other.height} {fx} {fy} {cx} {cy}"
    foreign = [loc.localize(image, camera) for image in other.images]
    print("own:", [r.stages for r in own], "other room:", [(r.failure, r.stages) for r in foreign])
    assert sum(r.success for r in own) >= 7
    assert not any(r.success for r in foreign) and all(r.failure_kind in ("support", "coarse") for r in foreign)
    if references:
        assert any("the reference views' PnP finds" in r.failure for r in foreign)


def test_images_of_nothing_fail_with_refinement(localized):
    """Blurred noise, with the fixture run's settings (ns-localize's refinement at 320 px): whatever the
    coarse stage finds, no render of the map supports it. With 10 inliers enough for a render-and-match
    round, as this fixture had, seed 1 at sigma 3 was reported (10 of 20 or 22 correspondences)."""
    config_path, lm, run, _, loc_cmd = localized
    tm = load_map(config_path, "cpu")
    loc = Localizer.from_map(tm, lm, loc_cmd.settings)
    K = split_queries(tm.split_outputs("test"))[0].K
    camera = f"PINHOLE 160 120 {K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}"
    results = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        for sigma in (1.5, 2, 3):
            results.append(loc.localize(cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), (0, 0), sigma), camera))
    rounds = [r["stages"]["render_and_match"]["rounds"] for r in json.load(open(run / "results.json")) if r["success"]]
    print("the map's queries, per round (correspondences, inliers, agreeing with the previous pose):",
          [[(x["correspondences"], x["inliers"], x["previous_pose_inliers"]) for x in q] for q in rounds])
    print("noise:", [(r.failure_kind, r.failure) for r in results])
    assert not any(r.success for r in results)


def test_coarse_then_reference_view_refinement_alone(localized):
    """Render-and-match and direct alignment off (the fast setting for a CPU): the reference-view
    refinement starts from the coarse pose and improves on it."""
    config_path, lm, _, _, _ = localized
    cfg = LocalizeConfig(min_inliers=10, mutual=True, refine=RefineConfig(iters=0))
    cfg.refine.align.rounds = 0
    tm = load_map(config_path, "cpu")
    loc = Localizer.from_map(tm, lm, cfg)
    errors, coarse = [], []
    for q in split_queries(tm.split_outputs("test")):
        r = loc.localize(q)
        if r.success:
            assert set(r.stages) == {"coarse", "references"} and r.stages["references"]["stopped"]
            errors.append(r.error)
            coarse.append(r.error_coarse)
    assert len(errors) >= 7
    t, rot = np.median(np.array(errors), axis=0)
    t0, rot0 = np.median(np.array(coarse), axis=0)
    print(f"coarse {100 * t0:.2f} cm / {rot0:.3f} deg -> reference views {100 * t:.2f} cm / {rot:.3f} deg")
    assert t < 0.6 * t0 and rot < 0.8 * rot0


@pytest.mark.parametrize("long_edge, passes", [(640, 2), (REFINE_LONG_EDGE, 3)])
def test_render_and_match_reuses_the_detection_grid(localized, long_edge, passes):
    """A 160x120 query is detected at the landmarks' 640-px long edge: at a working size of 640x480
    render-and-match reuses the detection's grid (one more network pass, for the render), at 320x256 it
    runs the network on the resized query too. (Without the reference views nothing would confirm a
    render's weaker support: this test counts network passes, not evidence.)"""
    config_path, lm, _, _, _ = localized
    cfg = LocalizeConfig(min_inliers=10, mutual=True, refine=RefineConfig(iters=1, long_edge=long_edge, unconfirmed_ratio=0.0))
    cfg.refine.align.rounds = cfg.refine.references.views = 0
    tm = load_map(config_path, "cpu")
    loc = Localizer.from_map(tm, lm, cfg)
    sizes = []
    network = loc.extractor._network
    loc.extractor._network = lambda images: sizes.append(tuple(images.shape[-2:])) or network(images)
    r = loc.localize(split_queries(tm.split_outputs("test"))[0])
    assert r.success and len(r.stages["render_and_match"]["rounds"]) == 1
    assert len(sizes) == passes and sizes[0] == (480, 640)


def test_direct_alignment_shares_render_and_match_s_renders(localized):
    """With both stages at a 160-px long edge, render-and-match works at 160x128 (sides in multiples of 32)
    and direct alignment at that size too, not the query's 160x120: the coarse pose is rendered once
    (without the reference views, and so without their confirmation)."""
    config_path, lm, _, _, _ = localized
    cfg = LocalizeConfig(min_inliers=10, mutual=True, refine=RefineConfig(iters=1, long_edge=160, unconfirmed_ratio=0.0))
    cfg.refine.align.long_edge, cfg.refine.align.rounds, cfg.refine.references.views = 160, 1, 0
    tm = load_map(config_path, "cpu")
    loc = Localizer.from_map(tm, lm, cfg)
    renders = []
    render = tm.model.render
    tm.model.render = lambda view, K, W, H, *a: renders.append((view.numpy().tobytes(), W, H)) or render(view, K, W, H, *a)
    r = loc.localize(split_queries(tm.split_outputs("test"))[0])
    assert r.success and "align" in r.stages
    assert {(W, H) for _, W, H in renders} == {(160, 128)} and len(set(renders)) == len(renders) >= 2


def test_direct_alignment_only_where_the_reference_views_keep_the_pose(localized):
    """Where the reference-view stage replaces render-and-match's pose, direct alignment is skipped (unless
    `align.when` is "always"); where it cannot (here: more inliers needed than there are points), alignment
    runs, the stage runs again from the aligned pose, and the pose is the one refined without reference views.
    The render's support is taken alone here: with those inliers out of reach nothing could confirm it."""
    config_path, lm, _, _, _ = localized
    cfg = LocalizeConfig(min_inliers=10, mutual=True, refine=RefineConfig(iters=1, long_edge=160, unconfirmed_ratio=0.0))
    cfg.refine.align.long_edge, cfg.refine.align.rounds = 160, 1
    tm = load_map(config_path, "cpu")
    query = split_queries(tm.split_outputs("test"))[0]
    r = Localizer.from_map(tm, lm, cfg).localize(query)
    assert r.success and "align" not in r.stages and r.stages["references"]["replaced"]
    cfg.refine.align.when = "always"  # the other order: alignment, then the reference views once
    always = Localizer.from_map(tm, lm, cfg).localize(query)
    assert always.success and "align" in always.stages and "before_align" not in always.stages["references"]
    cfg.refine.align.when = "fallback"
    cfg.refine.references.min_inliers = 10**6
    kept = Localizer.from_map(tm, lm, cfg).localize(query)
    references = kept.stages["references"]
    assert kept.success and "align" in kept.stages and not references["replaced"] and not references["before_align"]["replaced"]
    # alignment that keeps the pose the first try started from: that try's result is reused, not repeated
    loc = Localizer.from_map(tm, lm, cfg)
    tries, refine = [], loc.refiner.references.refine
    loc.refiner.references.refine = lambda *a: tries.append(a[0]) or refine(*a)
    loc.refiner.align = lambda image, K, poses, renders: (poses[-1], {"stopped": "kept"})
    same = loc.localize(query)
    assert len(tries) == 1 and same.stages["references"]["reused"] and not same.stages["references"]["replaced"]
    cfg.refine.references.views = 0
    without = Localizer.from_map(tm, lm, cfg).localize(query)
    assert "align" in without.stages and np.array_equal(kept.pose_w2c, without.pose_w2c)
