"""SSIM as splatfacto's loss and metric compute it (pytorch_msssim's `SSIM(data_range=1.0, channel=3)`),
in fewer ops: a training step on a GPU is bound by the CPU issuing kernels (docs/benchmarks.md, sessions
28, 31 and 34). The Gaussian blurs of X, Y, X^2 + Y^2 and XY (the blur is linear: the two variances only
enter summed) run as one grouped separable convolution, and the gradient is written out
(`_SSIM.backward`) instead of autograd's replay of every elementwise op. A loss term `1 - SSIM` and its
backward pass took 100 top-level torch ops with pytorch_msssim, 77 with the five blurs grouped and
autograd, 48 now (a CPU profile; a GPU runs the same ops)."""

from __future__ import annotations

from typing import Tuple

import torch
import torch.nn.functional as F
from torch import Tensor


def _blur(x: Tensor, win_h: Tensor, win_w: Tensor) -> Tensor:
    """The valid part of a separable blur of x [N,G,H,W] by win_h [G,1,k,1], then win_w [G,1,1,k]
    (pytorch_msssim's order)."""
    return F.conv2d(F.conv2d(x, win_h, groups=len(win_h)), win_w, groups=len(win_w))


def _blur_adjoint(g: Tensor, win_h: Tensor, win_w: Tensor) -> Tensor:
    """The gradient of `_blur`'s input [N,G,H,W] from its output's gradient g [N,G,H-k+1,W-k+1]."""
    return F.conv_transpose2d(F.conv_transpose2d(g, win_w, groups=len(win_w)), win_h, groups=len(win_h))


class _SSIM(torch.autograd.Function):
    """Mean SSIM of X, Y [N,C,H,W] with the window win_h [4C,1,k,1] x win_w [4C,1,1,k], its gradient
    written out (`scale` [1,4C,1,1]: the factors 2, 2, -1, 2 of the four maps' derivatives below).

    With mu_x, mu_y, s, c the blurred X, Y, X^2 + Y^2, XY and p = mu_x mu_y, q = mu_x^2 + mu_y^2:
    SSIM = A B / (E D), A = 2p + C1, B = 2(c - p) + C2, E = q + C1, D = s - q + C2. Its derivatives:
    d/dmu_x = 2 (mu_y (B - A) / (E D) + mu_x SSIM (1/D - 1/E)) (mu_x and mu_y swapped for d/dmu_y),
    d/ds = -SSIM / D, d/dc = 2 A / (E D); then through the blur's adjoint to the four maps, and
    d/dX = d/dmu_x + 2 X d/d(X^2 + Y^2) + Y d/d(XY)."""

    @staticmethod
    def forward(ctx, X: Tensor, Y: Tensor, win_h: Tensor, win_w: Tensor, scale: Tensor, C1: float, C2: float) -> Tensor:
        stack = torch.cat([X, Y, torch.addcmul(X * X, Y, Y), X * Y], dim=1)  # [N,4C,H,W]
        mu_x, mu_y, s, c = _blur(stack, win_h, win_w).chunk(4, dim=1)
        p = mu_x * mu_y
        q = torch.addcmul(mu_x * mu_x, mu_y, mu_y)
        A, B = p.mul(2).add_(C1), (c - p).mul_(2).add_(C2)
        E, D = q + C1, (s - q).add_(C2)
        inv = (E * D).reciprocal_()
        ssim = A * B * inv
        ctx.save_for_backward(X, Y, win_h, win_w, scale, mu_x, mu_y, A, B, E, D, inv, ssim)
        return ssim.mean()

    @staticmethod
    def backward(ctx, grad: Tensor):
        X, Y, win_h, win_w, scale, mu_x, mu_y, A, B, E, D, inv, ssim = ctx.saved_tensors
        inv_D = D.reciprocal()
        t1, t2 = (B - A) * inv, ssim * (inv_D - E.reciprocal())
        # d/dmu_x, d/dmu_y, d/ds, d/dc, each without its factor in `scale`
        maps = torch.cat([torch.addcmul(mu_y * t1, mu_x, t2), torch.addcmul(mu_x * t1, mu_y, t2), ssim * inv_D, A * inv], 1)
        maps.mul_(scale * (grad / ssim.numel()))
        d_mu_x, d_mu_y, d_s, d_c = _blur_adjoint(maps, win_h, win_w).chunk(4, dim=1)
        dX = torch.addcmul(torch.addcmul(d_mu_x, X, d_s, value=2), Y, d_c) if ctx.needs_input_grad[0] else None
        dY = torch.addcmul(torch.addcmul(d_mu_y, Y, d_s, value=2), X, d_c) if ctx.needs_input_grad[1] else None
        return dX, dY, None, None, None, None, None


class FusedSSIM(torch.nn.Module):
    def __init__(self, channel: int = 3, win_size: int = 11, win_sigma: float = 1.5, K: Tuple[float, float] = (0.01, 0.03)):
        """pytorch_msssim's window (size, sigma) and constants K, for [N,channel,H,W] images in [0,1]."""
        super().__init__()
        x = torch.arange(win_size, dtype=torch.float) - win_size // 2
        g = torch.exp(-(x**2) / (2 * win_sigma**2))
        g = (g / g.sum()).reshape(1, 1, 1, win_size).repeat(4 * channel, 1, 1, 1)  # [4C,1,1,win]
        # not in checkpoints: splatfacto's SSIM had none
        self.register_buffer("win_w", g, persistent=False)
        self.register_buffer("win_h", g.transpose(2, 3).contiguous(), persistent=False)
        self.register_buffer("scale", torch.tensor([2.0, 2.0, -1.0, 2.0]).repeat_interleave(channel).view(1, -1, 1, 1),
                             persistent=False)
        self.C1, self.C2 = K[0] ** 2, K[1] ** 2

    def forward(self, X: Tensor, Y: Tensor) -> Tensor:
        """Mean SSIM over channels and valid pixels of X, Y [N,C,H,W] (a 0-dim tensor)."""
        consts = (self.win_h, self.win_w, self.scale)
        if consts[0].dtype != X.dtype:
            consts = tuple(c.to(X.dtype) for c in consts)
        return _SSIM.apply(X, Y, *consts, self.C1, self.C2)
