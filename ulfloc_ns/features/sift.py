"""SIFT through OpenCV: sparse only (128-D RootSIFT descriptors)."""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .base import Extractor, Keypoints


class Sift(Extractor):
    name = "sift"
    dim = 128

    def __init__(self, max_keypoints: int = 2048):
        super().__init__()
        self._anchor = torch.nn.Parameter(torch.zeros(0), requires_grad=False)  # carries the device
        self.max_keypoints = max_keypoints

    def dense(self, images: Tensor, raw: bool = False) -> Tensor:
        raise ValueError("SIFT has no dense descriptors: use --features xfeat or superpoint for refinement")

    @torch.inference_mode()
    def detect(self, image: Tensor) -> Keypoints:
        gray = cv2.cvtColor((image.permute(1, 2, 0).cpu().numpy() * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
        kps, desc = cv2.SIFT_create(nfeatures=self.max_keypoints).detectAndCompute(gray, None)
        if desc is None:
            return Keypoints(torch.zeros(0, 2), torch.zeros(0), torch.zeros(0, self.dim))
        # OpenCV's pixel centres are integers; ours are at +0.5. RootSIFT: L1-normalise, then sqrt.
        xy = torch.tensor([k.pt for k in kps], dtype=torch.float32) + 0.5
        d = torch.from_numpy(desc)
        d = F.normalize(torch.sqrt(d / d.sum(-1, keepdim=True).clamp_min(1e-8)), dim=-1)
        return Keypoints(xy.to(self.device), torch.tensor([k.response for k in kps]).to(self.device), d.to(self.device))
