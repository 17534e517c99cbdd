"""The `ulfloc` model: nerfstudio's splatfacto made device-agnostic, offline and localization-ready.

Departures from `SplatfactoModel` (nerfstudio 1.1.5), and why:
- No hard-coded `.cuda()` (seed colours, intrinsics): the model trains and renders on the CPU too.
- Rendering goes through `ulfloc_ns.render.gaussians.render_gaussians`, as a loaded run's `GaussianMap`
  does: gsplat's CUDA kernels on a GPU, our torch rasterizer elsewhere (`rasterizer` field or
  `ULFLOC_RASTERIZER`).
- LPIPS is optional (`use_lpips`, off): torchmetrics downloads AlexNet weights to build it, and neither
  users' offline machines nor ours can. Without it, eval reports lpips as NaN, never a fake 0.
- Initial scales come from `common.blocks.knn` (scipy's k-d tree on the CPU, no scikit-learn), seed colours
  from the dataparser's points.
- Bilateral grid and crop-box rendering of splatfacto are not supported (not needed for localization).
- The training step avoids host syncs and small ops that splatfacto's makes (the same values): gsplat's
  running statistics accumulated densely (`DenseStatsStrategy`), a training view's K and size
  remembered, training PSNR without torchmetrics' stateful metric and only at logging steps. On a GPU
  the loop is bound by the CPU's issuing of kernels (session 28: the GPU busy a fifth of the time).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Literal, Optional, Tuple, Type, Union

import torch
from gsplat.strategy import DefaultStrategy
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.models.splatfacto import (
    RGB2SH,
    SplatfactoModel,
    SplatfactoModelConfig,
    num_sh_bases,
    random_quat_tensor,
)
from torch import Tensor

from .render import Backend
from .render.gaussians import eval_background, render_gaussians
from .common.blocks import knn
from .common.device import small_tensor
from .common.errors import UserError
from .common.geometry import opengl_c2w_to_viewmat, scale_intrinsics
from .common.ssim import FusedSSIM


@dataclass
class UlflocModelConfig(SplatfactoModelConfig):
    """Splatfacto's fields, plus the rasterizer choice and optional LPIPS (see the module docstring)."""

    _target: Type = field(default_factory=lambda: UlflocModel)
    rasterizer: Backend = "auto"
    """auto: gsplat on CUDA tensors, the torch rasterizer otherwise (ULFLOC_RASTERIZER overrides)."""
    use_lpips: bool = False
    """Build torchmetrics' LPIPS for eval (downloads AlexNet weights unless they are cached)."""
    build_landmarks: bool = False
    """After training, build landmarks.pt beside config.yml with `ns-localize build-landmarks` defaults."""
    rasterize_mode: Literal["classic", "antialiased"] = "antialiased"
    """Antialiased (as the paper's code): renders stay consistent when localization renders at another
    resolution than training did."""


class _NoLPIPS(torch.nn.Module):
    """Placeholder that reports LPIPS as not computed."""

    def forward(self, a: Tensor, b: Tensor) -> Tensor:
        return torch.tensor(float("nan"))


def _over_cameras(x: Tensor, reduce: Callable[..., Tensor]) -> Tensor:
    """[C,N] -> [N] by `reduce` over the cameras; a training step's one camera is its row as it is (no
    reduction kernel: the same values)."""
    return x[0] if len(x) == 1 else reduce(x, 0)


