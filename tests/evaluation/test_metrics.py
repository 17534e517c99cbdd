"""Pose errors, recalls with failures, and the hloc pose file."""

import numpy as np
import pytest

from ulfloc_ns.common.geometry import pose_error, qvec_to_rotmat
from ulfloc_ns.common.poses import PoseFileError, read_poses, write_poses
from ulfloc_ns.common.results import dumps
from ulfloc_ns.evaluation.metrics import THRESHOLDS, summarize


def test_pose_error_and_recall_count_failures_as_misses():
    T = np.eye(4)
    T2 = np.eye(4)
    T2[:3, :3] = qvec_to_rotmat([np.cos(np.radians(1)), 0, 0, np.sin(np.radians(1))])  # 2 deg about z
    T2[:3, 3] = -T2[:3, :3] @ np.array([0.03, 0, 0])  # centre moved by 3 cm
    t, r = pose_error(T2, T)
    assert t == pytest.approx(0.03) and r == pytest.approx(2.0)
    s = summarize([(t, r), (0.001, 0.1), None, None, None], THRESHOLDS["indoor"])
    assert s["failed"] == 3 and s["recall"] == {"5cm/5deg": 0.4, "2cm/2deg": 0.2, "1cm/1deg": 0.2}
    assert '"median_rotation": null' in dumps(s)  # 3 of 5 failed: the median is no number, and JSON stays strict
    s = summarize([(t, r), (0.001, 0.1), None], THRESHOLDS["indoor"])
    assert s["median_rotation"] == pytest.approx(2.0) and s["median_translation"] == pytest.approx(3.0)


def test_pose_file_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    poses = {}
    for name in ("seq-01/frame-000000.color.png", "b.jpg"):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = qvec_to_rotmat(rng.normal(size=4)), rng.normal(size=3)
        poses[name] = T
    write_poses(tmp_path / "poses.txt", poses)
    back = read_poses(tmp_path / "poses.txt")
    assert list(back) == list(poses) and all(np.abs(back[k] - poses[k]).max() < 1e-9 for k in poses)
    (tmp_path / "bad.txt").write_text("a 1 0 0 0 0 0 0\nb 1 0 0\n")
    with pytest.raises(PoseFileError, match=r"bad.txt:2: expected 'name qw qx qy qz tx ty tz'"):
        read_poses(tmp_path / "bad.txt")
