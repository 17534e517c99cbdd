"""Pose errors, recalls and the summary of a localization run (strict JSON, units named)."""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..common.results import FAILURE_KINDS, QueryResult

# (translation, rotation in degrees) thresholds; translation in the dataset's units.
THRESHOLDS: Dict[str, List[Tuple[float, float]]] = {
    "indoor": [(0.05, 5.0), (0.02, 2.0), (0.01, 1.0)],  # 7-Scenes, 12-Scenes (metres)
    "outdoor": [(0.50, 5.0), (0.15, 5.0), (0.10, 5.0)],  # Cambridge (metres)
}
NULL = "a median is null when at least half of the queries failed: a failed query counts as infinitely wrong"


def summarize(errors: Sequence[Optional[Tuple[float, float]]], thresholds: Sequence[Tuple[float, float]],
              unit_scale: float = 100.0, unit: str = "cm") -> dict:
    """Medians and recalls of one stage over all queries; a failed query (None) counts as a miss at
    infinite error.

    Args:
        errors: per query (translation, rotation) or None.
        unit_scale: multiplies translations for display (100: metres -> cm).
    """
    t = np.array([e[0] if e is not None else np.inf for e in errors], dtype=np.float64)
    r = np.array([e[1] if e is not None else np.inf for e in errors], dtype=np.float64)
    n = len(errors)
    out = {
        "queries": n,
        "failed": int(sum(e is None for e in errors)),
        "median_translation": float(np.median(t) * unit_scale) if n else None,
        "median_rotation": float(np.median(r)) if n else None,
        "recall": {},
    }
    for tt, rr in thresholds:
        out["recall"][f"{tt * unit_scale:g}{unit}/{rr:g}deg"] = float(np.mean((t <= tt) & (r <= rr))) if n else 0.0
    return out  # infinite medians become null in the strict JSON written


def units(scene_units: bool) -> Tuple[float, str]:
    """(scale from dataset units, unit name) of reported translations."""
    return (1.0, "units") if scene_units else (100.0, "cm")


def summary_header(thresholds: str, scene_units: bool) -> dict:
    scale, unit = units(scene_units)
    return {"units": {"translation": "scene units" if scene_units else "cm", "rotation": "deg"},
            "thresholds": {"set": thresholds, "pairs": [{"translation": t * scale, "rotation": r}
                                                        for t, r in THRESHOLDS[thresholds]]},
            "null": NULL, "failure_kinds": FAILURE_KINDS}


def timing_summary(results: List[QueryResult]) -> dict:
    """`seconds_per_query` (None when no query was timed) and `seconds_per_stage`: each stage's mean over
    all timed queries, 0 where it did not run (direct alignment runs for few)."""
    timed = [r.timing_s for r in results if "total" in r.timing_s]
    stages = sorted({k for t in timed for k in t if k != "total"})
    return {"seconds_per_query": float(np.mean([t["total"] for t in timed])) if timed else None,
            "seconds_per_stage": {k: float(np.mean([t.get(k, 0.0) for t in timed])) for k in stages}}


def summarize_results(results: List[QueryResult], thresholds: str, scene_units: bool) -> dict:
    """summary.json of a run: per stage (`coarse`: the coarse poses, for queries that got one; `final`: the
    reported poses) the medians and recalls when every query has ground truth; failures by kind and by
    query; time per query and per stage (`timing_summary`)."""
    scale, unit = units(scene_units)
    thr = THRESHOLDS[thresholds]
    out = summary_header(thresholds, scene_units)
    if results and all(r.gt_w2c is not None for r in results):
        if any(r.coarse_w2c is not None for r in results):
            out["coarse"] = summarize([r.error_coarse for r in results], thr, scale, unit)
        out["final"] = summarize([r.error if r.success else None for r in results], thr, scale, unit)
    kinds = [r.failure_kind or "unknown" for r in results if not r.success]
    out.update(num_queries=len(results), num_localized=sum(r.success for r in results), **timing_summary(results),
               failures_by_kind={k: kinds.count(k) for k in sorted(set(kinds))},
               failures={r.name: r.failure for r in results if not r.success})
    return out


def evaluate_poses(est: Dict[str, np.ndarray], gt: Dict[str, np.ndarray], thresholds: str, scene_units: bool,
                   where: str) -> dict:
    """Scores {name: [4,4] w2c} estimates against ground truth: every ground-truth image counts (a missing
    estimate is a failure); estimates that name no ground-truth image are listed, not scored.

    Raises:
        UserError when no estimate names a ground-truth image (a wrong pair of files, most likely).
    """
    from ..common.errors import UserError
    from ..common.geometry import pose_error

    if est and not set(est) & set(gt):
        raise UserError(f"{where}: none of its {len(est)} poses names an image of the ground truth "
                        f"(it has {next(iter(est))!r}, the ground truth e.g. {next(iter(gt), None)!r})")
    scale, unit = units(scene_units)
    out = summary_header(thresholds, scene_units)
    out["final"] = summarize([pose_error(est[n], T) if n in est else None for n, T in gt.items()],
                             THRESHOLDS[thresholds], scale, unit)
    out.update(missing=sorted(set(gt) - set(est)), unmatched=sorted(set(est) - set(gt)))
    return out
