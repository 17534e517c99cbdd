"""The epipolar refinement against training views: its solve on exact synthetic geometry, its convergence
rule, and the pixel convention of its SIFT keypoints."""

import cv2
import numpy as np

from ulfloc_ns.common.geometry import pose_error
from ulfloc_ns.localization.references import ReferenceConfig, ViewMatches, ratio_matches, sampson, sift, solve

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


def scene(rng: np.random.Generator, outliers: float = 0.1):
    """A query and four training views on one line (a camera path, where epipolar geometry alone leaves
    the position along the line open), exact matches with some outliers, and exact 2D-3D
    correspondences of the query."""
    gt = camera([0.35, 0.0, 0.0], 3.0)
    refs = np.stack([camera([x, 0.0, 0.0], 2.0 * x) for x in (-0.4, 0.1, 0.6, 1.0)])
    X = rng.uniform([-2, -1.5, 3], [2, 1.5, 6], (400, 3))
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
    Y = rng.uniform([-2, -1.5, 3], [2, 1.5, 6], (300, 3))
    return gt, views, (project(gt, Y), Y, 8.0)


def nudge(T: np.ndarray, deg: float, shift) -> np.ndarray:
    D = np.eye(4)
    D[:3, :3], D[:3, 3] = cv2.Rodrigues(np.radians(deg) * np.array([0.3, -0.8, 0.5]))[0], shift
    return D @ T


def test_sampson_distance_is_zero_on_true_matches_and_grows_off_the_line():
    gt, views, _ = scene(np.random.default_rng(0), outliers=0.0)
    d = sampson(gt, views.poses, K, views.Ks, views.xq, views.xr, views.ref)
    assert np.abs(d).max() < 1e-8
    moved = sampson(nudge(gt, 0.5, [0, 0, 0]), views.poses, K, views.Ks, views.xq, views.xr, views.ref)
    assert np.median(np.abs(moved)) > 0.5


def test_solve_reaches_the_true_pose_with_collinear_views():
    """Exact matches: the true pose to rounding; render-and-match's correspondences pin the position along
    the views' line, which the epipolar residuals alone leave open."""
    gt, views, matches = scene(np.random.default_rng(1), outliers=0.0)
    start = nudge(gt, 0.5, [0.02, -0.01, 0.03])
    pose, stats = solve(start, K, W, H, views, matches, ReferenceConfig())
    assert stats["stopped"] == "converged", stats
    assert max(pose_error(pose, gt)) < 1e-9, pose_error(pose, gt)
    alone, _ = solve(start, K, W, H, views, matches, ReferenceConfig(map_weight=0.0))
    c = lambda T: -T[:3, :3].T @ T[:3, 3]  # noqa: E731
    assert pose_error(alone, gt)[1] < 1e-9 and abs((c(alone) - c(gt))[0]) > 0.01  # slid along the line


def test_solve_with_outliers():
    """10 % of the matches random: within 0.2 px of the truth (the few outliers that fall near their
    epipolar lines pull a little)."""
    gt, views, matches = scene(np.random.default_rng(1))
    pose, stats = solve(nudge(gt, 0.5, [0.02, -0.01, 0.03]), K, W, H, views, matches, ReferenceConfig())
    t, r = pose_error(pose, gt)
    assert t < 2e-3 and r < 0.03, (t, r, stats)  # 0.03 deg is 0.16 px at f = 300


def test_solve_is_undone_when_it_contradicts_render_and_match():
    """Epipolar matches of one pose, render-and-match correspondences of another 5 px away: the
    epipolar pose explains none of those, so the starting pose stays."""
    gt, views, (p2d, p3d, _) = scene(np.random.default_rng(2), outliers=0.0)
    other = nudge(gt, 1.0, [0, 0, 0])
    start = nudge(other, 0.05, [0, 0, 0])
    pose, stats = solve(start, K, W, H, views, (project(other, p3d), p3d, 1.0), ReferenceConfig(map_weight=0.0))
    assert stats["stopped"].startswith("undone"), stats
    assert np.array_equal(pose, start)


def test_too_few_matches_leave_the_pose():
    gt, views, matches = scene(np.random.default_rng(3))
    one = ViewMatches(views.xq[views.ref == 0], views.xr[views.ref == 0], views.ref[views.ref == 0], views.poses,
                      views.Ks, views.names)
    pose, stats = solve(gt, K, W, H, one, matches, ReferenceConfig())
    assert np.array_equal(pose, gt) and "matches in 1 views" in stats["stopped"]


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
        ia, ib = ratio_matches(da, db, 0.8)
        shift = xb[ib] - xa[ia]
        assert len(ia) > 50
        assert np.allclose(np.median(shift, axis=0), [5.0, 0.0], atol=0.05), (long_edge, np.median(shift, axis=0))
