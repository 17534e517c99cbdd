"""Exports in the dataset's own frame and units, for viewers and COLMAP tools.

- `splat.ply`: the map's Gaussians in the 3DGS (INRIA) layout that `ns-export gaussian-splat` writes, but
  moved out of nerfstudio's normalised frame: centres, scales and rotations transformed, and the
  view-dependent colour (spherical harmonics) rotated with them;
- `landmarks.ply`: the landmarks as a point cloud, with their votes and fused views as scalar fields
  and the colour of their Gaussian;
- `colmap/`: a COLMAP text model with the map's training cameras and the localized queries (one
  PINHOLE camera each, as the poses refer to undistorted images) and the landmarks as its points.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Sequence

import numpy as np
import pycolmap
import torch
from gsplat.cuda._torch_impl import _spherical_harmonics
from scipy.spatial.transform import Rotation
from torch import Tensor

from .common.cameras import PosedCamera, posed_reconstruction
from .common.geometry import SimilarityTransform

SH_C0 = 0.28209479177387814
"""The degree-0 spherical-harmonic basis value: colour = SH_C0 * f_dc + 0.5."""


def sh_rotation(R: Tensor, num_bases: int, samples: int = 64) -> Tensor:
    """[K,K] matrix A with SH_coefficients_in_frame_A = A @ coefficients_in_frame_B, for directions
    d_B = R d_A (R [3,3]), in gsplat's real SH basis. Solved by least squares on sampled directions: a
    rotation maps each degree's basis onto itself, so the fit is exact (block-diagonal A)."""
    g = torch.Generator().manual_seed(0)
    dirs = torch.nn.functional.normalize(torch.randn(samples, 3, generator=g, dtype=torch.float64), dim=-1)
    degree = int(round(num_bases ** 0.5)) - 1

    def basis(d: Tensor) -> Tensor:  # [S,3] -> [S,K]: Y_k(d), one coefficient set to 1 at a time
        eye = torch.eye(num_bases, dtype=torch.float64)[:, :, None].expand(num_bases, num_bases, 3)
        return _spherical_harmonics(degree, d[:, None].expand(-1, num_bases, 3), eye[None].expand(len(d), -1, -1, -1))[..., 0]

    return torch.linalg.lstsq(basis(dirs), basis(dirs @ R.double().T)).solution


def gaussians_in_dataset_frame(model, frame: SimilarityTransform) -> Dict[str, np.ndarray]:
    """The model's Gaussians moved to the dataset's frame, in the raw (pre-activation) parameters that
    3DGS files store: means [N,3], log-scales [N,3], quats [N,4] (wxyz), opacity logits [N,1],
    features_dc [N,3], features_rest [N,K-1,3]."""
    with torch.no_grad():
        R = frame.R.cpu()
        means = frame.points_to_dataset(model.means.detach().double().cpu())
        q = model.quats.detach().double().cpu()
        q = q / q.norm(dim=-1, keepdim=True)
        # A Gaussian's axes turn with the frame: R_dataset = R^T R_model.
        rot = Rotation.from_matrix(R.T.numpy()) * Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy())
        xyzw = rot.as_quat()
        dc = model.features_dc.detach().double().cpu()
        rest = model.features_rest.detach().double().cpu()
        if rest.shape[1] > 0:  # colour seen along d_dataset is the model's along d_model = R d_dataset
            coeffs = torch.einsum("jk,nkc->njc", sh_rotation(R, rest.shape[1] + 1), torch.cat([dc[:, None], rest], 1))
            dc, rest = coeffs[:, 0], coeffs[:, 1:]
        return {
            "means": means.numpy(),
            "scales": (model.scales.detach().double().cpu() - np.log(frame.scale)).numpy(),
            "quats": xyzw[:, [3, 0, 1, 2]],
            "opacities": model.opacities.detach().double().cpu().numpy(),
            "features_dc": dc.numpy(),
            "features_rest": rest.numpy(),
        }


