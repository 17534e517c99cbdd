"""Image-quality metrics of a trained map on its own splits."""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
import torch


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two float images in [0,1]."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else -10.0 * np.log10(mse)


def split_psnr(tm, split: Literal["train", "test"] = "test") -> float:
    """Mean PSNR of the model's renders against the split's (undistorted) images, for a `TrainedMap`."""
    outputs, model = tm.split_outputs(split), tm.model
    was_training = model.training
    model.eval()
    values = []
    for i, path in enumerate(outputs.image_filenames):
        gt = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        with torch.no_grad():
            out = model.get_outputs_for_camera(outputs.cameras[i : i + 1].to(model.device))
        values.append(psnr(out["rgb"].cpu().numpy(), gt))
    model.train(was_training)
    return float(np.mean(values))
