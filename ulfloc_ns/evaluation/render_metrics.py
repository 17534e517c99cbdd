"""Image-quality metrics of a trained map on its own splits."""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from ..common.geometry import opengl_c2w_to_viewmat
from ..common.images import read_image


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two float images in [0,1]."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def split_psnr(tm, split: Literal["train", "test"] = "test") -> float:
    """Mean PSNR of the model's renders (on its eval background) against the split's (undistorted)
    images, for a `TrainedMap`."""
    outputs, model = tm.split_outputs(split), tm.model
    values = []
    for i, path in enumerate(outputs.image_filenames):
        gt = read_image(path).astype(np.float32) / 255.0
        camera = outputs.cameras[i : i + 1].to(model.device)
        with torch.no_grad():
            render, alpha, _ = model.render(opengl_c2w_to_viewmat(camera.camera_to_worlds), camera.get_intrinsics_matrices(),
                                            gt.shape[1], gt.shape[0], "RGB")
            rgb = (render[0] + (1 - alpha[0]) * model.background_color.to(model.device)).clamp(0, 1)
        values.append(psnr(rgb.cpu().numpy(), gt))
    return float(np.mean(values))
