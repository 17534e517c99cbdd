"""Pictures: the error curves need ground truth, the consistency histogram's axis fits its data."""

import numpy as np

from ulfloc_ns.common.results import QueryResult
from ulfloc_ns.evaluation.plots import consistency_histogram, error_curve


def _pose(t):
    T = np.eye(4)
    T[:3, 3] = t
    return T


def test_error_curve_needs_ground_truth(tmp_path):
    no_gt = [QueryResult("a", True, pose_w2c=_pose([0, 0, 0]))]
    assert not error_curve(no_gt, tmp_path / "none.png") and not (tmp_path / "none.png").exists()
    gt = [QueryResult(n, True, pose_w2c=_pose([0.01 * i, 0, 0]), coarse_w2c=_pose([0.03 * i, 0, 0]), gt_w2c=np.eye(4))
          for i, n in enumerate("abc", 1)] + [QueryResult.failed("d", "coarse", "no", gt_w2c=np.eye(4))]
    assert error_curve(gt, tmp_path / "curve.png") and (tmp_path / "curve.png").stat().st_size > 1000


def test_consistency_axis_fits_the_data(tmp_path):
    rng = np.random.default_rng(0)
    values = {"gwff": rng.uniform(0.05, 0.2, 500), "mean": np.append(rng.uniform(0.1, 0.3, 500), np.nan)}
    hi = consistency_histogram(values, tmp_path / "h.png")
    assert 0.3 <= hi < 0.35 and (tmp_path / "h.png").is_file()
