"""Landmarks on the synthetic scene's ground-truth Gaussians (no training needed)."""

import numpy as np
import pytest
import torch

from ulfloc_ns.common.geometry import pose_error
from ulfloc_ns.features import load_extractor
from ulfloc_ns.landmarks.build import LandmarkConfig, build_from_views
from ulfloc_ns.landmarks.fusion import fuse, smallest_axis, view_weights
from ulfloc_ns.landmarks.io import LandmarkFileError, Landmarks
from ulfloc_ns.landmarks.sampling import consensus_select, nearest_keypoint_distance
from ulfloc_ns.landmarks.views import View, visible
from ulfloc_ns.localization.localizer import Localizer, LocalizeConfig

ROOM = 4.0  # the synthetic room is 4 x 4 x 2.5 units


def make_views(scene, ids):
    out = []
    for i in ids:
        img = torch.from_numpy(scene.images[i]).permute(2, 0, 1).float() / 255
        depth = torch.from_numpy(scene.depths[i])
        out.append(View(scene.viewmats[i], scene.K, img, depth, (depth > 0).float()))
    return out


@pytest.fixture(scope="module")
def xfeat():
    return load_extractor("xfeat")


@pytest.fixture(scope="module")
def train_views(synthetic_scene):
    return make_views(synthetic_scene, [i for i in range(len(synthetic_scene.names)) if i not in synthetic_scene.test_ids])


@pytest.fixture(scope="module")
def built(synthetic_scene, train_views, xfeat):
    g = synthetic_scene.gaussians
    cfg = LandmarkConfig(num_landmarks=3000)
    kc = build_from_views(g.means, g.quats, g.scales, train_views, xfeat, cfg)
    rnd = build_from_views(g.means, g.quats, g.scales, train_views, xfeat, LandmarkConfig(num_landmarks=3000, sampling="random"))
    return kc, rnd


def mean_keypoint_distance(points, views, xfeat):
    d = []
    for v in views:
        vis, uv, _ = visible(points, v)
        kp = xfeat.detect_resized(v.image, LandmarkConfig.long_edge).keypoints
        d.append(nearest_keypoint_distance(uv[vis], kp, v.size, 8.0).clamp(max=8.0))
    return float(torch.cat(d).mean())


def test_kc_landmarks_lie_nearer_to_keypoints_than_random(built, train_views, xfeat):
    kc, rnd = built
    assert 500 < len(kc["ids"]) <= 3000 and (kc["votes"] >= 1).all()
    d_kc = mean_keypoint_distance(kc["xyz"], train_views[::4], xfeat)
    d_rnd = mean_keypoint_distance(rnd["xyz"], train_views[::4], xfeat)
    assert d_kc < 0.6 * d_rnd, (d_kc, d_rnd)


def test_consensus_picks_best_voted_neighbour():
    means = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [5, 0, 0], [5.1, 0, 0]])
    votes = torch.tensor([1, 7, 0, 0], dtype=torch.int32)
    ids = consensus_select(means, votes, num_seeds=4, k=2)
    assert ids.tolist() == [0, 1]  # zero-vote Gaussians are never chosen; both voted ones are kept


def test_nearest_keypoint_distance_is_euclidean():
    kp = torch.tensor([[10.5, 10.5], [30.2, 5.7]])
    uv = torch.tensor([[11.2, 10.5], [11.3, 11.3], [30.2, 6.5], [50.0, 50.0]])
    d = nearest_keypoint_distance(uv, kp, (64, 64), 1.0)
    assert torch.allclose(d[:3], torch.tensor([0.7, (0.8**2 * 2) ** 0.5, 0.8]), atol=1e-5)
    assert torch.isinf(d[3])


def test_occluded_views_contribute_nothing(synthetic_scene, train_views):
    g = synthetic_scene.gaussians
    # A wall Gaussian some view sees, and another view where it projects into the image behind a box.
    for gid in torch.randperm(len(g.means), generator=torch.Generator().manual_seed(0))[:4000]:
        p = g.means[gid : gid + 1]
        seen, hidden = [], []
        for k, v in enumerate(train_views):
            vis, uv, z = visible(p, v)
            u = uv[0].long()
            inside = z[0] > 0 and 0 <= u[0] < v.size[0] and 0 <= u[1] < v.size[1]
            if vis[0]:
                seen.append(k)
            elif inside and v.depth[u[1], u[0]] < 0.7 * z[0]:
                hidden.append(k)
        if seen and hidden:
            break
    else:
        pytest.fail("no partly occluded Gaussian found")
    views = [train_views[seen[0]], train_views[hidden[0]]]
    maps = [torch.tensor([1.0, 0, 0])[:, None, None].expand(3, 4, 4), torch.tensor([0, 1.0, 0])[:, None, None].expand(3, 4, 4)]
    desc, _, count = fuse(p, g.normals[gid : gid + 1], zip(views, maps))
    assert count.item() == 1 and torch.allclose(desc[0], torch.tensor([1.0, 0, 0]))


