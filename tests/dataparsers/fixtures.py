"""Tiny dataset trees in the official layouts, made from the synthetic scene (its units taken as metres)."""

from pathlib import Path

import cv2
import numpy as np

from ulfloc_ns.common.geometry import rotmat_to_qvec


def _img(scene, i, size):
    return cv2.resize(cv2.cvtColor(scene.images[i], cv2.COLOR_RGB2BGR), size, interpolation=cv2.INTER_LINEAR)


def _depth_mm(scene, i, size):
    return cv2.resize((scene.depths[i] * 1000).astype(np.uint16), size, interpolation=cv2.INTER_NEAREST)


def _pose_txt(path: Path, w2c: np.ndarray):
    np.savetxt(path, np.linalg.inv(w2c))


def _qt(w2c):
    return " ".join(f"{v:.12g}" for v in (*rotmat_to_qvec(w2c[:3, :3]), *w2c[:3, 3]))


def write_sevenscenes(scene, root: Path, per_seq: int = 3) -> Path:
    """<root>/chess/seq-0{1,2}/frame-*.{color.png,depth.png,pose.txt}, splits and pGT files."""
    d = root / "chess"
    ids = list(range(2 * per_seq))
    pgt = {"train": [], "test": []}
    for k, i in enumerate(ids):
        seq, split = (1, "train") if k < per_seq else (2, "test")
        folder = d / f"seq-{seq:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        stem = f"frame-{k % per_seq:06d}"
        cv2.imwrite(str(folder / f"{stem}.color.png"), _img(scene, i, (640, 480)))
        cv2.imwrite(str(folder / f"{stem}.depth.png"), _depth_mm(scene, i, (640, 480)))
        w2c = scene.viewmats[i].double().numpy()
        _pose_txt(folder / f"{stem}.pose.txt", w2c)
        pgt[split].append(f"seq-{seq:02d}/{stem}.color.png {_qt(w2c)} 526.5\n")
    (d / "TrainSplit.txt").write_text("sequence1\n")
    (d / "TestSplit.txt").write_text("sequence2\n")
    for split, lines in pgt.items():
        (d / f"chess_{split}.txt").write_text("".join(lines))
    return d


def write_twelvescenes(scene, root: Path, n: int = 5, n_test: int = 2) -> Path:
    """<root>/apt1/kitchen/{info.txt, split.txt, data/frame-*.{color.jpg,depth.png,pose.txt}} at 320x240."""
    d = root / "apt1" / "kitchen"
    (d / "data").mkdir(parents=True)
    K = scene.K.double().numpy() * np.array([[2, 1, 2], [1, 2, 2], [1, 1, 1]])
    intr = lambda K: " ".join(f"{v:g}" for v in np.pad(K, ((0, 1), (0, 1))).ravel() + np.diag([0, 0, 0, 1.0]).ravel())  # noqa: E731
    (d / "info.txt").write_text(
        f"m_versionNumber = 4\nm_colorWidth = 320\nm_colorHeight = 240\nm_depthWidth = 320\nm_depthHeight = 240\n"
        f"m_calibrationColorIntrinsic = {intr(K)}\nm_calibrationDepthIntrinsic = {intr(K)}\n")
    (d / "split.txt").write_text(f"sequence0 [frames={n_test}]  [start=0 ; end={n_test - 1}]\n")
    for k in range(n):
        stem = d / "data" / f"frame-{k:06d}"
        cv2.imwrite(f"{stem}.color.jpg", _img(scene, k, (320, 240)))
        cv2.imwrite(f"{stem}.depth.png", _depth_mm(scene, k, (320, 240)))
        _pose_txt(Path(f"{stem}.pose.txt"), scene.viewmats[k].double().numpy())
    return d


def write_cambridge(scene, root: Path, n: int = 6, size=(480, 270)) -> Path:
    """<root>/KingsCollege/{dataset_train.txt, dataset_test.txt, reconstruction.nvm, seq1/frame*.png}."""
    d = root / "KingsCollege"
    (d / "seq1").mkdir(parents=True)
    f = float(scene.K[0, 0]) * size[0] / scene.width
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    lines = {"train": [], "test": []}
    cams = []
    for k in range(n):
        name = f"seq1/frame{k + 1:05d}.png"
        cv2.imwrite(str(d / name), _img(scene, k, size))
        w2c = scene.viewmats[k].double().numpy()
        C = -w2c[:3, :3].T @ w2c[:3, 3]
        q = rotmat_to_qvec(w2c[:3, :3])
        lines["test" if k % 3 == 0 else "train"].append(f"{name} {' '.join(f'{v:.12g}' for v in (*C, *q))}\n")
        cams.append((name.replace(".png", ".jpg"), q, C, w2c))
    for split, ls in lines.items():
        (d / f"dataset_{split}.txt").write_text(header + "".join(ls))
    # NVM with the same poses, k1 = 0, and points measured where they project (relative to the centre).
    pts = scene.gaussians.means[::400].double().numpy()
    nvm = ["NVM_V3", "", str(n)]
    nvm += [f"{nm} {f:.10g} {' '.join(f'{v:.12g}' for v in q)} {' '.join(f'{v:.12g}' for v in C)} 0 0" for nm, q, C, _ in cams]
    nvm += ["", str(len(pts))]
    for p in pts:
        meas = []
        for j, (_, _, _, w2c) in enumerate(cams):
            c = w2c[:3, :3] @ p + w2c[:3, 3]
            if c[2] > 0.1:
                meas.append(f"{j} 0 {f * c[0] / c[2]:.6f} {f * c[1] / c[2]:.6f}")
        nvm.append(f"{p[0]:.8g} {p[1]:.8g} {p[2]:.8g} 128 128 128 {len(meas)} {' '.join(meas)}")
    (d / "reconstruction.nvm").write_text("\n".join(nvm) + "\n")
    return d
