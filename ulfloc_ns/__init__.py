"""ulfloc_ns: a 3D Gaussian Splatting map (nerfstudio) as a camera relocalizer, after ULF-Loc.

    import ulfloc_ns
    loc = ulfloc_ns.Localizer.from_run("outputs/.../config.yml")
    result = loc.localize("photo.jpg", "PINHOLE 640 480 525 525 320 240")  # or a [H,W,3] uint8 array
    if result.success:
        result.pose_w2c  # [4,4] world-to-camera in the dataset's frame
    else:
        result.failure_kind, result.failure
    for result in loc.localize_stream(frames, "PINHOLE 640 480 525 525 320 240"):  # a camera's frames, pipelined
        ...

`Localizer`, `LocalizeConfig`, `Camera` and `QueryResult` are imported on first use: nerfstudio imports
this package while it discovers plugins, and that must stay light.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ulfloc_ns")
except PackageNotFoundError:  # a source tree on PYTHONPATH (the GPU machine)
    __version__ = "0+source"


def _allow_nerfstudio_checkpoints() -> None:
    """nerfstudio 1.1.5 checkpoints hold numpy scalars (its schedulers' `_last_lr`). torch >= 2.6 loads
    with `weights_only=True` and refuses them, so `ns-eval`, `ns-export`, `ns-render`, `ns-viewer` and
    training resume fail on every run. nerfstudio imports this package when it reads a run's config.yml
    (and when it discovers plugins), before it loads the checkpoint: allowing numpy's scalar and dtype
    types here makes those tools work unchanged."""
    import numpy as np
    import torch

    if not hasattr(torch.serialization, "add_safe_globals"):
        return  # torch < 2.4 loads everything
    try:
        from numpy._core.multiarray import scalar  # numpy >= 2
    except ImportError:
        from numpy.core.multiarray import scalar
    allowed = [np.dtype, (scalar, "numpy.core.multiarray.scalar"), (scalar, "numpy._core.multiarray.scalar")]
    if hasattr(np, "dtypes"):  # numpy >= 1.25 pickles a dtype by its class
        allowed.append(type(np.dtype(np.float64)))
    try:
        torch.serialization.add_safe_globals(allowed)
    except (TypeError, AttributeError):  # torch 2.4-2.5 take no (object, name) pairs; weights_only is off there
        pass


_allow_nerfstudio_checkpoints()


_API = {"Localizer": "localization.localizer", "LocalizeConfig": "localization.localizer", "Camera": "common.cameras",
        "QueryResult": "common.results"}


def __getattr__(name: str):
    if name in _API:
        from importlib import import_module

        return getattr(import_module(f".{_API[name]}", __name__), name)
    raise AttributeError(f"module 'ulfloc_ns' has no attribute {name!r}")