def test_fusion_weights_are_abs_normal_dot_direction(synthetic_scene, train_views):
    g = synthetic_scene.gaussians
    v = train_views[3]
    vis, _, _ = visible(g.means, v)
    ids = torch.nonzero(vis).squeeze(-1)[:200]
    n = smallest_axis(g.quats[ids], g.scales[ids])
    assert torch.allclose(n.abs(), g.normals[ids].abs(), atol=1e-5)
    dense = torch.ones(4, 8, 8)
    _, wsum, _ = fuse(g.means[ids], n, [(v, dense)])
    d = v.centre[None] - g.means[ids]
    expected = ((n * d).sum(-1) / d.norm(dim=-1)).abs()
    assert torch.allclose(wsum, expected, atol=1e-5)
    assert torch.allclose(view_weights(g.means[ids], -n, v.centre), expected, atol=1e-5)


def test_fused_descriptors_match_held_out_views(synthetic_scene, built, xfeat):
    kc, _ = built
    hits, total = 0, 0
    for v in make_views(synthetic_scene, synthetic_scene.test_ids):
        vis, uv, _ = visible(kc["xyz"], v)
        dense = xfeat.dense_resized(v.image, LandmarkConfig.long_edge)  # [D,h,w]
        D, h, w = dense.shape
        sim = kc["descriptors"][vis] @ dense.reshape(D, -1)  # [L,h*w]
        best = sim.argmax(-1)
        cell = torch.stack([(best % w + 0.5) * v.size[0] / w, (best // w + 0.5) * v.size[1] / h], -1)
        hits += int(((cell - uv[vis]).abs().max(-1).values <= v.size[0] / w).sum())
        total += int(vis.sum())
    rate = hits / total
    print(f"held-out descriptor hit rate: {rate:.3f} over {total} landmark observations")
    assert total > 300 and rate > 0.6, rate


def test_kc_landmarks_give_accurate_coarse_poses(synthetic_scene, built, xfeat):
    """The coarse stage on exact geometry (landmarks from the true Gaussians): median pose errors over
    the held-out views below 1 degree and 2 % of the room."""
    kc, _ = built
    lm = Landmarks(kc["xyz"], kc["descriptors"], kc["votes"], kc["views"], kc["ids"],
                   {"features": "xfeat", "long_edge": LandmarkConfig.long_edge})
    coarse_only = LocalizeConfig(mutual=True, min_inliers=10)
    coarse_only.refine.iters = coarse_only.refine.align.rounds = 0
    loc = Localizer(lm, xfeat, coarse_only)
    errors = []
    for v, i in zip(make_views(synthetic_scene, synthetic_scene.test_ids), synthetic_scene.test_ids):
        pose = loc.coarse(v.image, v.K.double().numpy()).pose
        errors.append((np.inf, 180.0) if pose is None else pose_error(pose, synthetic_scene.viewmats[i].double().numpy()))
    t, r = np.median(np.array(errors), axis=0)
    print(f"coarse on true Gaussians: median {t:.4f} units, {r:.3f} deg; per view {errors}")
    assert r < 1.0 and t < 0.02 * ROOM, errors


def test_landmark_file_round_trip_and_errors(built, tmp_path):
    kc, _ = built
    lm = Landmarks(kc["xyz"], kc["descriptors"], kc["votes"], kc["views"], kc["ids"], {"features": "xfeat"})
    lm.save(tmp_path / "lm.pt")
    back = Landmarks.load(tmp_path / "lm.pt")
    assert torch.equal(back.descriptors, lm.descriptors) and back.info["features"] == "xfeat"
    assert not list(tmp_path.glob(".tmp-*"))
    with pytest.raises(LandmarkFileError, match="no such landmark file"):
        Landmarks.load(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(LandmarkFileError, match="junk.pt: not a landmark file"):
        Landmarks.load(tmp_path / "junk.pt")
