"""SSIM as splatfacto's loss and metric compute it (pytorch_msssim's `SSIM(data_range=1.0, channel=3)`),
in fewer ops: the five Gaussian blurs (of X, Y, X^2, Y^2 and XY) as one grouped separable convolution,
and the window a buffer on the images' device. pytorch_msssim blurs each of the five in two convolutions
of its own and copies its CPU window to the device at every call: some 20 ops more per training step,
where a GPU's step is bound by the CPU issuing kernels (docs/benchmarks.md, sessions 28 and 31)."""

from __future__ import annotations

from typing import Tuple

import torch
import torch.nn.functional as F
from torch import Tensor


class FusedSSIM(torch.nn.Module):
    def __init__(self, channel: int = 3, win_size: int = 11, win_sigma: float = 1.5, K: Tuple[float, float] = (0.01, 0.03)):
        """pytorch_msssim's window (size, sigma) and constants K, for [N,channel,H,W] images in [0,1]."""
        super().__init__()
        x = torch.arange(win_size, dtype=torch.float) - win_size // 2
        g = torch.exp(-(x**2) / (2 * win_sigma**2))
        g = (g / g.sum()).reshape(1, 1, 1, win_size).repeat(5 * channel, 1, 1, 1)  # [5C,1,1,win]
        self.register_buffer("win", g, persistent=False)  # not in checkpoints: splatfacto's SSIM had none
        self.C1, self.C2 = K[0] ** 2, K[1] ** 2

    def forward(self, X: Tensor, Y: Tensor) -> Tensor:
        """Mean SSIM over channels and valid pixels of X, Y [N,C,H,W] (a 0-dim tensor)."""
        groups = self.win.shape[0]
        win = self.win.to(X.dtype)
        stack = torch.cat([X, Y, X * X, Y * Y, X * Y], dim=1)  # [N,5C,H,W]
        # along H, then W (pytorch_msssim's order); no padding: the valid part
        blurred = F.conv2d(F.conv2d(stack, win.transpose(2, 3), groups=groups), win, groups=groups)
        mu1, mu2, xx, yy, xy = blurred.chunk(5, dim=1)
        mu1_sq, mu2_sq, mu1_mu2 = mu1 * mu1, mu2 * mu2, mu1 * mu2
        cs = (2 * (xy - mu1_mu2) + self.C2) / ((xx - mu1_sq) + (yy - mu2_sq) + self.C2)
        return ((2 * mu1_mu2 + self.C1) / (mu1_sq + mu2_sq + self.C1) * cs).mean()
