"""The training loss's SSIM against pytorch_msssim's, which splatfacto uses."""

import pytest
import torch
from pytorch_msssim import SSIM

from ulfloc_ns.common.ssim import FusedSSIM


@pytest.mark.parametrize("size", [(120, 160), (37, 64)])
def test_fused_ssim_equals_pytorch_msssim_s_with_its_gradient(size):
    g = torch.Generator().manual_seed(0)
    X = torch.rand(1, 3, *size, generator=g)
    Y = (X + 0.1 * torch.randn(1, 3, *size, generator=g)).clamp(0, 1)
    values, grads = [], []
    for ssim in (SSIM(data_range=1.0, size_average=True, channel=3), FusedSSIM()):
        y = Y.clone().requires_grad_()
        value = ssim(X, y)
        value.backward()
        values.append(value)
        grads.append(y.grad)
    assert 0.5 < values[0] < 0.99 and abs(values[0] - values[1]) < 1e-6, values  # seen: 6e-8
    assert (grads[0] - grads[1]).abs().max() < 1e-6 * grads[0].abs().max(), (grads[0] - grads[1]).abs().max()
