"""A trained map's Gaussians and how they are rendered, without nerfstudio's model machinery.

`UlflocModel` (training) and `GaussianMap` (a finished run loaded for landmarks, localization and
export) render through the same `render_gaussians`. Loading a run as a `GaussianMap` skips importing
splatfacto, whose module compiles a function with torch.compile and so imports torch's compiler
(seconds of start-up for a command that renders a few views).
"""

from __future__ import annotations

import math
from typing import Dict, Literal, Mapping, Optional

import torch
from torch import Tensor

from ..common.device import to_device
from . import Backend, rasterize, resolve_backend

PARAMS = ("means", "scales", "quats", "features_dc", "features_rest", "opacities")
"""splatfacto's raw Gaussian parameters: means [N,3], log-scales [N,3], quats [N,4] (wxyz, unnormalised),
features_dc [N,3], features_rest [N,K-1,3] (SH coefficients, or colour logits without SH), opacity logits [N,1]."""


def eval_background(color: str) -> Tensor:
    """splatfacto's background [3] outside training: its viewer's grey-blue for "random", else the colour."""
    if color == "random":
        return torch.tensor([0.1490, 0.1647, 0.2157])
    from nerfstudio.utils.colors import get_color

    return get_color(color)


def render_gaussians(
    params: Mapping[str, Tensor],
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    render_mode: Literal["RGB", "RGB+ED"] = "RGB+ED",
    sh_degree: Optional[int] = None,
    rasterize_mode: Literal["classic", "antialiased"] = "antialiased",
    backend: Backend = "auto",
    absgrad: bool = False,
):
    """Rasterizes all Gaussians (no background added).

    Args:
        params: the raw parameters of `PARAMS`, or with `coeffs` [N,K,3] in place of features_dc and
            features_rest (`sh_coefficients`); their SH degree follows from K.
        viewmats: [C,4,4] OpenCV world-to-camera in the model's (nerfstudio) frame. Ks: [C,3,3]. Both go
            to the Gaussians' device without waiting (`common.device`; gsplat takes only CUDA tensors,
            nerfstudio's `Cameras.get_intrinsics_matrices` builds Ks on the CPU).
        sh_degree: SH degree to evaluate (default: all of the features').
    Returns:
        render [C,H,W,3 or 4] (RGB, then expected z-depth), alpha [C,H,W,1], meta.
    """
    means = params["means"]
    backend = resolve_backend(backend, means.is_cuda)
    viewmats, Ks = to_device(viewmats, means.device), to_device(Ks, means.device)
    colors = sh_coefficients(params)
    degree = math.isqrt(colors.shape[1]) - 1
    if degree > 0:
        colors = sh_colors(degree if sh_degree is None else sh_degree, colors, means, viewmats, backend)
    else:
        colors = torch.sigmoid(colors).squeeze(1)
    return rasterize(
        means=means,
        quats=params["quats"],
        scales=torch.exp(params["scales"]),
        opacities=torch.sigmoid(params["opacities"]).squeeze(-1),
        colors=colors,
        viewmats=viewmats,
        Ks=Ks,
        width=width,
        height=height,
        packed=False,
        near_plane=0.01,
        far_plane=1e10,
        render_mode=render_mode,
        sh_degree=None,
        sparse_grad=False,
        absgrad=absgrad,
        rasterize_mode=rasterize_mode,
        backend=backend,
    )


def sh_coefficients(params: Mapping[str, Tensor]) -> Tensor:
    """[N,K,3]: `coeffs` where a map keeps them whole (`GaussianMap`), else features_dc [N,3] and
    features_rest [N,K-1,3] concatenated, a copy in every render (45 MB at 233k Gaussians of degree 3, per
    render in flight)."""
    if "coeffs" in params:
        return params["coeffs"]
    return torch.cat([params["features_dc"][:, None, :], params["features_rest"]], dim=1)


def sh_colors(degree: int, coeffs: Tensor, means: Tensor, viewmats: Tensor, backend: Literal["gsplat", "torch"]) -> Tensor:
    """RGB [C,N,3] of SH coefficients [N,K,3] (up to `degree`) seen from each of the [C,4,4] viewmats, as
    gsplat's `rasterization` evaluates them, but with the camera centres from `linalg.inv_ex`: its
    `torch.inverse` reads an error flag back from the GPU, a host sync in every render (each training
    step and each localization render). Every Gaussian is evaluated, not only the visible ones, whose
    colours alone are drawn (the others' get no gradient either way)."""
    campos = torch.linalg.inv_ex(viewmats).inverse[:, :3, 3]
    dirs = means[None] - campos[:, None]  # [C,N,3]
    coeffs = coeffs.expand(len(viewmats), *coeffs.shape)
    if backend == "gsplat":
        from gsplat import spherical_harmonics
    else:
        from gsplat.cuda._torch_impl import _spherical_harmonics as spherical_harmonics
    return torch.clamp_min(spherical_harmonics(degree, dirs, coeffs) + 0.5, 0.0)


class GaussianMap(torch.nn.Module):
    """The Gaussians of a trained run for rendering alone: the parts of `UlflocModel` that landmarks,
    localization and export use (`render`, the parameters, `num_points`, `device`, `background`). The SH
    coefficients are kept as one [N,K,3] tensor (features_dc and features_rest are views of it), which
    renders use as they are."""

    def __init__(self, params: Dict[str, Tensor], rasterize_mode: Literal["classic", "antialiased"] = "antialiased",
                 backend: Backend = "auto", background: Optional[Tensor] = None):
        super().__init__()
        n, k = len(params["means"]), params["features_rest"].shape[1] + 1
        widths = {"means": (3,), "scales": (3,), "quats": (4,), "features_dc": (3,), "features_rest": (k - 1, 3), "opacities": (1,)}
        bad = [f"{p} {tuple(params[p].shape)}" for p in PARAMS if tuple(params[p].shape) != (n, *widths[p])]
        if bad or math.isqrt(k) ** 2 != k:
            raise ValueError(f"Gaussian parameters of inconsistent shapes ({', '.join(bad) or f'{k} SH coefficients'})")
        kept = {k: params[k] for k in ("means", "scales", "quats", "opacities")}
        kept["coeffs"] = sh_coefficients(params)
        self.gauss_params = torch.nn.ParameterDict({k: torch.nn.Parameter(v, requires_grad=False) for k, v in kept.items()})
        self.rasterize_mode, self.backend = rasterize_mode, backend
        self.register_buffer("background_color", eval_background("random") if background is None else background)

    @property
    def means(self) -> Tensor:
        return self.gauss_params["means"]

    @property
    def scales(self) -> Tensor:
        return self.gauss_params["scales"]

    @property
    def quats(self) -> Tensor:
        return self.gauss_params["quats"]

    @property
    def features_dc(self) -> Tensor:
        return self.gauss_params["coeffs"][:, 0]

    @property
    def features_rest(self) -> Tensor:
        return self.gauss_params["coeffs"][:, 1:]

    @property
    def opacities(self) -> Tensor:
        return self.gauss_params["opacities"]

    @property
    def num_points(self) -> int:
        return len(self.means)

    @property
    def device(self) -> torch.device:
        return self.means.device

    def render(self, viewmats: Tensor, Ks: Tensor, width: int, height: int,
               render_mode: Literal["RGB", "RGB+ED"] = "RGB+ED", sh_degree: Optional[int] = None):
        """`render_gaussians` of this map (see there), as `UlflocModel.render`."""
        return render_gaussians(self.gauss_params, viewmats, Ks, width, height, render_mode, sh_degree,
                                self.rasterize_mode, self.backend)
