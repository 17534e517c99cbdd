"""nerfstudio's full-image datamanager, with each training view's camera made once.

Stock `next_train` slices the training `Cameras` and moves the slice to the device at every step: a new
TensorDataclass whose fields are broadcast and copied again, some 50 small torch ops of the ~200 that a
training step issues outside the rasterizer (`scripts/op_counts.py train`), each a dispatch or a
kernel launch that the CPU pays for on a GPU, where the step is bound by the CPU issuing kernels
(docs/benchmarks.md, sessions 28 and 31). The views, their order and the images are the stock ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Tuple, Type

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager, FullImageDatamanagerConfig

from .common.device import to_device


@dataclass
class UlflocDatamanagerConfig(FullImageDatamanagerConfig):
    _target: Type = field(default_factory=lambda: UlflocDatamanager)


class UlflocDatamanager(FullImageDatamanager):
    config: UlflocDatamanagerConfig

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._cameras: Dict[int, Cameras] = {}

    def next_train(self, step: int) -> Tuple[Cameras, Dict]:
        """The next training view (nerfstudio's order) as a one-camera `Cameras` on the device, made the
        first time the view comes and handed out again after; the model must not change it in place
        (ours does not: it reads the camera's K and size once per view too, `UlflocModel._intrinsics`)."""
        image_idx = self.train_unseen_cameras.pop(0)
        if len(self.train_unseen_cameras) == 0:
            self.train_unseen_cameras = self.sample_train_cameras()
        data = self.cached_train[image_idx].copy()  # a new dict: the cached one is not mutated
        # Over 500 training images nerfstudio caches them pinned in host memory: copied without waiting
        # for the GPU (a plain .to from pinned memory waits for the copy)
        data["image"] = to_device(data["image"], self.device)
        if image_idx not in self._cameras:
            camera = self.train_cameras[image_idx : image_idx + 1].to(self.device)
            camera.metadata = {**(camera.metadata or {}), "cam_idx": image_idx}
            self._cameras[image_idx] = camera
        return self._cameras[image_idx], data
