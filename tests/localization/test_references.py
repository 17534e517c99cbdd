"""The last refinement stage: points triangulated in training views, PnP on them, its convergence
rule, and the pixel convention of its SIFT keypoints."""

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from ulfloc_ns.common.geometry import pose_error
from ulfloc_ns.localization.references import (ReferenceConfig, References, ViewMatches, ratio_matches, sift, solve,
                                               triangulate)

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
W, H = 320, 240


def camera(centre, yaw_deg: float = 0.0) -> np.ndarray:
    """w2c [4,4] of a camera at `centre` looking along +z, turned by `yaw_deg` about y."""
    R = cv2.Rodrigues(np.array([0.0, np.radians(yaw_deg), 0.0]))[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ np.asarray(centre, float)
    return T


def project(w2c: np.ndarray, X: np.ndarray) -> np.ndarray:
    cam = X @ w2c[:3, :3].T + w2c[:3, 3]
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:]


def scene(rng: np.random.Generator, outliers: float = 0.1, points: int = 400):
    """A query and four training views on one line (a camera path, where epipolar constraints alone leave
    the position along the line open), the true points and exact matches with some outliers."""
    gt = camera([0.35, 0.0, 0.0], 3.0)
    refs = np.stack([camera([x, 0.0, 0.0], 2.0 * x) for x in (-0.4, 0.1, 0.6, 1.0)])
    X = rng.uniform([-2, -1.5, 3], [2, 1.5, 6], (points, 3))
    xq, xr, ref = [], [], []
    for j, T in enumerate(refs):
        a, b = project(gt, X), project(T, X)
        bad = rng.random(len(X)) < outliers
        b[bad] = rng.uniform([0, 0], [W, H], (bad.sum(), 2))
        xq.append(a)
        xr.append(b)
        ref.append(np.full(len(X), j))
    views = ViewMatches(np.concatenate(xq), np.concatenate(xr), np.concatenate(ref), refs, np.stack([K] * 4),
                        ["a", "b", "c", "d"])
    return gt, views, X


def nudge(T: np.ndarray, deg: float, shift) -> np.ndarray:
    D = np.eye(4)
    D[:3, :3], D[:3, 3] = cv2.Rodrigues(np.radians(deg) * np.array([0.3, -0.8, 0.5]))[0], shift
    return D @ T


def test_triangulated_points_are_the_true_ones_and_outliers_drop_out():
    gt, views, X = scene(np.random.default_rng(0))
    xq, P, err = triangulate(views, min_angle=1.0)
    xq, P = xq[err < 1.0], P[err < 1.0]
    truth = {tuple(np.round(x, 6)): p for x, p in zip(project(gt, X), X)}
    assert len(P) > 0.5 * len(X)  # a point with one random match of four drops out whole
    assert max(np.abs(truth[tuple(np.round(x, 6))] - p).max() for x, p in zip(xq, P)) < 1e-9
    # Seen from a single view, or under less than the smallest angle, no point is made.
    assert (triangulate(views, min_angle=30.0)[2] < 1.0).sum() == 0


def test_solve_reaches_the_true_pose_with_collinear_views():
    """Exact matches with views on one line (where epipolar constraints leave the position along it open):
    the triangulated points fix it, and PnP lands on the true pose."""
    gt, views, _ = scene(np.random.default_rng(1), outliers=0.0)
    pose, stats = solve(nudge(gt, 0.5, [0.02, -0.01, 0.03]), K, W, H, views, ReferenceConfig())
    assert stats["stopped"] == "converged" and stats["points"] == 400, stats
    assert max(pose_error(pose, gt)) < 1e-6, pose_error(pose, gt)


def test_solve_with_outliers_and_noise():
    """10 % random matches and 0.3-px noise on the query's keypoints: within 5 mm (at 3-6 m) and 0.05 deg."""
    rng = np.random.default_rng(1)
    gt, views, _ = scene(rng)
    views.xq += np.tile(rng.normal(scale=0.3, size=(400, 2)), (4, 1))  # a keypoint's matches share its noise
    pose, stats = solve(nudge(gt, 0.5, [0.02, -0.01, 0.03]), K, W, H, views, ReferenceConfig())
    t, r = pose_error(pose, gt)
    assert stats["stopped"] == "converged" and t < 5e-3 and r < 0.05, (t, r, stats)


