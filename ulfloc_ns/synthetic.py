"""Procedural test scenes made of ground-truth Gaussians: a textured box room with a few boxes inside.

Walls carry value noise, stripes, blobs, squares and small dots so that keypoint detectors fire. Every
surface Gaussian is a flat disc whose smallest axis is the surface normal, so the fusion weights |n . d|
of the landmark stage are known exactly. Cameras walk a circle inside the room looking outwards; every
`test_every`-th view is a query. The scene is written as a posed COLMAP folder (`posed-colmap-data`):

    <root>/images/frame_XXXX.png      rendered RGB
    <root>/depths/frame_XXXX.npy      rendered z-depth (float32, scene units)
    <root>/sparse/0/*.txt             PINHOLE camera, exact poses, seed points (noisy Gaussian centres)
    <root>/list_test.txt              query names
    <root>/gaussians.npz              the ground-truth Gaussians
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Tuple

import cv2
import numpy as np
import torch

from .common.geometry import rotmat_to_qvec
from .render.torch_rasterizer import rasterization


@dataclass
class SyntheticConfig:
    seed: int = 0
    width: int = 160
    height: int = 120
    focal: float = 130.0
    principal_offset: Tuple[float, float] = (1.5, -1.0)
    """Principal point offset from the image centre in pixels, so that code ignoring it is caught."""
    num_views: int = 40
    test_every: int = 5
    room: Tuple[float, float, float] = (4.0, 4.0, 2.5)
    spacing: float = 0.045
    """Distance between neighbouring surface Gaussians (scene units)."""
    disc_scale: float = 0.5
    """Disc scale (sigma) over spacing. Where two discs overlap, 3DGS blends them in the order of their
    centres' depths, which changes with the view: small discs keep colour edges where they are."""
    num_boxes: int = 3
    orbit_radius: float = 0.7
    num_seed_points: int = 30000
    dots_per_m2: float = 120.0
    """Small high-contrast discs on every face: point features whose centres are Gaussian centres, as in a
    trained map where small Gaussians gather at corners and blobs (the premise of Keypoint-Consensus)."""
    dot_sigma: float = 0.015


