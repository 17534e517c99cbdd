"""Where queries come from: a dataset's query split, or a folder of images with hloc's intrinsics file
and/or one camera for all. Both give lightweight `Query`s: images are read when their query runs."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs

from ..common.cameras import Camera, parse_intrinsics_line, split_cameras
from ..common.errors import UserError
from ..common.queries import Query

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


def split_queries(outputs: DataparserOutputs) -> List[Query]:
    """A dataparser split as queries: its (already undistorted) image files, pinhole K, and ground truth in
    the dataset's frame."""
    return [Query(c.name, Path(path), c.K, (c.width, c.height), gt_w2c=c.w2c, index=i)
            for i, (c, path) in enumerate(zip(split_cameras(outputs), outputs.image_filenames))]


def folder_queries(folder: Path, intrinsics: Optional[Path] = None, camera: Optional[Camera] = None) -> List[Query]:
    """The images of a folder with hloc's `name MODEL W H params...` lines (names may contain spaces), and
    `camera` for every image that the lines do not name (a folder shot with one camera needs no lines).

    A line that cannot be used, and an image without a line where there is no `camera`, become queries
    that fail with the reason; a missing folder or file, a file without lines, a name given twice and an
    unusable `camera` are errors.
    """
    if not folder.is_dir():
        raise UserError(f"{folder}: {'not a folder' if folder.exists() else 'no such folder'} of query images")
    if intrinsics is None and camera is None:
        raise UserError(f"{folder}: a query folder needs --intrinsics (hloc's lines) or --camera (one camera for all its images)")
    queries: List[Query] = []
    seen = {}
    if intrinsics is not None:
        if not intrinsics.is_file():
            raise UserError(f"{intrinsics}: {'not a file' if intrinsics.exists() else 'no such intrinsics file'}")
        try:
            text = intrinsics.read_text(encoding="utf-8-sig")  # a byte-order mark is not part of the first name
        except UnicodeDecodeError:
            raise UserError(f"{intrinsics}: not a text file of 'name MODEL W H params...' lines") from None
        for n, line in enumerate(text.splitlines(), 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            where = f"{intrinsics}:{n}"
            try:
                name, K, dist, W, H = parse_intrinsics_line(line, where)
                q = Query(name, folder / name, K, (W, H), dist)
            except UserError as e:
                name = line.split()[0]
                q = Query.invalid(name, folder / name, str(e))
            if name in seen:
                raise UserError(f"{where}: {name!r} is listed again (first on line {seen[name]})")
            seen[name] = n
            queries.append(q)
        if not queries:
            raise UserError(f"{intrinsics}: no 'name MODEL W H params...' lines")
    K, dist = camera.calibration() if camera is not None else (None, None)
    for path in sorted(folder.rglob("*")):
        name = str(path.relative_to(folder))
        if path.suffix.lower() in IMAGE_SUFFIXES and name not in seen:
            queries.append(Query(name, path, K.copy(), (camera.width, camera.height), dist) if camera is not None
                           else Query.invalid(name, path, f"{intrinsics}: no line for {path}"))
    if not queries:
        raise UserError(f"{folder}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    for i, q in enumerate(queries):
        q.index = i
    return queries
