"""Feature extractors behind one interface (`Extractor`): XFeat (default) and SuperPoint. Both give
keypoints and dense descriptor maps, which landmark fusion and refinement need."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

from ..common.errors import UserError
from .base import Extractor, Keypoints

FeatureName = Literal["xfeat", "superpoint"]


def load_extractor(name: FeatureName, max_keypoints: int = 2048, superpoint_weights: Optional[Path] = None,
                   device: str = "cpu") -> Extractor:
    if name == "xfeat":
        from .xfeat import XFeat

        ext: Extractor = XFeat(max_keypoints)
    elif name == "superpoint":
        from .superpoint import SuperPoint

        ext = SuperPoint(superpoint_weights, max_keypoints)
    else:
        raise UserError(f"unknown feature extractor {name!r} (expected xfeat or superpoint)")
    return ext.to(device)


__all__ = ["Extractor", "FeatureName", "Keypoints", "load_extractor"]
