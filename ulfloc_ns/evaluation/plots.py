"""Pictures: a query beside the render at its final pose, the cumulative error curves, the consistency
histogram."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Tuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import FormatStrFormatter, NullFormatter  # noqa: E402
import numpy as np  # noqa: E402

from ..common.results import QueryResult  # noqa: E402
from .metrics import units  # noqa: E402


def query_and_render(path: Path, query: np.ndarray, render: Optional[np.ndarray], keypoints: np.ndarray,
                     error: Optional[Tuple[float, float]] = None, scene_units: bool = False) -> None:
    """[H,W,3] uint8 RGB query with its coarse inlier keypoints (green), beside the render at the final pose
    (if any), titled with the pose error (if known)."""
    panels = [query] + ([render] if render is not None else [])
    H, W = query.shape[:2]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels) * W / max(H, W) + 0.4, 4 * H / max(H, W) + 0.6))
    axes = np.atleast_1d(axes)
    for ax, img, title in zip(axes, panels, ("query, coarse inliers", "map rendered at the final pose")):
        ax.imshow(img)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    if len(keypoints):
        axes[0].scatter(keypoints[:, 0] - 0.5, keypoints[:, 1] - 0.5, s=4, c="lime", linewidths=0)
    if error is not None:
        scale, unit = units(scene_units)
        fig.suptitle(f"{path.stem}: {error[0] * scale:.3g} {unit}, {error[1]:.3g} deg", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def error_curve(results: List[QueryResult], path: Path, scene_units: bool = False) -> bool:
    """Cumulative distributions of the coarse and final translation and rotation errors (failed queries
    never reach 1). Writes nothing and returns False when no query has ground truth."""
    n = len(results)
    curves: Dict[str, List[Tuple[float, float]]] = {
        "coarse": [r.error_coarse for r in results if r.error_coarse is not None],
        "final": [r.error for r in results if r.success and r.error is not None],
    }
    if not curves["final"] and not curves["coarse"]:
        return False
    scale, unit = units(scene_units)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for label, errs in curves.items():
        if not errs:
            continue
        e = np.array(errs)
        for a, v in zip(ax, (e[:, 0] * scale, e[:, 1])):
            v = np.sort(np.maximum(v, 1e-6))
            a.step(v, np.arange(1, len(v) + 1) / n, where="post", label=f"{label} ({len(v)}/{n})")
    ax[0].set_xlabel(f"translation error ({'scene units' if scene_units else unit})")
    ax[1].set_xlabel("rotation error (deg)")
    for a in ax:
        a.set_ylabel("fraction of queries")
        a.set_ylim(0, 1.02)
        a.set_xscale("log")
        a.xaxis.set_major_formatter(FormatStrFormatter("%g"))
        a.xaxis.set_minor_formatter(NullFormatter())  # minor log labels overlap
        a.grid(True, alpha=0.3)
        a.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def consistency_histogram(values: dict, path: Path) -> float:
    """Histograms of the feature-consistency D(g) per fusion method ({name: [L] array}), on a common
    axis fitted to the data (0 to just above its 99.5th percentile). Returns the axis's upper end."""
    finite = {k: v[np.isfinite(v)] for k, v in values.items()}
    everything = np.concatenate([v for v in finite.values()] + [np.zeros(0)])
    hi = float(np.quantile(everything, 0.995)) * 1.05 if len(everything) else 1.0
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name, v in finite.items():
        ax.hist(v, bins=60, range=(0, hi), alpha=0.5, label=f"{name} (median {np.median(v):.3f})")
    ax.set_xlim(0, hi)
    ax.set_xlabel("D(g) = 1 - mean cosine to the view features")
    ax.set_ylabel("landmarks")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return hi