@dataclass
class DenseStatsStrategy(DefaultStrategy):
    """gsplat's DefaultStrategy with its running statistics (image-plane gradient norms, visibility
    counts, screen radii) accumulated densely over all Gaussians: the same values, without the boolean
    indexing of every visible Gaussian (three device-to-host syncs on every training step until
    `refine_stop_iter`), and the gradients' scaling to pixels one product with a remembered [2] tensor
    (gsplat: a copy and two in-place products of slices)."""

    _pixel_scales: Dict[tuple, Tensor] = field(default_factory=dict, init=False, repr=False)

    def _update_state(self, params: Dict[str, Tensor], state: Dict[str, Any], info: Dict[str, Any],
                      packed: bool = False) -> None:
        if packed:
            return super()._update_state(params, state, info, packed)
        grads = getattr(info[self.key_for_gradient], "absgrad" if self.absgrad else "grad")  # [C,N,2]
        for key in ("grad2d", "count", "radii")[: 3 if self.refine_scale2d_stop_iter > 0 else 2]:
            if state[key] is None:
                state[key] = torch.zeros(len(params["means"]), device=grads.device)
        sel = (info["radii"] > 0.0).all(dim=-1)  # [C,N]
        norms = torch.linalg.vector_norm(grads * self._pixel_scale(info, grads.device), dim=-1)  # [C,N]
        state["grad2d"] += _over_cameras(torch.where(sel, norms, 0.0), torch.sum)
        state["count"] += _over_cameras(sel, torch.sum)
        if self.refine_scale2d_stop_iter > 0:  # the largest over the cameras (gsplat: the last one written)
            radii = _over_cameras(torch.where(sel, info["radii"].max(dim=-1).values, 0), torch.amax)
            torch.maximum(state["radii"], radii / float(max(info["width"], info["height"])), out=state["radii"])

    def _pixel_scale(self, info: Dict[str, Any], device: torch.device) -> Tensor:
        """[2]: gsplat's factors from normalised image-plane gradients to pixels, W/2 and H/2 times the
        cameras (float32, as its in-place products round them), made once per image size."""
        key = (info["width"], info["height"], info["n_cameras"], device)
        if key not in self._pixel_scales:
            C = info["n_cameras"]
            factors = [info["width"] / 2.0 * C, info["height"] / 2.0 * C]
            self._pixel_scales[key] = small_tensor(factors, torch.empty(0, device=device))
        return self._pixel_scales[key]


