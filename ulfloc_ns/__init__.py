"""ulfloc_ns: a 3D Gaussian Splatting map (nerfstudio) as a camera relocalizer, after ULF-Loc."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ulfloc_ns")
except PackageNotFoundError:  # a source tree on PYTHONPATH (the GPU machine)
    __version__ = "0+source"