@dataclass
class Gaussians:
    """Activated Gaussian parameters. means [N,3], quats [N,4] wxyz, scales [N,3], opacities [N], rgb [N,3]."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    rgb: torch.Tensor

    @property
    def normals(self) -> torch.Tensor:
        """[N,3] unit normals (the smallest-scale axis)."""
        from gsplat.cuda._torch_impl import _quat_to_rotmat

        R = _quat_to_rotmat(self.quats)
        return R.gather(2, self.scales.argmin(-1)[:, None, None].expand(-1, 3, 1)).squeeze(-1)

    def render(self, viewmats: torch.Tensor, Ks: torch.Tensor, width: int, height: int, render_mode: str = "RGB+ED"):
        """The Gaussians as a map, with `UlflocModel.render`'s signature: render [C,H,W,3 or 4], alpha
        [C,H,W,1], meta (no background; viewmats [C,4,4] OpenCV w2c, Ks [C,3,3])."""
        return rasterization(self.means, self.quats, self.scales, self.opacities, self.rgb, viewmats, Ks, width,
                             height, render_mode=render_mode)


@dataclass
class SyntheticScene:
    gaussians: Gaussians
    viewmats: torch.Tensor  # [V,4,4] OpenCV w2c
    K: torch.Tensor  # [3,3]
    width: int
    height: int
    names: List[str]
    test_ids: List[int]
    images: np.ndarray  # [V,H,W,3] uint8
    depths: np.ndarray  # [V,H,W] float32


def _texture(rng: np.random.Generator, u: np.ndarray, v: np.ndarray, size: Tuple[float, float]) -> np.ndarray:
    """RGB in [0,1] at face coordinates (u, v) in scene units: noise + stripes + blobs + squares."""
    rgb = np.zeros(u.shape + (3,))
    for cell, amp in ((0.6, 0.5), (0.2, 0.35)):
        gw, gh = int(size[0] / cell) + 2, int(size[1] / cell) + 2
        grid = rng.random((gh, gw, 3))
        fu, fv = u / cell, v / cell
        i0, j0 = np.floor(fv).astype(int), np.floor(fu).astype(int)
        a, b = (fv - i0)[..., None], (fu - j0)[..., None]
        rgb += amp * ((1 - a) * (1 - b) * grid[i0, j0] + (1 - a) * b * grid[i0, j0 + 1]
                      + a * (1 - b) * grid[i0 + 1, j0] + a * b * grid[i0 + 1, j0 + 1])
    period, angle = rng.uniform(0.15, 0.4), rng.uniform(0, np.pi)
    stripes = np.sin(2 * np.pi * (u * np.cos(angle) + v * np.sin(angle)) / period) > 0.3
    rgb[stripes] *= 0.55
    area = size[0] * size[1]
    for _ in range(int(6 * area)):
        c, r, col = rng.random(2) * size, rng.uniform(0.04, 0.2), rng.random(3)
        rgb[(u - c[0]) ** 2 + (v - c[1]) ** 2 < r * r] = col
    for _ in range(int(4 * area)):
        c, r, col = rng.random(2) * size, rng.uniform(0.05, 0.15), rng.random(3)
        rgb[(np.abs(u - c[0]) < r) & (np.abs(v - c[1]) < r)] = col
    return np.clip(rgb, 0, 1)


def _face(rng, origin, axis_u, axis_v, spacing, disc_scale: float = 0.5, dots_per_m2: float = 0.0,
          dot_sigma: float = 0.015, viewpoint: np.ndarray = np.zeros(3)) -> Tuple[np.ndarray, ...]:
    """Flat Gaussians tiling the parallelogram origin + s*axis_u + t*axis_v, s, t in [0,1], plus random
    dots lifted 2 mm towards `viewpoint` so that they lie on top of the tiling."""
    lu, lv = np.linalg.norm(axis_u), np.linalg.norm(axis_v)
    nu, nv = max(int(lu / spacing), 1), max(int(lv / spacing), 1)
    s, t = np.meshgrid((np.arange(nu) + 0.5) / nu, (np.arange(nv) + 0.5) / nv)
    s, t = s.ravel(), t.ravel()
    # Jitter breaks the grid's regularity, which would otherwise alias into repeated keypoints.
    s = s + rng.uniform(-0.2, 0.2, s.shape) / nu
    t = t + rng.uniform(-0.2, 0.2, t.shape) / nv
    means = origin + s[:, None] * axis_u + t[:, None] * axis_v
    eu, ev = axis_u / lu, axis_v / lv
    n = np.cross(eu, ev)
    R = np.stack([eu, ev, n], axis=1)
    q = rotmat_to_qvec(R) if np.linalg.det(R) > 0 else rotmat_to_qvec(R * np.array([1, 1, -1]))
    quats = np.repeat(q[None], len(means), 0)
    scales = np.repeat(np.array([[disc_scale * lu / nu, disc_scale * lv / nv, 0.002]]), len(means), 0)
    rgb = _texture(rng, s * lu, t * lv, (lu, lv))
    num_dots = rng.poisson(dots_per_m2 * lu * lv)
    if num_dots:
        margin = 2 * dot_sigma / np.array([lu, lv])
        st = rng.uniform(margin, 1 - margin, (num_dots, 2))
        side = np.sign((viewpoint - origin) @ n) or 1.0
        dots = origin + st[:, :1] * axis_u + st[:, 1:] * axis_v + 0.002 * side * n
        # Dark or light against a mid-grey mean, so each dot stands out from the smooth tiling.
        col = np.where(rng.random((num_dots, 1)) < 0.5, 0.05, 0.95) * rng.uniform(0.6, 1.0, (num_dots, 3))
        means = np.concatenate([means, dots])
        quats = np.concatenate([quats, np.repeat(q[None], num_dots, 0)])
        scales = np.concatenate([scales, np.repeat(np.array([[dot_sigma, dot_sigma, 0.002]]), num_dots, 0)])
        rgb = np.concatenate([rgb, col])
    return means, quats, scales, rgb


def _box_faces(lo: np.ndarray, hi: np.ndarray) -> List[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The six faces of an axis-aligned box as (origin, axis_u, axis_v)."""
    d = hi - lo
    ex, ey, ez = np.diag(d)
    return [
        (lo, ex, ez), (lo + ey, ex, ez), (lo, ey, ez), (lo + ex, ey, ez), (lo, ex, ey), (lo + ez, ex, ey),
    ]


def make_gaussians(cfg: SyntheticConfig) -> Gaussians:
    rng = np.random.default_rng(cfg.seed)
    room = np.array(cfg.room)
    half = np.array([room[0] / 2, room[1] / 2, 0.0])
    faces = _box_faces(-half, room - half)
    for _ in range(cfg.num_boxes):
        ang = rng.uniform(0, 2 * np.pi)
        centre = np.array([np.cos(ang), np.sin(ang), 0.0]) * rng.uniform(1.2, 1.5)
        size = rng.uniform([0.3, 0.3, 0.5], [0.5, 0.5, 1.1])
        lo = centre - np.array([size[0], size[1], 0]) / 2
        faces += _box_faces(lo, lo + size)
    eye = np.array([0.0, 0.0, 1.1])  # the middle of the camera orbit
    parts = [_face(rng, o, u, v, cfg.spacing, cfg.disc_scale, cfg.dots_per_m2, cfg.dot_sigma, eye) for o, u, v in faces]
    cat = [torch.tensor(np.concatenate([p[i] for p in parts]), dtype=torch.float32) for i in range(4)]
    return Gaussians(cat[0], cat[1], cat[2], torch.full((len(cat[0]),), 0.98), cat[3])