def test_the_bound_on_triangulation_error_loosens_until_enough_points_pass():
    """0.8-px noise on the training views' keypoints: the tightest bound (0.5 px at this size) keeps 17
    points, too few for a pose; the defaults loosen it until 100 pass and land within 5 mm / 0.1 deg."""
    rng = np.random.default_rng(2)
    gt, views, _ = scene(rng, outliers=0.0)
    views.xr += rng.normal(scale=0.8, size=views.xr.shape)
    start = nudge(gt, 0.5, [0.02, -0.01, 0.03])
    pose, stats = solve(start, K, W, H, views, ReferenceConfig(min_points=0))
    assert stats["triangulation_error"] == 1.0 and np.array_equal(pose, start), stats
    pose, stats = solve(start, K, W, H, views, ReferenceConfig())
    t, r = pose_error(pose, gt)
    assert stats["triangulation_error"] == 2.0 and stats["points"] >= 100 and t < 5e-3 and r < 0.1, (t, r, stats)


def test_a_start_that_fits_the_held_out_points_better_stays():
    """Started at the truth with noisy query keypoints, PnP cannot fit the held-out points better than
    the truth does: the pose stays."""
    rng = np.random.default_rng(5)
    gt, views, _ = scene(rng, outliers=0.0, points=60)
    views.xq += np.tile(rng.normal(scale=0.5, size=(60, 2)), (4, 1))
    pose, stats = solve(gt, K, W, H, views, ReferenceConfig(reproj=2.0))
    assert stats["stopped"].startswith("undone") and np.array_equal(pose, gt), stats


def test_too_few_points_leave_the_pose():
    gt, views, _ = scene(np.random.default_rng(3))
    one = ViewMatches(views.xq[views.ref == 0], views.xr[views.ref == 0], views.ref[views.ref == 0], views.poses,
                      views.Ks, views.names)
    pose, stats = solve(nudge(gt, 0.5, [0, 0, 0]), K, W, H, one, ReferenceConfig())
    assert np.array_equal(pose, nudge(gt, 0.5, [0, 0, 0])) and stats["stopped"].startswith("0 triangulated points")


def test_sift_keypoints_follow_the_image_at_any_working_size():
    """An image and the same image moved 5 px right: matched keypoints are 5 px apart in the images'
    own pixels, whether SIFT runs enlarged (2x) or shrunk (0.75x)."""
    rng = np.random.default_rng(4)
    big = cv2.GaussianBlur((rng.random((300, 420)) * 255).astype(np.uint8), (0, 0), 2.0)
    big = np.repeat(big[..., None], 3, axis=2)
    a, b = big[30:270, 20:340], big[30:270, 15:335]  # b's pixel x is a's x + 5
    for long_edge in (640, 240):
        xa, da = sift(np.ascontiguousarray(a), long_edge, 2048)
        xb, db = sift(np.ascontiguousarray(b), long_edge, 2048)
        ((ia, ib),) = ratio_matches(da, db[None], [len(db)], 0.8)
        shift = xb[ib] - xa[ia]
        assert len(ia) > 50
        assert np.allclose(np.median(shift, axis=0), [5.0, 0.0], atol=0.05), (long_edge, np.median(shift, axis=0))


