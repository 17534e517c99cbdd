"""Refinement with the synthetic scene's true Gaussians as the map (no training): the renders equal the
queries, so the refined pose must reach the map's own precision."""

import cv2
import numpy as np
import pytest
import torch

from ulfloc_ns.common.geometry import pose_error
from ulfloc_ns.features import load_extractor
from ulfloc_ns.localization.align import AlignConfig, align
from ulfloc_ns.localization.refine import RefineConfig, Refiner
from ulfloc_ns.common.geometry import SimilarityTransform, scale_intrinsics

SCALE = 4  # the 160x120 scene seen at 640x480


def nudged(gt: np.ndarray, rng: np.random.Generator, deg: float, dist: float) -> np.ndarray:
    """The pose turned by `deg` degrees about a random axis and moved by `dist` in a random direction."""
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.radians(deg) * axis / np.linalg.norm(axis))[0]
    T[:3, 3] = dist * shift / np.linalg.norm(shift)
    return T @ gt


@pytest.fixture(scope="module")
def exact(synthetic_scene):
    """Queries rendered from the true Gaussians at 640x480 and quantised to 8 bits, with their K and poses."""
    g, scene = synthetic_scene.gaussians, synthetic_scene
    K = scale_intrinsics(scene.K, SCALE, SCALE)
    W, H = scene.width * SCALE, scene.height * SCALE
    queries = []
    with torch.no_grad():
        for i in scene.test_ids[:5]:  # 640x480 renders cost seconds each on the CPU
            out, _, _ = g.render(scene.viewmats[i][None], K[None], W, H)
            image = (out[0, ..., :3].clamp(0, 1) * 255).round() / 255
            queries.append((image.permute(2, 0, 1).contiguous(), scene.viewmats[i].double().numpy()))
    return g, K, W, H, queries


def test_refinement_reaches_the_exact_maps_precision(exact):
    """From 5 cm / 2 deg off, render-and-match then direct alignment at 640 px: <= 1 mm and 0.02 deg."""
    g, K, W, H, queries = exact
    refiner = Refiner(g, SimilarityTransform(torch.eye(4)[:3], 1.0), load_extractor("xfeat"), RefineConfig(iters=2))
    rng = np.random.default_rng(0)
    errors, matched = [], []
    for image, gt in queries:
        pixels = (image.permute(1, 2, 0) * 255).round().byte().numpy()
        pose, stats, failure = refiner.refine(nudged(gt, rng, 2.0, 0.05), image, pixels, K.double().numpy())
        assert failure is None
        errors.append(pose_error(pose, gt))
        matched.append(pose_error(np.array(stats["render_and_match"]["rounds"][-1].get("pose_w2c", gt)), gt))
    t, r = np.median(np.array(errors), axis=0)
    print(f"render-and-match: {np.median(np.array(matched), axis=0)}; then aligned: median {1000 * t:.3f} mm, "
          f"{r:.4f} deg; {errors}")
    assert t <= 1e-3 and r <= 0.02, errors


def test_alignment_starts_from_the_earlier_pose_that_fits_best(exact):
    """Given a bad and a good earlier pose, the held-out pixels pick the good one, and the result is better
    still: a stage that made the pose worse is not carried on."""
    g, K, W, H, queries = exact
    image, gt = queries[1]

    def render(view):
        out, alpha, _ = g.render(view[None], K[None], W, H)
        return out[0, ..., :3].permute(2, 0, 1).clamp(0, 1), out[0, ..., 3], alpha[0, ..., 0]

    rng = np.random.default_rng(1)
    far, near = nudged(gt, rng, 4.0, 0.15), nudged(gt, rng, 0.3, 0.01)
    view, stats = align(render, image, K, [torch.from_numpy(p).float() for p in (far, near)], AlignConfig())
    assert stats["start"] == 1 and stats["start_costs"][1] < stats["start_costs"][0], stats
    t, r = pose_error(view.double().numpy(), gt)
    assert t < 1e-3 and r < 0.02, (t, r, stats)


def test_refinement_renders_each_view_once(exact, monkeypatch):
    """Direct alignment starts from the coarse and the render-and-match poses, which render-and-match
    rendered at the same size (640x480 queries): it takes those renders instead of making them again."""
    g, K, W, H, queries = exact
    image, gt = queries[0]
    calls = []
    render = g.render

    def counted(viewmats, Ks, width, height, *args, **kwargs):
        calls.append(viewmats.numpy().tobytes() + Ks.numpy().tobytes() + bytes([width % 256, height % 256]))
        return render(viewmats, Ks, width, height, *args, **kwargs)

    monkeypatch.setattr(g, "render", counted)
    refiner = Refiner(g, SimilarityTransform(torch.eye(4)[:3], 1.0), load_extractor("xfeat"), RefineConfig(iters=2))
    pixels = (image.permute(1, 2, 0) * 255).round().byte().numpy()
    pose, stats, failure = refiner.refine(nudged(gt, np.random.default_rng(2), 2.0, 0.05), image, pixels, K.double().numpy())
    assert failure is None
    rounds = len(stats["render_and_match"]["rounds"]) + len(stats["align"]["rounds"])
    assert len(calls) == len(set(calls)) == rounds + 2 - 1 - (not stats["render_and_match"]["rounds"][-1]["accepted"]), \
        (len(calls), len(set(calls)), stats["render_and_match"]["rounds"])
