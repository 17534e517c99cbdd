"""Query results: the record every producer (the localizer, the pycolmap peer) writes and every consumer
(summaries, plots, evaluation) reads, one JSON object per query; and strict JSON files.

Poses are [4,4] world-to-camera matrices in the dataset's frame and units; errors are (camera-centre
distance in the dataset's units, rotation in degrees) against the ground truth, when there is one.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from .geometry import pose_error

FAILURE_KINDS = {
    "input": "the image or its camera could not be used",
    "keypoints": "too few keypoints in the image",
    "coarse": "coarse PnP found too few inliers",
    "support": "the coarse inliers are too few distinct landmarks, lie in too small a part of the image, or "
               "(without render-and-match) are too small a fraction of the matches and the reference views' "
               "PnP does not find the pose either (or turns it further than confirm_degrees)",
    "refinement": "a render of the map at the pose does not support it, or too few of its dense matches fit "
                  "the pose and the reference views' PnP does not find it either (or turns it further than "
                  "confirm_degrees)",
    "intrinsics": "the points triangulated in the training images fit another focal length than the query's "
                  "camera (beyond refine.references.focal_tolerance and focal_sigmas): its intrinsics look wrong",
}
"""What a failed query's `failure_kind` can be; summary.json counts failures by kind."""


@dataclass
class QueryResult:
    name: str
    success: bool = False
    failure: Optional[str] = None
    """Why the query has no pose, in one line; None on success."""
    failure_kind: Optional[str] = None
    """One of FAILURE_KINDS."""
    pose_w2c: Optional[np.ndarray] = None
    coarse_w2c: Optional[np.ndarray] = None
    """The coarse stage's pose, before refinement (ulfloc only)."""
    gt_w2c: Optional[np.ndarray] = None
    stages: Dict[str, Any] = field(default_factory=dict)
    """Per-stage diagnostics (matches, inliers, how far each stage moved the pose and why it stopped)."""
    timing_s: Dict[str, float] = field(default_factory=dict)
    camera: Optional[List[float]] = None
    """[W, H, fx, fy, cx, cy]: the pinhole camera (of the undistorted image) that the poses refer to."""

    @classmethod
    def failed(cls, name: str, kind: str, why: str, **kw) -> "QueryResult":
        return cls(name, False, why, kind, **kw)

    @property
    def error(self) -> Optional[Tuple[float, float]]:
        return None if self.pose_w2c is None or self.gt_w2c is None else pose_error(self.pose_w2c, self.gt_w2c)

    @property
    def error_coarse(self) -> Optional[Tuple[float, float]]:
        return None if self.coarse_w2c is None or self.gt_w2c is None else pose_error(self.coarse_w2c, self.gt_w2c)

    def to_json(self) -> dict:
        out: Dict[str, Any] = {"name": self.name, "success": self.success, "failure": self.failure,
                               "failure_kind": self.failure_kind}
        for key in ("pose_w2c", "coarse_w2c", "gt_w2c"):
            T = getattr(self, key)
            if T is not None:
                out[key] = np.asarray(T).tolist()
        for key, err in (("error", self.error), ("error_coarse", self.error_coarse)):
            if err is not None:
                out[key] = list(err)
        out.update(stages=self.stages, timing_s=self.timing_s)
        if self.camera is not None:
            out["camera"] = list(self.camera)
        return out

    @classmethod
    def from_json(cls, d: dict) -> "QueryResult":
        poses = {k: np.array(d[k], dtype=np.float64) for k in ("pose_w2c", "coarse_w2c", "gt_w2c") if d.get(k) is not None}
        return cls(d["name"], bool(d["success"]), d.get("failure"), d.get("failure_kind"), stages=d.get("stages", {}),
                   timing_s=d.get("timing_s", {}), camera=d.get("camera"), **poses)


def strict(obj: Any) -> Any:
    """`obj` with every NaN or infinity replaced by None (null), numpy scalars and arrays by Python ones."""
    if isinstance(obj, dict):
        return {str(k): strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dumps(obj: Any, indent: Optional[int] = None) -> str:
    """Strict JSON (no NaN or Infinity: see `strict`)."""
    return json.dumps(strict(obj), indent=indent, allow_nan=False)


def write_json(path: Path, obj: Any) -> None:
    """Writes strict JSON whole: a temporary file, then a rename."""
    path = Path(path)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    tmp.write_text(dumps(obj, indent=1))
    os.replace(tmp, path)
