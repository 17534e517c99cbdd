"""The landmark file: one `.pt` with a format version, written atomically (temporary file, then rename)."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict

import torch
from torch import Tensor

from ..common.errors import UserError

FORMAT_VERSION = 1


class LandmarkFileError(UserError):
    """A missing or malformed landmark file; the message names the file."""


@dataclass
class Landmarks:
    """xyz [L,3] in the dataset's frame and units; descriptors [L,D] L2-normalised; votes, views [L]
    (K.C. votes and number of fused views); gaussian_ids [L] into the source checkpoint; info: the
    extractor, its settings, the sampling/fusion settings and the checkpoint path."""

    xyz: Tensor
    descriptors: Tensor
    votes: Tensor
    views: Tensor
    gaussian_ids: Tensor
    info: Dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.xyz)

    def save(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
        state = {k: v.cpu() if torch.is_tensor(v) else v for k, v in asdict(self).items()}
        torch.save({"format_version": FORMAT_VERSION, **state}, tmp)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> "Landmarks":
        path = Path(path)
        if not path.is_file():
            raise LandmarkFileError(f"{path}: no such landmark file")
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as e:
            raise LandmarkFileError(f"{path}: not a landmark file ({type(e).__name__}: {e})") from e
        if not isinstance(state, dict) or state.get("format_version") != FORMAT_VERSION:
            raise LandmarkFileError(f"{path}: not a landmark file of format version {FORMAT_VERSION}")
        state.pop("format_version")
        lm = cls(**state)
        if lm.xyz.shape != (len(lm), 3) or len(lm.descriptors) != len(lm):
            raise LandmarkFileError(f"{path}: inconsistent array sizes")
        return lm

    def check_map(self, means: Tensor, path: Path, tolerance: float = 1e-4) -> None:
        """Refuses a landmark file that was not built from this map in this frame: its landmarks must sit
        on the map's Gaussians `means` [N,3] (dataset frame) that their `gaussian_ids` name."""
        ids = self.gaussian_ids.long()
        if len(ids) and int(ids.max()) >= len(means):
            raise LandmarkFileError(f"{path}: built from another map ({int(ids.max()) + 1}+ Gaussians, this map has "
                                    f"{len(means)}); rebuild it with ns-localize build-landmarks")
        off = float((means[ids].double() - self.xyz.double()).norm(dim=-1).max()) if len(ids) else 0.0
        scale = float(means.double().std()) or 1.0
        if off > tolerance * scale:
            raise LandmarkFileError(f"{path}: built from another map or frame (landmarks lie up to {off:.3g} units from "
                                    "this map's Gaussians); rebuild it with ns-localize build-landmarks")
