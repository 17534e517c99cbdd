"""The pycolmap peer on the synthetic scene: a known-pose SIFT map and absolute-pose localization."""

import numpy as np

from ulfloc_ns.dataparsers.posed_colmap import PosedColmapDataParserConfig
from ulfloc_ns.evaluation.colmap_peer import run_peer
from ulfloc_ns.localization.queries import split_queries


def test_peer_localizes_with_known_pose_map(synthetic_root, tmp_path):
    dp = PosedColmapDataParserConfig(data=synthetic_root, cache_dir=tmp_path / "cache").setup()
    train = split_queries(dp.get_dataparser_outputs("train"))
    queries = split_queries(dp.get_dataparser_outputs("test"))
    out = run_peer(train, queries, tmp_path / "peer")
    assert out["points3D"] > 30 and out["map_images"] == len(train)
    results = out["results"]
    assert [r.name for r in results] == [q.name for q in queries]
    ok = [r for r in results if r.success]
    # 160x120 images give SIFT only a few dozen features each: some queries fail, each with its reason.
    assert all(r.failure and r.failure_kind and r.pose_w2c is None for r in results if not r.success)
    assert any(r.error[0] < 0.05 and r.error[1] < 2.0 for r in ok)
    for r in ok:  # the pose is in the dataset frame: its error agrees with the ground truth it carries (to
        # 1e-6: the split's poses went through float32, so -R^T t and the inverse differ by ~1e-7)
        assert abs(np.linalg.norm(np.linalg.inv(r.pose_w2c)[:3, 3] - np.linalg.inv(r.gt_w2c)[:3, 3]) - r.error[0]) < 1e-6
