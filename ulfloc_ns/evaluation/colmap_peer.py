"""The structure-based peer: what a COLMAP or hloc user would run on the same split instead of ulfloc.

Mapping: SIFT features of the training images, exhaustive matching with geometric verification, and
points triangulated with the known training poses (COLMAP's point triangulator). Localization: each
query's SIFT features are matched to every training image; matches to triangulated keypoints give
2D-3D correspondences, and pycolmap's LO-RANSAC absolute pose plus refinement gives the pose. All of it
runs on the CPU (pycolmap's wheels have no CUDA), so its timings are CPU timings.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np
import pycolmap

from ..common.errors import UserError
from ..common.cameras import PosedCamera, posed_reconstruction
from ..common.queries import Query
from ..common.results import QueryResult


@dataclass
class PeerConfig:
    max_features: int = 8192
    reproj: float = 12.0
    """RANSAC threshold in pixels (hloc's localize_sfm default)."""
    min_inliers: int = 15
    """Below this a query is reported as failed (the same floor as ulfloc's coarse stage)."""
    threads: int = -1


def _link_images(queries: Sequence[Query], folder: Path, prefix: str) -> Dict[str, Query]:
    """Links the query files (pinhole images: a dataset split) into one folder under unique names;
    returns name -> query."""
    folder.mkdir(parents=True, exist_ok=True)
    named = {}
    for i, q in enumerate(queries):
        if q.dist is not None:
            raise UserError(f"{q.path}: the peer takes undistorted images (a dataset split)")
        name = f"{prefix}{i:05d}{q.path.suffix}"
        if not (folder / name).exists():
            os.symlink(q.path.resolve(), folder / name)
        named[name] = q
    return named


def _set_cameras(db: pycolmap.Database, named: Dict[str, Query]) -> Dict[str, int]:
    """Gives every imported image its query's pinhole intrinsics; returns name -> image id."""
    ids = {}
    for image in db.read_all_images():
        if image.name not in named:
            continue
        q = named[image.name]
        cam = db.read_camera(image.camera_id)
        W, H = q.size
        K = q.K
        db.update_camera(pycolmap.Camera(camera_id=cam.camera_id, model="PINHOLE", width=W, height=H,
                                         params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]))
        ids[image.name] = image.image_id
    return ids


def _import(db_path: Path, image_dir: Path, named: Dict[str, Query], cfg: PeerConfig) -> Dict[str, int]:
    names = sorted(named)
    reader = pycolmap.ImageReaderOptions(camera_model="PINHOLE")
    pycolmap.Database.open(db_path).close()  # creates the tables on first use
    pycolmap.import_images(db_path, image_dir, pycolmap.CameraMode.PER_IMAGE, names, reader)
    with pycolmap.Database.open(db_path) as db:
        ids = _set_cameras(db, named)
    extraction = pycolmap.FeatureExtractionOptions(num_threads=cfg.threads)
    extraction.sift.max_num_features = cfg.max_features
    pycolmap.extract_features(db_path, image_dir, names, extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db_path, pycolmap.FeatureMatchingOptions(num_threads=cfg.threads),
                              device=pycolmap.Device.cpu)
    return ids


def _known_poses(db_path: Path, named: Dict[str, Query], ids: Dict[str, int]) -> pycolmap.Reconstruction:
    """The training images with their known poses and no points, numbered as the database numbers them."""
    with pycolmap.Database.open(db_path) as db:
        # A fresh database gives each imported image its own camera, rig and frame, all with its id.
        if any(db.read_image(i).camera_id != i for i in ids.values()):
            raise RuntimeError(f"{db_path}: camera ids differ from image ids; delete the database and rerun")
    cameras = [PosedCamera(name, named[name].K, *named[name].size, named[name].gt_w2c) for name in ids]
    return posed_reconstruction(cameras, list(ids.values()))


def localize_query(db: pycolmap.Database, rec: pycolmap.Reconstruction, query_id: int, q: Query,
                   cfg: PeerConfig) -> QueryResult:
    """2D-3D correspondences through the verified matches to every registered image, then absolute pose."""
    kps = db.read_keypoints(query_id)[:, :2]
    p3d: Dict[int, np.ndarray] = {}
    for image_id, image in rec.images.items():
        if not db.exists_two_view_geometry(query_id, image_id):
            continue
        m = db.read_two_view_geometry(query_id, image_id).inlier_matches
        for qi, ti in m:
            pt = image.points2D[int(ti)]
            if pt.has_point3D() and int(qi) not in p3d:
                p3d[int(qi)] = rec.points3D[pt.point3D_id].xyz
    out = QueryResult(q.name, gt_w2c=q.gt_w2c, stages={"peer": {"matches": len(p3d)}})
    if len(p3d) < 4:
        out.failure, out.failure_kind = f"{len(p3d)} 2D-3D matches", "coarse"
        return out
    qi = np.array(sorted(p3d))
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = cfg.reproj
    res = pycolmap.estimate_and_refine_absolute_pose(kps[qi].astype(np.float64), np.stack([p3d[i] for i in qi]),
                                                     db.read_camera(db.read_image(query_id).camera_id), options)
    inliers = out.stages["peer"]["inliers"] = 0 if res is None else int(res["num_inliers"])
    if res is None or inliers < cfg.min_inliers:
        out.failure, out.failure_kind = f"absolute pose: {inliers} inliers < {cfg.min_inliers}", "coarse"
        return out
    T = np.eye(4)
    T[:3] = res["cam_from_world"].matrix()
    out.success, out.pose_w2c = True, T
    return out


def run_peer(train: Sequence[Query], queries: Sequence[Query], work_dir: Path, cfg: PeerConfig = PeerConfig()) -> dict:
    """Builds the peer map from `train` (known poses) and localizes `queries`.

    Returns:
        {"results": a QueryResult per query, "timing_s": {...}, "points3D": number of triangulated points,
        "map_images": training images in the map}.
    """
    work_dir.mkdir(parents=True, exist_ok=True)
    db_path, image_dir = work_dir / "database.db", work_dir / "images"
    for stale in (db_path, work_dir / "database.db-wal", work_dir / "database.db-shm"):
        stale.unlink(missing_ok=True)  # a half-built database from an interrupted run
    timing = {}
    t0 = time.perf_counter()
    named_train = _link_images(train, image_dir, "map")
    ids = _import(db_path, image_dir, named_train, cfg)
    rec = pycolmap.triangulate_points(_known_poses(db_path, named_train, ids), db_path, image_dir, work_dir / "sparse")
    timing["mapping"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    named_q = _link_images(queries, image_dir, "query")
    q_ids = _import(db_path, image_dir, named_q, cfg)
    results: List[QueryResult] = []
    with pycolmap.Database.open(db_path) as db:
        for name, q in named_q.items():
            results.append(localize_query(db, rec, q_ids[name], q, cfg))
    timing["localization"] = time.perf_counter() - t1
    return {"results": results, "timing_s": timing, "points3D": rec.num_points3D(), "map_images": rec.num_reg_images()}