def test_the_query_focal_length_is_refitted_on_the_points():
    """A wrong focal length in the query's camera: the points triangulated in the training views (which
    do not use it) fit the true one, many standard errors away from the wrong one."""
    rng = np.random.default_rng(3)
    gt, views, _ = scene(rng)
    noise = rng.normal(0.0, 0.5, (len(views.xq) // 4, 2))  # half a pixel on each query keypoint (seen by 4 views)
    views = replace(views, xq=views.xq + np.tile(noise, (4, 1)))
    start = nudge(gt, 0.5, [0.02, -0.01, 0.03])
    _, stats = solve(start, K, W, H, views, ReferenceConfig())
    assert abs(stats["focal_ratio"] - 1.0) < 0.002 and stats["focal_gain"] < 1.01
    assert abs(stats["focal_ratio"] - 1.0) < 3 * stats["focal_sigma"] < 0.01, stats  # within its error
    for scale in (0.85, 1.2):
        wrong = K.copy()
        wrong[0, 0] *= scale
        wrong[1, 1] *= scale
        _, stats = solve(start, wrong, W, H, views, ReferenceConfig())
        assert abs(stats["focal_ratio"] * scale - 1.0) < 0.01, (scale, stats["focal_ratio"])
        assert stats["focal_gain"] > 1.5, stats["focal_gain"]
        assert abs(stats["focal_ratio"] - 1.0) > 20 * stats["focal_sigma"], stats


@dataclass
class _View:
    gt_w2c: np.ndarray
    image: np.ndarray

    def load(self):
        return self.image, K


def test_the_views_cache_holds_no_gpu_memory():
    """With a GPU for matching, cached training-view descriptors stay in host memory (a query's views go
    over together), so 4 processes of 64 cached views no longer hold 256 MiB of GPU memory; no CUDA call
    is made here."""
    image = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    refs = References([_View(camera([x, 0, 0]), image) for x in (0.0, 0.5, 1.0)], ReferenceConfig(cache_views=2), "cuda")
    first = refs.features(0)
    assert first[1].device.type == "cpu" and len(first[1]) > 100
    assert refs.features(0) is first  # from the cache
    refs.features(1), refs.features(2)
    assert list(refs._cache) == [1, 2]  # the least recently used went


def test_ratio_matches_of_several_views_at_once_are_each_view_s_own():
    """Views of different sizes padded into one batch (one with a single descriptor, which matches
    nothing), in one block and in blocks of 7 rows: the matches of the whole similarity matrix of each view."""
    import ulfloc_ns.common.blocks as blocks

    g = torch.Generator().manual_seed(5)
    unit = lambda *s: torch.nn.functional.normalize(torch.randn(*s, generator=g), dim=-1)  # noqa: E731
    a = unit(60, 16)
    views = [torch.cat([a[:30] + 0.3 * unit(30, 16), unit(m, 16)]) for m in (10, 25, 0)] + [unit(1, 16)]
    views = [torch.nn.functional.normalize(v, dim=1) for v in views]
    expected = []
    for b in views:  # the whole matrix: mutual nearest neighbours passing the ratio test on distances
        sim = a @ b.T
        top_sim, top = sim.topk(min(2, len(b)), dim=1)
        dist = torch.sqrt((2 - 2 * top_sim).clamp(min=0))
        ok = len(b) >= 2 and (dist[:, 0] < 0.8 * dist[:, 1]) & (sim.argmax(0)[top[:, 0]] == torch.arange(60))
        ia = np.flatnonzero(ok.numpy()) if len(b) >= 2 else np.zeros(0, int)
        expected.append((ia, top[:, 0].numpy()[ia]))
    padded = torch.nn.utils.rnn.pad_sequence(views, batch_first=True)
    for block in (None, 7 * padded.shape[0] * padded.shape[1]):
        old, blocks.BLOCK = blocks.BLOCK, block or blocks.BLOCK
        try:
            got = ratio_matches(a, padded, [len(v) for v in views], 0.8)
        finally:
            blocks.BLOCK = old
        assert len(got) == 4 and len(got[3][0]) == 0 and sum(len(ia) for ia, _ in got) > 20
        for (ia, ib), (ea, eb) in zip(got, expected):
            assert np.array_equal(ia, ea) and np.array_equal(ib, eb)
    for few in ([unit(1, 16)], [torch.zeros(0, 16), unit(1, 16)]):  # no view with two descriptors: no matches
        got = ratio_matches(a, torch.nn.utils.rnn.pad_sequence(few, batch_first=True), [len(v) for v in few], 0.8)
        assert [len(ia) for ia, _ in got] == [0] * len(few)
