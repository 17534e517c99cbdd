"""SuperPoint (DeTone et al. 2018), the paper's extractor: MagicLeap's architecture, 256-D descriptors.

The weights (`superpoint_v1.pth`, MagicLeap's non-commercial release) are not shipped; pass their path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from ..common.device import small_tensor
from ..common.errors import UserError
from .base import Extractor, Keypoints, nms_topk, sample_descriptors


class SuperPointNet(nn.Module):
    """MagicLeap's SuperPoint architecture, with their parameter names (loads superpoint_v1.pth)."""

    def __init__(self):
        super().__init__()
        c1, c2, c3, c4, c5 = 64, 64, 128, 128, 256
        conv = lambda i, o, k=3: nn.Conv2d(i, o, k, padding=k // 2)  # noqa: E731
        self.conv1a, self.conv1b = conv(1, c1), conv(c1, c1)
        self.conv2a, self.conv2b = conv(c1, c2), conv(c2, c2)
        self.conv3a, self.conv3b = conv(c2, c3), conv(c3, c3)
        self.conv4a, self.conv4b = conv(c3, c4), conv(c4, c4)
        self.convPa, self.convPb = conv(c4, c5), conv(c5, 65, 1)
        self.convDa, self.convDb = conv(c4, c5), conv(c5, 256, 1)

    def forward(self, gray: Tensor):
        """[B,1,H,W] -> detector logits [B,65,H/8,W/8], raw descriptors [B,256,H/8,W/8]."""
        relu, pool = F.relu, lambda t: F.max_pool2d(t, 2)
        x = pool(relu(self.conv1b(relu(self.conv1a(gray)))))
        x = pool(relu(self.conv2b(relu(self.conv2a(x)))))
        x = pool(relu(self.conv3b(relu(self.conv3a(x)))))
        x = relu(self.conv4b(relu(self.conv4a(x))))
        return self.convPb(relu(self.convPa(x))), self.convDb(relu(self.convDa(x)))


class SuperPoint(Extractor):
    name = "superpoint"
    dim = 256

    def __init__(self, weights: Optional[Path], max_keypoints: int = 2048, detection_threshold: float = 0.005,
                 nms_radius: int = 4, border: int = 4):
        super().__init__()
        if weights is None or not Path(weights).is_file():
            raise UserError(f"SuperPoint weights not found ({weights}); pass --superpoint-weights path/to/superpoint_v1.pth")
        self.net = SuperPointNet()
        try:
            self.net.load_state_dict(torch.load(weights, map_location="cpu"))
        except Exception as e:  # torch raises many types for a file that is not this state dict
            raise UserError(f"{weights}: not SuperPoint weights ({type(e).__name__})") from None
        self.eval()
        self.max_keypoints, self.threshold = max_keypoints, detection_threshold
        self.nms_radius, self.border = nms_radius, border

    def _network(self, images: Tensor):
        H, W = images.shape[-2:]
        x = F.interpolate(images.to(self.device), (max(8, H // 8 * 8), max(8, W // 8 * 8)), mode="bilinear",
                          align_corners=False)
        return self.net(0.299 * x[:, :1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3])

    @torch.inference_mode()
    def dense(self, images: Tensor, raw: bool = False) -> Tensor:
        desc = self._forward(images)[1]
        return desc if raw else F.normalize(desc, dim=1)

    @torch.inference_mode()
    def detect(self, image: Tensor) -> Keypoints:
        H, W = image.shape[-2:]
        semi, desc = self._forward(image[None])
        h8, w8 = semi.shape[-2:]
        heat = F.softmax(semi, 1)[0, :64].reshape(8, 8, h8, w8).permute(2, 0, 3, 1).reshape(h8 * 8, w8 * 8)
        idx, scores = nms_topk(heat, self.nms_radius, self.threshold, self.max_keypoints, self.border)
        kpts = (idx.float() + 0.5) * small_tensor([W / (w8 * 8), H / (h8 * 8)], idx)
        return Keypoints(kpts, scores, sample_descriptors(F.normalize(desc[0], dim=0), kpts, (W, H)), desc[0])
