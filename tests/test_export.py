"""Exports in the dataset's frame: the splats render as the map does, the landmarks sit on their
Gaussians, and the COLMAP model holds the training cameras and the localized queries."""

from types import SimpleNamespace

import numpy as np
import pycolmap
import torch
from scipy.spatial.transform import Rotation

from ulfloc_ns.common.geometry import SimilarityTransform
from ulfloc_ns.common.poses import read_poses
from ulfloc_ns.export import gaussians_in_dataset_frame
from ulfloc_ns.landmarks.io import Landmarks
from ulfloc_ns.render.torch_rasterizer import rasterization
from ulfloc_ns.scripts.localize import Export


def read_ply(path):
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    types = {"float": "<f4", "uchar": "u1", "int": "<i4"}
    fields = [(ln.split()[2], types[ln.split()[1]]) for ln in header.decode().splitlines() if ln.startswith("property")]
    return np.frombuffer(body, dtype=fields)


def _render(means, quats, log_scales, opacity_logits, dc, rest, w2c, K):
    colors = torch.cat([dc[:, None], rest], 1).float()
    rgb, _, _ = rasterization(means.float(), quats.float(), torch.exp(log_scales).float(),
                              torch.sigmoid(opacity_logits).squeeze(-1).float(), colors, w2c[None].float(),
                              K[None].float(), 96, 72, sh_degree=3)
    return rgb[0]


def test_splats_in_the_dataset_frame_render_as_the_map_does():
    """Random Gaussians with view-dependent colour (SH degree 3), a random similarity between frames: the
    exported Gaussians seen from a dataset-frame camera give the map's image from the same camera."""
    g = torch.Generator().manual_seed(0)
    n = 300
    model = SimpleNamespace(means=torch.rand(n, 3, generator=g) * 2 - 1, quats=torch.randn(n, 4, generator=g),
                            scales=torch.log(0.02 + 0.08 * torch.rand(n, 3, generator=g)),
                            opacities=torch.randn(n, 1, generator=g), features_dc=torch.randn(n, 3, generator=g),
                            features_rest=0.5 * torch.randn(n, 15, 3, generator=g))
    T = torch.zeros(3, 4)
    T[:, :3] = torch.from_numpy(Rotation.from_rotvec([0.4, -1.1, 0.7]).as_matrix()).float()
    T[:, 3] = torch.tensor([0.3, -0.2, 0.5])
    frame = SimilarityTransform(T, 0.37)
    d = {k: torch.from_numpy(v) for k, v in gaussians_in_dataset_frame(model, frame).items()}
    K = torch.tensor([[80.0, 0, 48], [0, 80, 36], [0, 0, 1]])
    for centre in ([0.3, 0.2, -3.0], [2.0, -0.8, 1.5]):
        # A camera at `centre` of the model frame looking at its origin, and the same camera in the dataset
        # frame (so that frame.viewmat_to_model gives it back).
        c = torch.tensor(centre, dtype=torch.float64)
        z = -c / c.norm()
        x = torch.linalg.cross(z, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
        x = x / x.norm()
        Rc = torch.stack([x, torch.linalg.cross(z, x), z])
        w2c = torch.eye(4, dtype=torch.float64)
        w2c[:3, :3] = Rc @ frame.R
        w2c[:3, 3] = -Rc @ c / frame.scale + Rc @ frame.t
        ref = _render(model.means, model.quats, model.scales, model.opacities, model.features_dc,
                      model.features_rest, frame.viewmat_to_model(w2c), K)
        out = _render(d["means"], d["quats"], d["scales"], d["opacities"], d["features_dc"], d["features_rest"], w2c, K)
        assert ref.abs().mean() > 0.05  # the Gaussians are in view
        assert (out - ref).abs().max() < 2e-4


def test_export_command_writes_the_dataset_frame(localized, tmp_path):
    config, lm_path, run, summary, _ = localized
    written = Export(config, tmp_path / "export", landmarks=lm_path, localization=run).main()
    lm = Landmarks.load(lm_path)
    splats, landmarks = read_ply(tmp_path / "export" / "splat.ply"), read_ply(tmp_path / "export" / "landmarks.ply")
    assert len(splats) == written["splats"] > 0 and len(landmarks) == len(lm)
    xyz = np.stack([landmarks["x"], landmarks["y"], landmarks["z"]], 1)
    assert np.allclose(xyz, lm.xyz.numpy(), atol=1e-6) and np.array_equal(landmarks["votes"], lm.votes.numpy())
    # Each landmark coincides with its Gaussian among the exported splats.
    s = torch.from_numpy(np.stack([splats["x"], splats["y"], splats["z"]], 1).astype(np.float64))
    nearest = torch.cdist(torch.from_numpy(xyz.astype(np.float64)), s).min(dim=1).values
    assert float(nearest.median()) < 1e-5
    rec = pycolmap.Reconstruction(tmp_path / "export" / "colmap")
    poses = read_poses(run / "poses.txt")
    assert written["queries"] == len(poses) == summary["num_localized"] and rec.num_images() == written["train_cameras"] + len(poses)
    assert rec.num_points3D() == len(lm)
    for image in rec.images.values():
        if image.name in poses:
            cfw = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
            assert np.allclose(cfw.matrix(), poses[image.name][:3], atol=1e-6)
