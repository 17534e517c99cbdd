"""The one interface every feature extractor implements.

Images are RGB float tensors in [0,1], [3,H,W] (or [B,3,H,W] for `dense`), on any device; keypoints
are continuous pixel coordinates with pixel centres at +0.5; descriptors are L2-normalised.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ..common.device import small_tensor
from ..common.geometry import sample_map


@dataclass
class Keypoints:
    keypoints: Tensor  # [N,2] (x, y)
    scores: Tensor  # [N]
    descriptors: Tensor  # [N,D]
    raw: Optional[Tensor] = None
    """[D,h,w] the network's dense output, which the detection computed anyway: `dense(image[None],
    raw=True)[0]` of the image it ran on (`detect_resized`'s resized one), a grid over the whole image."""


class Extractor(torch.nn.Module):
    name: str = ""
    dim: int = 0
    has_learned_fine: bool = False
    batcher: Optional[Callable[..., Tuple[Tensor, ...]]] = None
    """While set (`localization.batching.batched`), network calls of concurrent threads run as one batch."""

    def _network(self, images: Tensor) -> Tuple[Tensor, ...]:
        """The network's outputs, each [B,...], for images [B,3,H,W] in [0,1] (resizing included)."""
        raise NotImplementedError

    def _forward(self, images: Tensor) -> Tuple[Tensor, ...]:
        """`_network`, through the batcher when one is set."""
        if self.batcher is None:
            return self._network(images)
        return self.batcher((tuple(images.shape[1:]), images.dtype, images.device), images)

    def detect(self, image: Tensor) -> Keypoints:
        raise NotImplementedError

    def detect_resized(self, image: Tensor, long_edge: Optional[int]) -> Keypoints:
        """`detect` on the image resized to `long_edge` (see `resize_long_edge`), keypoints in the input
        image's pixels (`raw` stays the resized image's grid)."""
        H, W = image.shape[-2:]
        resized = resize_long_edge(image[None], long_edge)[0]
        kp = self.detect(resized)
        h, w = resized.shape[-2:]
        kp.keypoints = kp.keypoints * small_tensor([W / w, H / h], kp.keypoints, kp.keypoints.dtype)
        return kp

    def dense_resized(self, image: Tensor, long_edge: Optional[int]) -> Tensor:
        """`dense` of one image [3,H,W] resized to `long_edge`: [D,h,w] at 1/8 of the resized image (feature
        reads scale with the map's own size, so they stay in the input image's pixels)."""
        return self.dense(resize_long_edge(image[None], long_edge))[0]

    def dense(self, images: Tensor, raw: bool = False) -> Tensor:
        """[B,3,H,W] -> [B,D,H/8,W/8] descriptors covering the whole image, L2-normalised per pixel
        unless `raw` (the network's output, as a learned fine matcher wants it)."""
        raise NotImplementedError

    def fine_offsets(self, raw_a: Tensor, raw_b: Tensor):
        """A learned sub-cell refinement, where the extractor has one: for matched 1/8 cells with raw
        descriptors [M,D] in image a and b, the offsets [M,2] (pixels, from the centre of a's cell) of the
        point in a that matches pixel (3, 3) of b's cell (centre 3.5 px from its corner: see
        `refine.dense_matches`), and their confidences [M]. None when the extractor has no such head."""
        return None

    @property
    def device(self) -> torch.device:
        # looked up once: walking the modules for a parameter takes 10 us a call on a 2-core CPU, under the GIL
        if "device" not in self.derived:
            self.derived["device"] = next(self.parameters()).device
        return self.derived["device"]

    @property
    def derived(self) -> Dict[str, object]:
        """What is derived from the weights once (their device, XFeat's flattened layers): dropped when
        the module is moved or cast."""
        if "_derived" not in self.__dict__:
            self.__dict__["_derived"] = {}
        return self.__dict__["_derived"]

    def _apply(self, fn, *args, **kwargs):
        self.__dict__["_derived"] = {}
        return super()._apply(fn, *args, **kwargs)


def resize_long_edge(images: Tensor, long_edge: Optional[int]) -> Tensor:
    """[B,3,H,W] in [0,1] resized so that the long edge is `long_edge` pixels (bicubic, antialiased when
    shrinking), as LightGlue's `resize`; unchanged when None. Detectors and descriptors with a 1/8 grid
    give errors of a few pixels whatever the image size, so a small image loses accuracy unless enlarged."""
    H, W = images.shape[-2:]
    if long_edge is None or max(H, W) == long_edge:
        return images
    s = long_edge / max(H, W)
    size = (max(1, round(H * s)), max(1, round(W * s)))
    return F.interpolate(images, size, mode="bicubic", align_corners=False, antialias=s < 1).clamp(0, 1)


def nms_topk(score: Tensor, radius: int, threshold: float, max_keypoints: int, border: int = 0):
    """Local maxima of a [H,W] score map: the best `max_keypoints` above `threshold`.

    Returns:
        integer pixel indices [N,2] (x, y) and their scores [N], best first.
    """
    s = score[None, None]
    peak = (s == F.max_pool2d(s, 2 * radius + 1, stride=1, padding=radius)) & (s > threshold)
    peak = peak[0, 0]
    if border > 0:
        peak[:border] = peak[-border:] = False
        peak[:, :border] = peak[:, -border:] = False
    ys, xs = torch.nonzero(peak, as_tuple=True)
    vals = score[ys, xs]
    order = torch.argsort(vals, descending=True)[:max_keypoints]
    return torch.stack([xs[order], ys[order]], dim=-1), vals[order]


def sample_descriptors(dense: Tensor, keypoints: Tensor, image_size) -> Tensor:
    """[D,h,w] map, [N,2] continuous keypoints of a (W,H) image -> [N,D] L2-normalised descriptors."""
    return F.normalize(sample_map(dense, keypoints, image_size), dim=-1)
