"""The confirmation rule on the evidence of real queries (docs/benchmarks.md, session 24): where a render
(or, without render-and-match, the coarse PnP) supports a pose only weakly, the reference views decide; and
the focal-length test (session 26)."""

import numpy as np

from ulfloc_ns.localization.localizer import LocalizeConfig, unconfirmed, wrong_focal


def rounds(accepted: bool, inliers: int, correspondences: int, agreeing: int) -> dict:
    """The stats of one render-and-match round, as `Refiner.match_once` gives them."""
    return {"rounds": [{"accepted": accepted, "inliers": inliers, "correspondences": correspondences,
                        "previous_pose_inliers": agreeing}]}


def references(inliers: int) -> dict:
    return {"inliers": inliers, "replaced": inliers >= 20}


COARSE = {"inliers": 1000, "inlier_ratio": 0.5}


def test_weak_render_support_needs_the_reference_views():
    cfg = LocalizeConfig()
    # castle-P30's photo 0024 upside down: a round kept at a wrong pose (97 of 150 fit it), 9 reference inliers
    upside_down = {"render_and_match": rounds(True, 97, 150, 95), "references": references(9)}
    kind, why = unconfirmed(cfg, COARSE, upside_down)
    assert kind == "refinement" and "97 of 150" in why and "finds 9 inliers (< 20)" in why
    # no round kept, 40 of 95 matches agreeing with the coarse pose (castle's photo 0000 upside down)
    kind, why = unconfirmed(cfg, COARSE, {"render_and_match": rounds(False, 43, 95, 40), "references": references(14)})
    assert kind == "refinement" and "40 of 95" in why
    # redkitchen's frame 780: 163 of 231 fit the render-and-match pose, and the reference views confirm it
    assert unconfirmed(cfg, COARSE, {"render_and_match": rounds(True, 163, 231, 146), "references": references(60)}) is None
    # redkitchen's frame 180: 572 of 578 fit; the reference views' 14 inliers are not needed
    assert unconfirmed(cfg, COARSE, {"render_and_match": rounds(True, 572, 578, 557), "references": references(14)}) is None
    # castle-P30's photo 0000 upside down (session 25): 65 of 112 fit, and the reference views' 24 inliers
    # are at a pose turned by 161 degrees from it: that contradicts the render, it does not confirm it
    turned = {"inliers": 24, "replaced": True, "moved": (5.46, 161.05)}
    kind, why = unconfirmed(cfg, COARSE, {"render_and_match": rounds(True, 65, 112, 65), "references": turned})
    assert kind == "refinement" and "turns it by 161 degrees (> 10)" in why
    # redkitchen's frame 780 again, as measured then: 69 % fit, 60 inliers, the pose turned by 1.0 degree
    kept = {"inliers": 60, "replaced": True, "moved": (0.029, 1.0)}
    assert unconfirmed(cfg, COARSE, {"render_and_match": rounds(True, 160, 231, 146), "references": kept}) is None
    # without the reference views (the paper's pipeline) a weak render fails
    kind, why = unconfirmed(cfg, COARSE, {"render_and_match": rounds(True, 163, 231, 146)})
    assert kind == "refinement" and "no reference views confirm it" in why


def test_weak_coarse_support_needs_the_reference_views():
    """Without render-and-match: a mirrored redkitchen photo (281 coarse inliers, 13.7 % of the matches,
    12 triangulated points) fails; a true query at 61 % with 14 reference inliers, or at 10.4 % (castle)
    with 185, passes."""
    cfg = LocalizeConfig()
    mirrored = {"inliers": 281, "inlier_ratio": 0.137}
    kind, why = unconfirmed(cfg, mirrored, {"references": {"points": 12, "replaced": False}})
    assert kind == "support" and "13.7 %" in why and "finds 0 inliers" in why
    assert unconfirmed(cfg, {"inliers": 1243, "inlier_ratio": 0.607}, {"references": references(14)}) is None
    assert unconfirmed(cfg, {"inliers": 213, "inlier_ratio": 0.104}, {"references": references(185)}) is None


def test_a_wrong_focal_length_fails_the_query():
    """Four real maps' test photos (session 27): with the right focal length the reference views' points
    fit it within 1.54 %, at most 8.0 standard errors away (1.03 % off); redkitchen's given 0.97 times it fit
    1.017 to 1.035 times the given one at 3.5 to 29 standard errors. The synthetic room's flat walls fit 6
    to 16 % off at 0.7 to 4.3 of their large standard errors."""
    cfg = LocalizeConfig()
    K = np.diag([131.25, 131.25, 1.0])
    refs = lambda ratio, sigma, points: {"references": {"focal_ratio": ratio, "focal_sigma": sigma, "points": points}}  # noqa: E731
    assert wrong_focal(cfg, refs(1.0154, 0.0043, 66), K) is None  # right focal, furthest off
    assert wrong_focal(cfg, refs(0.9897, 0.0013, 207), K) is None  # right focal, most standard errors (castle)
    kind, why = wrong_focal(cfg, refs(1.0296, 0.0026, 103), K)
    assert kind == "intrinsics" and "103 points fit a focal length 1.030 times the camera's (135.1 px, not 131.2; 11 standard errors away)" in why
    assert wrong_focal(cfg, refs(1.1556, 0.0366, 122), K) is None  # a flat wall: the fit drifts within its errors
    assert wrong_focal(cfg, refs(1.0212, None, 61), K) is None  # fewer than 8 inliers: no standard error
    assert wrong_focal(cfg, refs(1.2, 0.0, 400), K)[0] == "intrinsics"  # exact points: no error at all
    assert wrong_focal(cfg, {"references": {"points": 10}}, K) is None  # too few points: no fit, no test
    assert wrong_focal(cfg, {}, K) is None  # no reference views (the paper's pipeline): no test