class UlflocModel(SplatfactoModel):
    config: UlflocModelConfig

    def populate_modules(self) -> None:
        seed = self.seed_points
        if seed is not None and not self.config.random_init and len(seed[0]) > 0:
            means = seed[0].float()
            rgb = seed[1].float() / 255.0 if len(seed[1]) == len(means) else torch.rand(len(means), 3)
        else:
            means = (torch.rand(self.config.num_random, 3) - 0.5) * self.config.random_scale
            rgb = torch.rand(len(means), 3)
        n = len(means)
        dim_sh = num_sh_bases(self.config.sh_degree)
        features_dc = RGB2SH(rgb) if self.config.sh_degree > 0 else torch.logit(rgb, eps=1e-10)
        self.gauss_params = torch.nn.ParameterDict(
            {
                "means": torch.nn.Parameter(means),
                "scales": torch.nn.Parameter(torch.log(knn(means, means, 3, exclude_self=True)[0].mean(-1).clamp_min(1e-7))[:, None].repeat(1, 3)),
                "quats": torch.nn.Parameter(random_quat_tensor(n)),
                "features_dc": torch.nn.Parameter(features_dc),
                "features_rest": torch.nn.Parameter(torch.zeros(n, dim_sh - 1, 3)),
                "opacities": torch.nn.Parameter(torch.logit(0.1 * torch.ones(n, 1))),
            }
        )
        self.camera_optimizer = self.config.camera_optimizer.setup(num_cameras=self.num_train_data, device="cpu")

        from torchmetrics.image import PeakSignalNoiseRatio

        self.psnr = PeakSignalNoiseRatio(data_range=1.0)
        self.ssim = FusedSSIM()  # splatfacto's SSIM(data_range=1.0, size_average=True, channel=3), fewer ops
        if self.config.use_lpips:
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            self.lpips = LearnedPerceptualImagePatchSimilarity(normalize=True)
        else:
            self.lpips = _NoLPIPS()
        self.step = 0
        self.crop_box = None
        if self.config.use_bilateral_grid:
            raise UserError("--pipeline.model.use-bilateral-grid: ulfloc does not support the bilateral grid")
        self.background_color = eval_background(self.config.background_color)
        self._views: Dict[Tuple[int, float], Tuple[Tensor, int, int]] = {}  # (training view, scale) -> K, W, H
        self._viewmats: Dict[int, Tensor] = {}  # training view -> w2c
        self._gt_memo: Optional[Tuple[Tensor, Tensor, Tensor]] = None  # the last (image, background, gt)
        self._zero: Optional[Tensor] = None  # the zero scale-regularisation term, on the model's device
        # Whether this training step's metrics are logged (`UlflocTrainer` sets it before each step):
        # nerfstudio writes them at logging steps only, and only those steps compute them.
        self.log_metrics = True
        self.strategy = DenseStatsStrategy(
            prune_opa=self.config.cull_alpha_thresh,
            grow_grad2d=self.config.densify_grad_thresh,
            grow_scale3d=self.config.densify_size_thresh,
            grow_scale2d=self.config.split_screen_size,
            prune_scale3d=self.config.cull_scale_thresh,
            prune_scale2d=self.config.cull_screen_size,
            refine_scale2d_stop_iter=self.config.stop_screen_size_at,
            refine_start_iter=self.config.warmup_length,
            refine_stop_iter=self.config.stop_split_at,
            reset_every=self.config.reset_alpha_every * self.config.refine_every,
            refine_every=self.config.refine_every,
            pause_refine_after_reset=self.num_train_data + self.config.refine_every,
            absgrad=self.config.use_absgrad,
            revised_opacity=False,
            verbose=True,
        )
        self.strategy_state = self.strategy.initialize_state(scene_scale=1.0)

    def render(
        self,
        viewmats: Tensor,
        Ks: Tensor,
        width: int,
        height: int,
        render_mode: Literal["RGB", "RGB+ED"] = "RGB+ED",
        sh_degree: Optional[int] = None,
    ):
        """`ulfloc_ns.render.gaussians.render_gaussians` of the model's Gaussians (see there)."""
        return render_gaussians(self.gauss_params, viewmats, Ks, width, height, render_mode, sh_degree,
                                self.config.rasterize_mode, self.config.rasterizer, self.strategy.absgrad)

    def get_outputs(self, camera: Cameras) -> Dict[str, Union[Tensor, None]]:
        if self.training:
            assert camera.shape[0] == 1, "Only one camera at a time"
            c2w = self.camera_optimizer.apply_to_camera(camera)
        else:
            c2w = camera.camera_to_worlds
        K, W, H = self._intrinsics(camera, 1 / self._get_downscale_factor())
        self.last_size = (H, W)
        render_mode = "RGB+ED" if self.config.output_depth_during_training or not self.training else "RGB"
        sh = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        render, alpha, self.info = self.render(self._viewmat(camera, c2w), K, W, H, render_mode, sh)
        if self.training:
            self.strategy.step_pre_backward(self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info)
        background = self._get_background_color()
        rgb = torch.clamp(render[..., :3] + (1 - alpha) * background, 0.0, 1.0)
        depth = None
        if render_mode == "RGB+ED":
            depth = torch.where(alpha > 0, render[..., 3:4], render[..., 3:4].detach().max()).squeeze(0)
        if not self.training:
            background = background.expand(H, W, 3)
        return {"rgb": rgb.squeeze(0), "depth": depth, "accumulation": alpha.squeeze(0), "background": background}

    def _viewmat(self, camera: Cameras, c2w: Tensor) -> Tensor:
        """The [1,4,4] OpenCV world-to-camera matrix of c2w [1,3,4], remembered for a training view while
        the camera optimiser is off (its c2w is then the view's own, unchanged: 20 ops a step saved)."""
        fixed = self.training and self.config.camera_optimizer.mode == "off"
        idx = (camera.metadata or {}).get("cam_idx") if fixed else None
        if idx is None:
            return opengl_c2w_to_viewmat(c2w)
        if idx not in self._viewmats:
            self._viewmats[idx] = opengl_c2w_to_viewmat(c2w)
        return self._viewmats[idx]

    def _intrinsics(self, camera: Cameras, s: float) -> Tuple[Tensor, int, int]:
        """K [1,3,3], W and H of a one-camera `camera` at `s` times its resolution: what splatfacto gets
        from `rescale_output_resolution(s)`, `get_intrinsics_matrices()` and `width.item()`, remembered
        for a training view after its first step (on a GPU: no ops, and not the two host syncs of reading
        the size back; the viewer's cam_idx changes size, so only training views are remembered)."""
        key = ((camera.metadata or {}).get("cam_idx"), s) if self.training else (None, s)
        if key in self._views:
            return self._views[key]
        K = scale_intrinsics(camera.get_intrinsics_matrices(), s, s)
        size = torch.cat([camera.width.reshape(1), camera.height.reshape(1)]).cpu()
        W, H = (size * s).to(torch.int64).tolist()  # nerfstudio's float32 product, truncated
        if key[0] is not None:
            self._views[key] = K, W, H
        return K, W, H

    def _gt_rgb(self, image: Tensor, background: Tensor) -> Tensor:
        """splatfacto's ground truth for a step's loss and metrics (`get_gt_img`, composited on the step's
        background): made once for both, which ask with the same image and background tensors."""
        memo = self._gt_memo
        if memo is not None and memo[0] is image and memo[1] is background:
            return memo[2]
        gt = self.composite_with_background(self.get_gt_img(image), background)
        self._gt_memo = (image, background, gt)
        return gt

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        """splatfacto's losses, with the zero scale-regularisation term made on the device: splatfacto
        copies a CPU zero there at every step without the term (all of them by default), and PyTorch's
        copy from pageable memory to a GPU waits for that GPU's queue to drain (a sync per step)."""
        if self.config.use_scale_regularization and self.step % 10 == 0:
            return super().get_loss_dict(outputs, batch, metrics_dict)
        gt_img = self._gt_rgb(batch["image"], outputs["background"])
        pred_img = outputs["rgb"]
        if "mask" in batch:  # as splatfacto: masked pixels black in both
            mask = self._downscale_if_required(batch["mask"]).to(self.device)
            gt_img, pred_img = gt_img * mask, pred_img * mask
        l1 = torch.abs(gt_img - pred_img).mean()
        simloss = 1 - self.ssim(gt_img.permute(2, 0, 1)[None, ...], pred_img.permute(2, 0, 1)[None, ...])
        if self._zero is None or self._zero.device != self.device:
            self._zero = torch.zeros((), device=self.device)
        loss_dict = {"main_loss": (1 - self.config.ssim_lambda) * l1 + self.config.ssim_lambda * simloss,
                     "scale_reg": self._zero}
        if self.training:
            self.camera_optimizer.get_loss_dict(loss_dict)
        return loss_dict

    def get_metrics_dict(self, outputs, batch) -> Dict[str, Tensor]:
        """In training PSNR directly, not through torchmetrics' stateful metric (some 40 ops a step), outside
        autograd, and only at the steps whose metrics are logged (`log_metrics`; the others get the
        Gaussian count alone); evaluation as splatfacto's."""
        if not self.training or self.config.color_corrected_metrics:
            return super().get_metrics_dict(outputs, batch)
        if not self.log_metrics:
            return {"gaussian_count": self.num_points}
        gt = self._gt_rgb(batch["image"], outputs["background"])
        with torch.no_grad():
            psnr = -10 * torch.log10(torch.nn.functional.mse_loss(outputs["rgb"], gt))
        metrics = {"psnr": psnr, "gaussian_count": self.num_points}
        self.camera_optimizer.get_metrics_dict(metrics)
        return metrics

    def get_training_callbacks(self, attrs: TrainingCallbackAttributes) -> List[TrainingCallback]:
        cbs = super().get_training_callbacks(attrs)
        if self.config.build_landmarks and attrs.trainer is not None:
            cbs.append(TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN], self._build_landmarks, args=[attrs.trainer]))
        return cbs

    def _build_landmarks(self, trainer, step: int) -> None:
        """nerfstudio's after-training hook: the final checkpoint is written when it runs."""
        from .landmarks.build import LandmarkConfig, build_landmarks
        from .loading import TrainedMap

        ckpt = sorted(trainer.checkpoint_dir.glob("step-*.ckpt"))[-1]
        tm = TrainedMap.from_pipeline(trainer.config, trainer.pipeline, step, ckpt)
        build_landmarks(tm, LandmarkConfig(), str(self.device)).save(trainer.config.get_base_dir() / "landmarks.pt")
