"""The `ulfloc` model's shortcuts in the training step give what splatfacto and gsplat compute."""

import pytest
import torch
from gsplat.strategy import DefaultStrategy

from ulfloc_ns.model import DenseStatsStrategy


@pytest.mark.parametrize("absgrad", [False, True])
def test_dense_statistics_equal_gsplat_s(absgrad):
    """Gradient norms, visibility counts and screen radii of one camera per step, bit for bit."""
    g = torch.Generator().manual_seed(0)
    n = 500
    params = {"means": torch.zeros(n, 3)}
    ours, theirs = (cls(refine_scale2d_stop_iter=1000, absgrad=absgrad) for cls in (DenseStatsStrategy, DefaultStrategy))
    states = ours.initialize_state(), theirs.initialize_state()
    for _ in range(3):
        radii = torch.randint(0, 6, (1, n, 2), generator=g, dtype=torch.int32)  # a 0 in either axis: not visible
        means2d = torch.randn(1, n, 2, generator=g).requires_grad_()
        (means2d * torch.randn(1, n, 2, generator=g)).sum().backward()
        means2d.absgrad = means2d.grad.abs() * 2
        info = {"width": 160, "height": 120, "n_cameras": 1, "radii": radii, "gaussian_ids": None, "means2d": means2d}
        for strategy, state in zip((ours, theirs), states):
            strategy._update_state(params, state, info)
    for key in ("grad2d", "count", "radii"):
        assert torch.equal(states[0][key], states[1][key]), key
    assert 0 < int((states[0]["count"] == 0).sum()) < n  # some Gaussians never visible, most seen


def test_training_view_intrinsics_equal_splatfacto_s(trained):
    """K and size at each resolution scale, as rescale_output_resolution + get_intrinsics_matrices give
    them, from the first sight of a view (read off the camera) and later ones (remembered)."""
    model = trained[0].pipeline.model
    cameras = trained[0].pipeline.datamanager.train_cameras
    model.train()
    for s in (1.0, 0.5, 1 / 3, 0.3):
        for _ in range(2):
            camera = cameras[2:3]
            camera.metadata = {"cam_idx": 2}
            K, W, H = model._intrinsics(camera, s)
            ref = cameras[2:3]
            ref.rescale_output_resolution(s)
            assert torch.equal(K, ref.get_intrinsics_matrices()), s
            assert (W, H) == (int(ref.width.item()), int(ref.height.item())), s
    assert (2, 0.3) in model._views


def test_training_views_come_in_stock_order_with_cameras_made_once(trained):
    """Two epochs of `next_train` give the stock datamanager's views in its (seeded) order, each view's
    camera equal to stock's slice of the training cameras and its image the same, the camera made at
    the view's first step and handed out again after; the view's world-to-camera matrix, as
    `opengl_c2w_to_viewmat` makes it, is remembered while the camera optimiser is off."""
    import copy

    from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager

    from ulfloc_ns.common.geometry import opengl_c2w_to_viewmat

    dm, model = trained[0].pipeline.datamanager, trained[0].pipeline.model
    n = 2 * len(dm.train_dataset) + 1
    state = list(dm.train_unseen_cameras), copy.deepcopy(getattr(dm, "random_generator", None))
    stock = [FullImageDatamanager.next_train(dm, i) for i in range(n)]
    dm.train_unseen_cameras, dm.random_generator = list(state[0]), state[1]
    ours = [dm.next_train(i) for i in range(n)]
    fields = ("camera_to_worlds", "fx", "fy", "cx", "cy", "width", "height", "camera_type")
    for (cam, data), (ref, ref_data) in zip(ours, stock):
        assert cam.metadata["cam_idx"] == ref.metadata["cam_idx"]
        assert all(torch.equal(getattr(cam, f), getattr(ref, f)) for f in fields)
        assert torch.equal(data["image"], ref_data["image"])
    first = {}
    for cam, _ in ours:
        assert first.setdefault(cam.metadata["cam_idx"], cam) is cam
    model.train()
    cam = ours[0][0]
    view = model._viewmat(cam, cam.camera_to_worlds)
    assert torch.equal(view, opengl_c2w_to_viewmat(cam.camera_to_worlds))
    assert model._viewmat(cam, cam.camera_to_worlds) is view


@pytest.mark.parametrize("masked", [False, True])
def test_training_losses_equal_splatfacto_s(trained, masked):
    """The loss dict of a training view, with and without a mask, as splatfacto computes it (its zero
    scale term made on the device instead of copied there)."""
    from nerfstudio.models.splatfacto import SplatfactoModel

    dm, model = trained[0].pipeline.datamanager, trained[0].pipeline.model
    model.train()
    camera, batch = dm.next_train(0)
    if masked:
        batch = {**batch, "mask": torch.arange(batch["image"].shape[0])[:, None, None].expand(*batch["image"].shape[:2], 1) % 2 == 0}
    outputs = model.get_outputs(camera)
    ours, theirs = model.get_loss_dict(outputs, batch), SplatfactoModel.get_loss_dict(model, outputs, batch)
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours), (ours, theirs)
    assert 0 < ours["main_loss"] < 1
