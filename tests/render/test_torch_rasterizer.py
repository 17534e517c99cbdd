"""The torch rasterizer against a naive dense compositor, and its gsplat-shaped meta."""

import math

import gsplat
import pytest
import torch
from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci

from ulfloc_ns.render import rasterize
from ulfloc_ns.render.torch_rasterizer import ALPHA_MAX, ALPHA_MIN, T_MIN, rasterization


def random_scene(n=300, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    means = (torch.randn(n, 3, generator=g) * 0.6 + torch.tensor([0.0, 0.0, 3.0])).to(dtype)
    quats = torch.randn(n, 4, generator=g).to(dtype)
    scales = (torch.rand(n, 3, generator=g) * 0.08 + 0.02).to(dtype)
    opac = (torch.rand(n, generator=g) * 0.9 + 0.05).to(dtype)
    colors = torch.rand(n, 3, generator=g).to(dtype)
    viewmats = torch.eye(4, dtype=dtype)[None]
    Ks = torch.tensor([[[60.0, 0, 33.0], [0, 60.0, 23.0], [0, 0, 1]]], dtype=dtype)
    return means, quats, scales, opac, colors, viewmats, Ks


def dense_reference(means, quats, scales, opac, colors, viewmats, Ks, W, H):
    """Every pixel composites every Gaussian, front to back, with the kernel's constants."""
    covars, _ = _quat_scale_to_covar_preci(quats, scales, True, False)
    radii, m2d, depths, conics, _ = _fully_fused_projection(means, covars, viewmats, Ks, W, H)
    vis = (radii[0] > 0).all(-1)
    order = torch.argsort(depths[0][vis])
    m2d, conics, o, c = m2d[0][vis][order], conics[0][vis][order], opac[vis][order], colors[vis][order]
    ys, xs = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    d = torch.stack([xs, ys], -1).reshape(-1, 1, 2).to(m2d.dtype) - m2d[None]
    sigma = 0.5 * (conics[:, 0] * d[..., 0] ** 2 + conics[:, 2] * d[..., 1] ** 2) + conics[:, 1] * d[..., 0] * d[..., 1]
    alpha = (o * torch.exp(-sigma)).clamp(max=ALPHA_MAX)
    alpha = torch.where((sigma >= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
    img = torch.zeros(H * W, 3, dtype=m2d.dtype)
    T = torch.ones(H * W, dtype=m2d.dtype)
    for k in range(len(o)):
        nxt = T * (1 - alpha[:, k])
        on = nxt > T_MIN
        img += (on * alpha[:, k] * T)[:, None] * c[k]
        T = torch.where(on, nxt, torch.zeros_like(T))  # a pixel that stopped stays stopped
    return img.reshape(H, W, 3)


@pytest.mark.parametrize("grad", [False, True])
def test_matches_dense_reference(grad):
    # Without a gradient the compositing takes its inference path (weights as transmittance differences);
    # 2,000 Gaussians stop some pixels at the kernel's transmittance bound.
    scene = random_scene(n=2000, seed=1)
    ref = dense_reference(*scene, 66, 46)
    out, alpha, _ = rasterization(*[x.requires_grad_(grad) for x in scene], 66, 46)
    assert (out[0] - ref).abs().max() < 1e-5
    assert out.requires_grad == grad


def test_independent_of_tile_size_and_chunking():
    scene = random_scene(n=2000, seed=1)
    a, _, _ = rasterization(*scene, 66, 46, render_mode="RGB+ED", tile_size=16)
    b, _, _ = rasterization(*scene, 66, 46, render_mode="RGB+ED", tile_size=8, max_pairs=5000)
    c, _, _ = rasterization(*scene, 66, 46, render_mode="RGB+ED", tile_size=4)
    assert (a - b).abs().max() < 1e-5 and (a - c).abs().max() < 1e-5


def test_expected_depth_and_background():
    # One large opaque disc facing the camera at z = 2: ED is 2 where covered, background elsewhere.
    means = torch.tensor([[0.0, 0.0, 2.0]])
    quats = torch.tensor([[1.0, 0, 0, 0]])
    scales = torch.tensor([[0.2, 0.2, 1e-3]])
    opac = torch.tensor([0.99])
    colors = torch.tensor([[1.0, 0.0, 0.0]])
    Ks = torch.tensor([[[50.0, 0, 32.0], [0, 50.0, 32.0], [0, 0, 1]]])
    bg = torch.tensor([[0.0, 0.0, 1.0]])
    out, alpha, _ = rasterization(means, quats, scales, opac, colors, torch.eye(4)[None], Ks, 64, 64,
                                  render_mode="RGB+ED", backgrounds=bg)
    centre, corner = out[0, 32, 32], out[0, 0, 0]
    assert torch.allclose(centre[3], torch.tensor(2.0), atol=1e-5)
    assert centre[0] > 0.9 and corner[2] > 0.99 and alpha[0, 0, 0, 0] < 1e-3


@pytest.mark.parametrize("param", [0, 1, 2, 3, 4])
def test_gradients_match_finite_differences(param):
    """The hand-written compositing backward, through every parameter (means, quats, scales, opacities,
    colours) and every output (colour, expected depth, alpha), against central differences."""
    scene = list(random_scene(n=40, seed=2, dtype=torch.float64))
    g = torch.Generator().manual_seed(param)
    w = torch.rand(1, 46, 66, 4, dtype=torch.float64, generator=g)
    wa = torch.rand(1, 46, 66, 1, dtype=torch.float64, generator=g)

    def loss(x):
        args = scene[:param] + [x] + scene[param + 1:]
        render, alpha, _ = rasterization(*args, 66, 46, render_mode="RGB+ED")
        return (render * w).sum() + (alpha * wa).sum()

    x = scene[param].clone().requires_grad_(True)
    loss(x).backward()
    eps = 1e-6
    for i in (0, 5, 17, 33):
        j = i % x.shape[1] if x.dim() > 1 else None
        at = (i, j) if j is not None else (i,)
        xp, xm = scene[param].clone(), scene[param].clone()
        xp[at] += eps
        xm[at] -= eps
        fd = (loss(xp) - loss(xm)) / (2 * eps)
        assert torch.isclose(x.grad[at], fd, rtol=1e-3, atol=1e-6), (at, x.grad[at], fd)


@pytest.mark.parametrize("depth", [1e-9, 0.0, -1e-9])
def test_a_gaussian_in_the_camera_plane_leaves_gradients_finite(depth):
    # Its projection overflows to inf/NaN; it must neither render nor send NaN back to the others
    # (one such Gaussian made a CPU training run's parameters NaN).
    scene = list(random_scene(n=50, seed=3))
    means = scene[0].clone()
    means[0] = torch.tensor([0.5, 0.2, depth])
    scene[2] = torch.full_like(scene[2], 0.2)
    params = [means] + scene[1:5]
    for p in params:
        p.requires_grad_(True)
    out, _, meta = rasterization(*params, *scene[5:], 66, 46)
    out.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in params)
    assert (meta["radii"][0, 0] == 0).all() and torch.isfinite(out).all()
    others, _, _ = rasterization(*[p.detach()[1:] for p in params], *scene[5:], 66, 46)
    assert (out - others).abs().max() < 1e-6


def test_radii_are_gsplat_cuda_opacity_aware_bounds():
    # gsplat 1.5's kernel: opacity < 1/255 is culled, else ceil(min(3.33, sqrt(2 ln(255 o))) x sigma_px).
    # Four round Gaussians 2 m ahead, sigma_px = sqrt((f s / z)^2 + eps2d).
    opac = torch.tensor([0.003, 0.01, 0.1, 0.9])
    means = torch.tensor([[-0.3, 0.0, 2.0], [-0.1, 0.0, 2.0], [0.1, 0.0, 2.0], [0.3, 0.0, 2.0]])
    quats = torch.tensor([[1.0, 0, 0, 0]]).expand(4, 4)
    scales = torch.full((4, 3), 0.02)
    colors = torch.rand(4, 3, generator=torch.Generator().manual_seed(0))
    Ks = torch.tensor([[[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]]])
    _, _, meta = rasterization(means, quats, scales, opac, colors, torch.eye(4)[None], Ks, 80, 60)
    sigma_px = math.sqrt((100.0 * 0.02 / 2.0) ** 2 + 0.3)
    extend = torch.sqrt(2 * torch.log(opac * 255).clamp_min(0)).clamp_max(3.33)
    expected = torch.where(opac < ALPHA_MIN, torch.zeros(4), torch.ceil(extend * sigma_px))
    radii = meta["radii"][0]
    radii = radii if radii.dim() == 2 else radii[:, None].expand(-1, 2)
    assert radii.tolist() == expected[:, None].expand(-1, 2).tolist()


def test_meta_has_installed_gsplat_layout_and_retains_grad():
    scene = random_scene()
    means = scene[0].clone().requires_grad_(True)
    out, _, meta = rasterization(means, *scene[1:], 66, 46)
    meta["means2d"].retain_grad()
    out.sum().backward()
    assert meta["means2d"].grad.shape == (1, 300, 2)
    expected = (1, 300, 2) if gsplat.__version__ >= "1.5" else (1, 300)
    assert tuple(meta["radii"].shape) == expected
    assert meta["width"] == 66 and meta["height"] == 46 and meta["n_cameras"] == 1


def test_cpu_calls_never_reach_gsplat_cuda():
    scene = random_scene(n=10)
    with pytest.raises(RuntimeError, match="CUDA backend"):
        gsplat.rasterization(*scene, 66, 46)
    out, _, _ = rasterize(*scene, 66, 46)  # auto -> torch on CPU tensors
    assert out.shape == (1, 46, 66, 3)
