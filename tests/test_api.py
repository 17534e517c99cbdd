"""The Python API of the README: a localizer from a run folder, one image in, a typed result out."""

import json

import numpy as np
import pytest

import ulfloc_ns
from ulfloc_ns.common.geometry import pose_error
from ulfloc_ns.common.images import read_image


def test_localize_one_image_from_a_run(localized, synthetic_root):
    config, lm, run, _, command = localized
    loc = ulfloc_ns.Localizer.from_run(config, landmarks=lm, settings=command.settings, device="cpu")
    results = {r["name"]: r for r in json.loads((run / "results.json").read_text())}
    name = next(n for n, r in results.items() if r["success"])
    gt = np.array(results[name]["gt_w2c"])
    line = " ".join((synthetic_root / "sparse" / "0" / "cameras.txt").read_text().split()[1:])  # PINHOLE W H fx fy cx cy

    from_file = loc.localize(synthetic_root / "images" / name, line)
    assert isinstance(from_file, ulfloc_ns.QueryResult) and from_file.success, from_file.failure
    # The CLI's pose for the same image and settings, and near the truth: one query of the 500-step test
    # map may sit 1-2 deg off (direct alignment drifting into a flaw of the map, #12; seen at 1.05 deg).
    assert np.allclose(from_file.pose_w2c, results[name]["pose_w2c"], rtol=1e-6, atol=1e-8)
    t, r = pose_error(from_file.pose_w2c, gt)
    assert t < 0.08 and r < 2.0 and from_file.timing_s["total"] > 0 and from_file.stages["coarse"]["inliers"] >= 10

    pixels = read_image(synthetic_root / "images" / name)
    from_array = loc.localize(pixels, ulfloc_ns.Camera.from_hloc(line), name=name)
    assert from_array.success and np.allclose(from_array.pose_w2c, from_file.pose_w2c, atol=1e-6)

    bad = loc.localize(pixels, "PINHOLE 160 120 -5 -5 80 60")
    assert not bad.success and bad.failure_kind == "input" and "focal lengths must be positive" in bad.failure
    small = loc.localize(pixels[:60], line)
    assert not small.success and "the image is 160x60" in small.failure


def test_a_run_without_its_training_images_localizes_without_the_last_stage(localized, synthetic_root, tmp_path):
    """The run folder moved to a machine without the dataset: the reference-view refinement (it reads the
    training images) is left out with a warning, and queries still get render-and-match's poses."""
    from ulfloc_ns.loading import load_map

    config, lm, _, _, command = localized
    with pytest.warns(UserWarning, match="no reference-view refinement.*the data folder does not exist"):
        loc = ulfloc_ns.Localizer.from_map(load_map(config, "cpu", data=tmp_path / "gone"), lm, command.settings)
    line = " ".join((synthetic_root / "sparse" / "0" / "cameras.txt").read_text().split()[1:])
    result = loc.localize(synthetic_root / "images" / "frame_0005.png", line)
    assert result.success and "align" in result.stages and "references" not in result.stages


def test_a_stream_of_frames_gets_the_single_image_results_in_order(localized, synthetic_root):
    """A camera's frames as arrays through the pipelined loop: each result is `localize`'s for that frame,
    in the stream's order, named by position; a bad frame fails in its place and the stream goes on."""
    config, lm, run, _, command = localized
    loc = ulfloc_ns.Localizer.from_run(config, landmarks=lm, settings=command.settings, device="cpu")
    results = {r["name"]: r for r in json.loads((run / "results.json").read_text())}
    names = [n for n, r in results.items() if r["success"]][:3]
    line = " ".join((synthetic_root / "sparse" / "0" / "cameras.txt").read_text().split()[1:])
    frames = [read_image(synthetic_root / "images" / n) for n in names]
    stream = (f for f in frames[:2] + [frames[0][:60]] + frames[2:])  # a generator, as a camera gives frames
    out = list(loc.localize_stream(stream, line, workers=2, read_ahead=1))
    assert [r.name for r in out] == ["000000", "000001", "000002", "000003"]
    assert not out[2].success and "the image is 160x60" in out[2].failure
    for r, n in zip(out[:2] + out[3:], names):
        assert r.success and np.allclose(r.pose_w2c, results[n]["pose_w2c"], rtol=1e-6, atol=1e-8), n

    first = next(iter(loc.localize_stream(iter(frames), line, workers=1, read_ahead=0)))
    assert first.success and np.allclose(first.pose_w2c, results[names[0]]["pose_w2c"], rtol=1e-6, atol=1e-8)
