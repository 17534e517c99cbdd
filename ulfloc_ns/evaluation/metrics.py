"""Pose errors, recalls and the summary of a localization run."""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

# (translation, rotation in degrees) thresholds; translation in the dataset's units.
THRESHOLDS: Dict[str, List[Tuple[float, float]]] = {
    "indoor": [(0.05, 5.0), (0.02, 2.0), (0.01, 1.0)],  # 7-Scenes, 12-Scenes (metres)
    "outdoor": [(0.50, 5.0), (0.15, 5.0), (0.10, 5.0)],  # Cambridge (metres)
}


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> Tuple[float, float]:
    """(camera-centre distance, rotation angle in degrees) between two [4,4] world-to-camera poses."""
    c_est = -T_est[:3, :3].T @ T_est[:3, 3]
    c_gt = -T_gt[:3, :3].T @ T_gt[:3, 3]
    cos = (np.trace(T_gt[:3, :3].T @ T_est[:3, :3]) - 1) / 2
    return float(np.linalg.norm(c_est - c_gt)), float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def summarize(errors: Sequence[Optional[Tuple[float, float]]], thresholds: Sequence[Tuple[float, float]],
              unit_scale: float = 100.0, unit: str = "cm") -> dict:
    """Medians and recalls over all queries; a failed query (None) counts as a miss at infinite error.

    Args:
        errors: per query (translation, rotation) or None.
        unit_scale: multiplies translations for display (100: metres -> cm).
    """
    t = np.array([e[0] if e is not None else np.inf for e in errors], dtype=np.float64)
    r = np.array([e[1] if e is not None else 180.0 for e in errors], dtype=np.float64)
    n = len(errors)
    out = {
        "num_queries": n,
        "num_failed": int(sum(e is None for e in errors)),
        f"median_translation_{unit}": float(np.median(t) * unit_scale) if n else float("nan"),
        "median_rotation_deg": float(np.median(r)) if n else float("nan"),
        "recall": {},
    }
    for tt, rr in thresholds:
        key = f"{tt * unit_scale:g}{unit}/{rr:g}deg"
        out["recall"][key] = float(np.mean((t <= tt) & (r <= rr))) if n else 0.0
    return out
