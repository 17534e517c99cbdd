"""The training loss's SSIM against pytorch_msssim's, which splatfacto uses."""

import pytest
import torch
from pytorch_msssim import SSIM

from ulfloc_ns.common.ssim import FusedSSIM


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("size", [(120, 160), (37, 64)])
def test_fused_ssim_equals_pytorch_msssim_s_with_its_gradient(size, dtype):
    g = torch.Generator().manual_seed(0)
    X = torch.rand(1, 3, *size, generator=g).to(dtype)
    Y = (X + 0.1 * torch.randn(1, 3, *size, generator=g).to(dtype)).clamp(0, 1)
    values, grads = [], []
    for ssim in (SSIM(data_range=1.0, size_average=True, channel=3).to(dtype), FusedSSIM().to(dtype)):
        x, y = X.clone().requires_grad_(), Y.clone().requires_grad_()
        value = ssim(x, y)
        value.backward()
        values.append(value)
        grads.append((x.grad, y.grad))
    # float32: rounding (seen: values 6e-8 apart, gradients 9.5e-7 of their largest); float64: 2e-15
    tol = 2e-6 if dtype == torch.float32 else 1e-12
    assert 0.5 < values[0] < 0.99 and abs(values[0] - values[1]) < tol, values
    for a, b in zip(*grads):
        assert (a - b).abs().max() < tol * a.abs().max(), (a - b).abs().max()


def test_fused_ssim_gradient_passes_gradcheck():
    g = torch.Generator().manual_seed(1)
    X, Y = (torch.rand(1, 3, 16, 18, generator=g, dtype=torch.float64).requires_grad_() for _ in range(2))
    assert torch.autograd.gradcheck(FusedSSIM().double(), (X, Y))