def _write_ply(path: Path, columns: Dict[str, np.ndarray], types: Dict[str, str]) -> None:
    """A binary little-endian PLY of one vertex element; `types` maps each column to a PLY type
    (float, uchar, int). Written whole: a temporary file, then a rename."""
    np_types = {"float": "<f4", "uchar": "u1", "int": "<i4"}
    n = len(next(iter(columns.values())))
    record = np.empty(n, dtype=[(k, np_types[types[k]]) for k in columns])
    for k, v in columns.items():
        record[k] = v
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {types[k]} {k}" for k in columns] + ["end_header"]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    with open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        f.write(record.tobytes())
    os.replace(tmp, path)


def write_splat_ply(path: Path, g: Dict[str, np.ndarray], min_opacity_logit: float = -5.5373) -> int:
    """The 3DGS layout of ns-export / INRIA: x y z nx ny nz f_dc_* f_rest_* (channel-major) opacity
    scale_* rot_*. Like ns-export, Gaussians below 1/255 opacity (logit -5.5373) and non-finite ones are
    left out. Returns the number written."""
    n = len(g["means"])
    rest = g["features_rest"].transpose(0, 2, 1).reshape(n, -1)  # INRIA stores each channel's coefficients together
    cols: Dict[str, np.ndarray] = {"x": g["means"][:, 0], "y": g["means"][:, 1], "z": g["means"][:, 2]}
    cols.update({k: np.zeros(n) for k in ("nx", "ny", "nz")})
    cols.update({f"f_dc_{i}": g["features_dc"][:, i] for i in range(3)})
    cols.update({f"f_rest_{i}": rest[:, i] for i in range(rest.shape[1])})
    cols["opacity"] = g["opacities"][:, 0]
    cols.update({f"scale_{i}": g["scales"][:, i] for i in range(3)})
    cols.update({f"rot_{i}": g["quats"][:, i] for i in range(4)})
    keep = np.all([np.isfinite(v) for v in cols.values()], axis=0) & (cols["opacity"] >= min_opacity_logit)
    _write_ply(path, {k: v[keep] for k, v in cols.items()}, {k: "float" for k in cols})
    return int(keep.sum())


def base_colors(features_dc: np.ndarray, spherical_harmonics: bool = True) -> np.ndarray:
    """[N,3] uint8 view-independent colour of Gaussians: from their degree-0 SH coefficients, or from colour
    logits when the model has no SH (sh_degree 0)."""
    rgb = SH_C0 * features_dc + 0.5 if spherical_harmonics else 1 / (1 + np.exp(-features_dc))
    return np.clip(rgb * 255, 0, 255).round().astype(np.uint8)


def write_landmarks_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, votes: np.ndarray, views: np.ndarray) -> None:
    """Landmarks [L,3] with colour [L,3] uint8 and their K.C. votes and fused views as scalar fields."""
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2],
            "votes": votes, "views": views}
    types = {k: "float" for k in "xyz"} | {k: "uchar" for k in ("red", "green", "blue")} | {"votes": "int", "views": "int"}
    _write_ply(path, cols, types)


def write_colmap_model(folder: Path, cameras: Sequence[PosedCamera], points: np.ndarray, colors: np.ndarray) -> None:
    """A COLMAP text model (cameras.txt, images.txt, points3D.txt): one PINHOLE camera per image, and the
    points [P,3] with colours [P,3] uint8 (no tracks: they are landmarks, not triangulations)."""
    rec = posed_reconstruction(cameras)
    for p, rgb in zip(points, colors):
        rec.add_point3D(np.asarray(p, dtype=np.float64), pycolmap.Track(), np.asarray(rgb, dtype=np.uint8))
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder.with_name(f".tmp-{os.getpid()}-{folder.name}")
    tmp.mkdir(exist_ok=True)
    rec.write_text(tmp)
    for name in ("cameras.txt", "images.txt", "points3D.txt", "rigs.txt", "frames.txt"):
        if (tmp / name).exists():
            os.replace(tmp / name, folder / name)
    tmp.rmdir()
