"""Pose files in hloc's format: one `name qw qx qy qz tx ty tz` line per image, world-to-camera."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict

import numpy as np

from .errors import UserError
from .geometry import qvec_to_rotmat, rotmat_to_qvec


class PoseFileError(UserError):
    """A malformed pose file; the message names the file and the line."""


def write_poses(path: Path, poses: Dict[str, np.ndarray]) -> None:
    """Writes {name: [4,4] w2c} atomically, in the given order."""
    path = Path(path)
    lines = []
    for name, T in poses.items():
        q, t = rotmat_to_qvec(T[:3, :3]), T[:3, 3]
        lines.append(f"{name} " + " ".join(f"{v:.12g}" for v in (*q, *t)) + "\n")
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    tmp.write_text("".join(lines))
    os.replace(tmp, path)


def read_pose_lines(path: Path, extra: int = 0, error=None):
    """Yields (line number, name, [4,4] w2c, extra values) of `name qw qx qy qz tx ty tz [extra...]` lines.

    Args:
        extra: how many numbers follow the pose on each line. error: exception class for bad lines.
    """
    error = error or PoseFileError
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: no such pose file")
    fmt = "name qw qx qy qz tx ty tz" + " x" * extra
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file of '{fmt}' lines") from None
    seen = {}
    for i, line in enumerate(text.splitlines()):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if parts[0] in seen:
            raise error(f"{path}:{i + 1}: {parts[0]!r} is listed again (first on line {seen[parts[0]]})")
        seen[parts[0]] = i + 1
        try:
            vals = np.array([float(v) for v in parts[1:]])
        except ValueError:
            vals = np.zeros(0)
        if len(vals) != 7 + extra or not np.all(np.isfinite(vals)) or np.linalg.norm(vals[:4]) < 1e-8:
            raise error(f"{path}:{i + 1}: expected '{fmt}'")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = qvec_to_rotmat(vals[:4]), vals[4:7]
        yield i + 1, parts[0], T, vals[7:]


def read_poses(path: Path) -> Dict[str, np.ndarray]:
    """{name: [4,4] w2c} from an hloc pose file (names may contain no spaces)."""
    return {name: T for _, name, T, _ in read_pose_lines(path)}