def make_cameras(cfg: SyntheticConfig) -> torch.Tensor:
    """[V,4,4] OpenCV world-to-camera poses on an orbit, looking outwards with some wobble."""
    views = []
    for i in range(cfg.num_views):
        th = 2 * np.pi * i / cfg.num_views
        pos = np.array([cfg.orbit_radius * np.cos(th), cfg.orbit_radius * np.sin(th), 1.1 + 0.15 * np.sin(3 * th)])
        yaw = th + 0.35 * np.sin(2 * th)
        pitch = -0.1 + 0.1 * np.cos(5 * th)
        f = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
        right = np.cross(f, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(f, right)
        R_c2w = np.stack([right, down, f], axis=1)
        w2c = np.eye(4)
        w2c[:3, :3] = R_c2w.T
        w2c[:3, 3] = -R_c2w.T @ pos
        views.append(w2c)
    return torch.tensor(np.stack(views), dtype=torch.float32)


def render_views(g: Gaussians, viewmats: torch.Tensor, K: torch.Tensor, width: int, height: int):
    """RGB [V,H,W,3] in [0,1] (black background) and z-depth [V,H,W] of the ground-truth Gaussians."""
    rgbs, depths = [], []
    with torch.no_grad():
        for vm in viewmats:
            out, alpha, _ = g.render(vm[None], K[None], width, height)
            rgbs.append(out[0, ..., :3].clamp(0, 1))
            depths.append(torch.where(alpha[0, ..., 0] > 0.5, out[0, ..., 3], torch.zeros(())))
    return torch.stack(rgbs), torch.stack(depths)


def generate(cfg: SyntheticConfig = SyntheticConfig()) -> SyntheticScene:
    g = make_gaussians(cfg)
    viewmats = make_cameras(cfg)
    cx = cfg.width / 2 + cfg.principal_offset[0]
    cy = cfg.height / 2 + cfg.principal_offset[1]
    K = torch.tensor([[cfg.focal, 0, cx], [0, cfg.focal, cy], [0, 0, 1.0]])
    rgb, depth = render_views(g, viewmats, K, cfg.width, cfg.height)
    names = [f"frame_{i:04d}.png" for i in range(cfg.num_views)]
    test_ids = list(range(0, cfg.num_views, cfg.test_every))
    images = (rgb.numpy() * 255).round().astype(np.uint8)
    return SyntheticScene(g, viewmats, K, cfg.width, cfg.height, names, test_ids, images, depth.numpy())


def write_colmap_text(
    root: Path, K: np.ndarray, width: int, height: int, names: List[str], viewmats: np.ndarray,
    points: np.ndarray, colors: np.ndarray,
) -> None:
    """A COLMAP text model with one PINHOLE camera, the given w2c poses and 3D points (no tracks)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "cameras.txt").write_text(
        f"1 PINHOLE {width} {height} {K[0, 0]:.10g} {K[1, 1]:.10g} {K[0, 2]:.10g} {K[1, 2]:.10g}\n"
    )
    lines = []
    for i, (name, vm) in enumerate(zip(names, viewmats)):
        q, t = rotmat_to_qvec(vm[:3, :3]), vm[:3, 3]
        lines.append(f"{i + 1} {' '.join(f'{x:.12g}' for x in (*q, *t))} 1 {name}\n\n")
    (root / "images.txt").write_text("".join(lines))
    (root / "points3D.txt").write_text(
        "".join(f"{i + 1} {p[0]:.8g} {p[1]:.8g} {p[2]:.8g} {c[0]} {c[1]} {c[2]} 0.5\n"
                for i, (p, c) in enumerate(zip(points, colors)))
    )


def write_scene(scene: SyntheticScene, root: Path, cfg: SyntheticConfig = SyntheticConfig()) -> Path:
    """Writes the scene as a posed COLMAP folder (see the module docstring) and returns `root`."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "depths").mkdir(exist_ok=True)
    for name, img, depth in zip(scene.names, scene.images, scene.depths):
        cv2.imwrite(str(root / "images" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        np.save(root / "depths" / (Path(name).stem + ".npy"), depth.astype(np.float32))
    rng = np.random.default_rng(cfg.seed + 1)
    g = scene.gaussians
    pick = rng.choice(len(g.means), size=min(cfg.num_seed_points, len(g.means)), replace=False)
    pts = g.means[pick].numpy() + rng.normal(0, 0.01, (len(pick), 3))
    cols = (g.rgb[pick].numpy() * 255).round().astype(int)
    write_colmap_text(root / "sparse" / "0", scene.K.numpy(), scene.width, scene.height, scene.names,
                      scene.viewmats.numpy(), pts, cols)
    (root / "list_test.txt").write_text("".join(scene.names[i] + "\n" for i in scene.test_ids))
    np.savez(root / "gaussians.npz", means=g.means.numpy(), quats=g.quats.numpy(), scales=g.scales.numpy(),
             opacities=g.opacities.numpy(), rgb=g.rgb.numpy())
    return root
