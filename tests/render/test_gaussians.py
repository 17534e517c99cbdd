"""render_gaussians' colours, evaluated from the SH coefficients before rasterizing, against the
rasterizer's own SH evaluation (gsplat's `rasterization(sh_degree=...)`, here our torch rasterizer's)."""

import math

import pytest
import torch

from ulfloc_ns.render.gaussians import render_gaussians
from ulfloc_ns.render.torch_rasterizer import rasterization


def raw_params(n: int = 400, degree: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2
    return {"means": torch.randn(n, 3, generator=g) * 0.6 + torch.tensor([0.0, 0.0, 3.0]),
            "scales": torch.log(torch.rand(n, 3, generator=g) * 0.08 + 0.02),
            "quats": torch.randn(n, 4, generator=g),
            "features_dc": torch.randn(n, 3, generator=g),
            "features_rest": torch.randn(n, k - 1, 3, generator=g) * 0.3,
            "opacities": torch.randn(n, 1, generator=g)}


def turned_cameras() -> torch.Tensor:
    """Two world-to-camera matrices whose centres are away from the origin, so that view directions differ."""
    views = []
    for angle, shift in ((0.1, (0.2, -0.1, 0.3)), (-0.15, (-0.3, 0.1, -0.2))):
        c, s = math.cos(angle), math.sin(angle)
        m = torch.eye(4)
        m[:3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        m[:3, 3] = torch.tensor(shift)
        views.append(m)
    return torch.stack(views)


@pytest.mark.parametrize("sh_degree", [None, 1])
def test_colours_before_rasterizing_equal_the_rasterizers_own(sh_degree):
    params = {k: v.requires_grad_() for k, v in raw_params().items()}
    viewmats = turned_cameras()
    Ks = torch.tensor([[60.0, 0, 33.0], [0, 60.0, 23.0], [0, 0, 1]]).expand(2, 3, 3)
    ours, alpha, _ = render_gaussians(params, viewmats, Ks, 66, 46, backend="torch", sh_degree=sh_degree)
    grads = torch.autograd.grad(ours.sum() + alpha.sum(), list(params.values()))

    coeffs = torch.cat([params["features_dc"][:, None], params["features_rest"]], 1)
    ref, ref_alpha, _ = rasterization(params["means"], params["quats"], torch.exp(params["scales"]),
                                      torch.sigmoid(params["opacities"]).squeeze(-1), coeffs, viewmats, Ks, 66, 46,
                                      near_plane=0.01, far_plane=1e10, render_mode="RGB+ED", rasterize_mode="antialiased",
                                      sh_degree=3 if sh_degree is None else sh_degree)
    ref_grads = torch.autograd.grad(ref.sum() + ref_alpha.sum(), list(params.values()))
    assert ours.shape == (2, 46, 66, 4) and ref[..., :3].std() > 0.05
    assert torch.equal(ours, ref) and torch.equal(alpha, ref_alpha)
    for name, a, b in zip(params, grads, ref_grads):  # the means' gradients add the cameras' terms in another order
        assert torch.allclose(a, b, rtol=1e-6, atol=1e-6 * b.abs().max()), name
