"""Pictures: a query beside the render at its final pose, and the cumulative error curve."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def query_and_render(path: Path, query: np.ndarray, render: Optional[np.ndarray], keypoints: np.ndarray) -> None:
    """[H,W,3] uint8 RGB query with its coarse inlier keypoints (green), beside the render (if any)."""
    q = cv2.cvtColor(query, cv2.COLOR_RGB2BGR)
    r = max(1, round(max(q.shape[:2]) / 200))
    for x, y in keypoints:
        cv2.circle(q, (int(x), int(y)), r, (0, 255, 0), -1)
    img = q if render is None else np.concatenate([q, cv2.cvtColor(render, cv2.COLOR_RGB2BGR)], axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def error_curve(results: List[dict], path: Path, scene_units: bool = False) -> None:
    """Cumulative distribution of translation and rotation errors (failed queries never reach 1)."""
    n = len(results)
    t = np.sort([r["error"][0] for r in results if r.get("success") and "error" in r])
    R = np.sort([r["error"][1] for r in results if r.get("success") and "error" in r])
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    scale, unit = (1.0, "scene units") if scene_units else (100.0, "cm")
    ax[0].step(t * scale, np.arange(1, len(t) + 1) / max(n, 1), where="post")
    ax[0].set_xlabel(f"translation error ({unit})")
    ax[1].step(R, np.arange(1, len(R) + 1) / max(n, 1), where="post")
    ax[1].set_xlabel("rotation error (deg)")
    for a in ax:
        a.set_ylabel("fraction of queries")
        a.set_xscale("log")
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def consistency_histogram(values: dict, path: Path) -> None:
    """Histograms of the feature-consistency D(g) per fusion method ({name: [L] array})."""
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, v in values.items():
        v = v[np.isfinite(v)]
        ax.hist(v, bins=50, range=(0, 1), alpha=0.5, label=f"{name} (median {np.median(v):.3f})")
    ax.set_xlabel("D(g) = 1 - mean cosine to the view features")
    ax.set_ylabel("landmarks")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
