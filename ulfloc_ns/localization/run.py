"""A localization run in an output folder: the resume log, the run's description, and its outputs.

    run.json       what produced the folder: settings, map (config, checkpoint, step), landmark file
                   (path, sha256), queries, package version; resuming with anything else is refused
    results.jsonl  one line per finished query, appended and flushed (what resuming reads)
    results.json   every query's result, in the order of the query list
    poses.txt      hloc's `name qw qx qy qz tx ty tz` (world-to-camera) for the localized queries
    summary.json   strict JSON: medians, recalls, failures by kind, time per query and stage, with units
                   named, and this invocation's queries per second by the wall clock

Under torchrun each process appends to `results.rank<r>.jsonl`; rank 0 merges every file into the
outputs a single process writes. Every file is written whole (temporary file, then rename); the log
is locked while a process appends to it.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Deque, Dict, Iterable, Iterator, List, Optional, Sequence

import torch
from threadpoolctl import threadpool_limits

from ..common.errors import UserError
from ..common.poses import write_poses
from ..common.queries import Query
from ..common.results import QueryResult, dumps, write_json
from ..evaluation.metrics import summarize_results
from .batching import batched
from .distributed import Shard

RUN_FILE = "run.json"
WORKERS = 4
"""Queries in flight by default (ns-localize --workers). fox x2 on an H100 with ns-localize's defaults: 5.7
queries/s with 1, 14.3 with 4 (14.7 with a CUDA stream each), 13.2 with 16 (docs/benchmarks.md, session
31); on a 2-core CPU 2 and 4 give the same, 20-25 % more than 1."""
READERS = 4
"""Most threads reading images ahead (one per worker up to this): one reader caps a GPU's queries per
second at one over its time per image (fox x2 on an H100 with 16 workers: 30 queries/s with every
worker waiting about 0.3 s for its image, docs/benchmarks.md, session 31)."""


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _flat(d, prefix: str = "") -> Dict[str, object]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def guard(output_dir: Path, run: dict, write: bool) -> None:
    """Refuses an output folder that holds another run (different run.json); writes run.json if `write`."""
    if output_dir.exists() and not output_dir.is_dir():
        raise UserError(f"{output_dir}: the output folder is a file")
    path = output_dir / RUN_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise UserError(f"{path}: not a run description; delete {output_dir} to start fresh") from None
        a, b = _flat(old), _flat(json.loads(dumps(run)))
        diff = [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        if diff:
            raise UserError(f"{output_dir}: holds a run with other settings ({'; '.join(diff[:6])}"
                            f"{'; ...' if len(diff) > 6 else ''}); use another --output-dir, or delete the folder to start fresh")
    elif write:
        output_dir.mkdir(parents=True, exist_ok=True)
        write_json(path, run)


def read_done(output_dir: Path) -> Dict[str, QueryResult]:
    """Finished queries of every earlier run in `output_dir`, single-process or sharded."""
    done = {}
    for path in [output_dir / "results.jsonl", *sorted(output_dir.glob("results.rank*.jsonl"))]:
        if not path.is_file():
            continue
        for line in path.read_text().splitlines():
            try:
                r = QueryResult.from_json(json.loads(line))
                done[r.name] = r
            except (json.JSONDecodeError, KeyError, TypeError):
                continue  # a line cut by an interruption: that query runs again
    return done


@contextmanager
def _append(log: Path) -> Iterator:
    """The log opened for appending, locked against a second process; a last line cut by an interruption
    is removed first, so the next line starts on its own."""
    f = open(log, "a+b")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise UserError(f"{log}: another process is writing this output folder") from None
    try:
        f.seek(0)
        data = f.read()
        if data and not data.endswith(b"\n"):
            f.truncate(data.rfind(b"\n") + 1)
        yield f
    finally:
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()


def _on_own_stream(localize: Callable[[Query], QueryResult], device: torch.device) -> Callable[[Query], QueryResult]:
    """`localize` run on a CUDA stream of the calling thread's own, so that one query's synchronizations
    (every `.cpu()`) wait for its own kernels only, not for those the other workers queued, and small
    kernels of several queries can run at once. The stream is drained before the result is returned:
    no query's work is in flight when the next one starts on that thread."""
    local = threading.local()

    def run(q: Query) -> QueryResult:
        if not hasattr(local, "stream"):
            local.stream = torch.cuda.Stream(device)
        with torch.cuda.stream(local.stream):
            result = localize(q)
            local.stream.synchronize()
        return result

    return run


def check_pipeline(streams: bool, batch: int) -> None:
    """Refuses pipeline settings that do not combine (a user error, before any work)."""
    if streams and batch > 1:
        raise UserError("--streams and --batch > 1 do not combine (a batch runs on one worker's stream): add --no-streams")


def localized(localizer, queries: Iterable[Query], workers: int = 1, read_ahead: int = 2,
              streams: bool = True, batch: int = 1, readers: Optional[int] = None) -> Iterator[QueryResult]:
    """The results of `queries` (a list, or a stream pulled as slots free), in their order. A background
    pool reads, decodes and undistorts the images of the next `workers + read_ahead` queries; `workers`
    threads localize that many queries at once (torch, OpenCV and poselib release the GIL, so one query's
    reading, SIFT and RANSAC overlap another's extraction and rendering). With `streams`, on a CUDA localizer (`localizer.device`), each
    worker queues its kernels on its own stream; with `batch` > 1 (a Localizer's), the workers' network
    calls and renders that meet run in batches of up to `batch` (`batching.py`; not with `streams`).
    `readers` threads read the images (default one per worker, up to `READERS`), each query's as soon as
    it is queued.
    Each query's result is the serial loop's (to rounding, with batches): the localizer keeps no state
    between queries. At most `workers + read_ahead` images are in memory. BLAS runs on one thread
    meanwhile (`one_blas_thread`)."""
    check_pipeline(streams, batch)
    with one_blas_thread():
        yield from _localized(localizer, queries, workers, read_ahead, streams, batch, readers)


def one_blas_thread() -> threadpool_limits:
    """A context in which NumPy's and SciPy's BLAS (OpenBLAS here) use one thread (threadpoolctl;
    process-wide).
    A query's linear algebra is a few 3x3 to 7x7 inverses and solves and triangulation's 4-column SVDs,
    too small to gain from threads, and after each threaded call OpenBLAS's idle threads spin for about
    0.1 s each: on a 2-core CPU the reference-view stage took 135 to 143 ms of CPU time per fox x2 query
    with them and 105 without (70 to 73 and 69 ms of wall time), poses unchanged; with both cores busy
    the spinning threads gave way and the wall time was the same (docs/benchmarks.md, session 37)."""
    return threadpool_limits(limits=1, user_api="blas")


def _localized(localizer, queries: Iterable[Query], workers: int, read_ahead: int, streams: bool, batch: int,
               readers: Optional[int]) -> Iterator[QueryResult]:
    if workers <= 1 and read_ahead <= 0:
        yield from (localizer.localize(q) for q in queries)
        return
    reader = ThreadPoolExecutor(readers or min(max(1, workers), READERS), thread_name_prefix="ulfloc-read")
    pool = ThreadPoolExecutor(max(1, workers), thread_name_prefix="ulfloc-localize")
    jobs: Deque[Future] = deque()
    pending = iter(queries)
    device = torch.device(getattr(localizer, "device", "cpu"))
    localize = _on_own_stream(localizer.localize, device) if streams and device.type == "cuda" else localizer.localize

    def submit() -> None:
        q = next(pending, None)
        if q is not None:
            q.read_ahead(reader)
            jobs.append(pool.submit(localize, q))

    with batched(localizer, min(batch, workers)):
        try:
            for _ in range(max(1, workers) + read_ahead):
                submit()
            while jobs:
                result = jobs.popleft().result()
                submit()
                yield result
        finally:  # an interruption or an error: queries not started are dropped, running ones finish
            for ex in (pool, reader):
                ex.shutdown(wait=True, cancel_futures=True)


def run_queries(localizer, queries: Sequence[Query], output_dir: Path, run: dict,
                thresholds: str = "indoor", scene_units: bool = False,
                progress: Optional[Callable[[], None]] = None, shard: Shard = Shard(),
                workers: int = WORKERS, read_ahead: int = 2, streams: bool = True, batch: int = 1) -> Optional[dict]:
    """Localizes this process's share of `queries` not already finished in `output_dir`, then writes the
    outputs (rank 0).

    Args:
        localizer: anything with `localize(Query) -> QueryResult`.
        run: the run's description (see `describe_run`), kept in run.json and checked when resuming.
        workers, read_ahead, streams, batch: the pipeline of `localized` (the results do not depend on
            them, but for rounding with batches).
    Returns:
        the summary (also in summary.json); None on ranks other than 0.
    """
    guard(output_dir, run, write=shard.rank == 0)
    output_dir.mkdir(parents=True, exist_ok=True)
    shard.barrier()  # the processes' clocks start together, whichever loaded its map last
    t0 = time.perf_counter()
    done = read_done(output_dir)
    before = set(done)
    log = output_dir / ("results.jsonl" if shard.world_size == 1 else f"results.rank{shard.rank}.jsonl")
    mine = [q for q in queries if shard.takes(q.index)]
    if progress:
        for _ in range(sum(q.name in done for q in mine)):
            progress()
    with _append(log) as f:
        for result in localized(localizer, [q for q in mine if q.name not in done], workers, read_ahead, streams,
                                batch):
            done[result.name] = result
            f.write((dumps(result.to_json()) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())
            if progress:
                progress()
    names = shard.gather_order([(q.index, q.name) for q in mine])
    if names is None:
        return None
    if shard.world_size > 1:  # the other ranks' results are in their files
        done = read_done(output_dir)
    results = [done[n] for n in names]
    if shard.world_size > 1:
        tmp = output_dir / f".tmp-{os.getpid()}-results.jsonl"
        tmp.write_text("".join(dumps(r.to_json()) + "\n" for r in results))
        os.replace(tmp, output_dir / "results.jsonl")
        for part in output_dir.glob("results.rank*.jsonl"):
            part.unlink()
    write_poses(output_dir / "poses.txt", {r.name: r.pose_w2c for r in results if r.success})
    write_json(output_dir / "results.json", [r.to_json() for r in results])
    summary = summarize_results(results, thresholds, scene_units)
    # Throughput of this invocation, by the wall clock: with workers, queries overlap, so it is more than
    # 1 / seconds_per_query (each query's own latency). Under torchrun rank 0 ends after every rank.
    new, wall = sum(r.name not in before for r in results), time.perf_counter() - t0
    summary.update(wall_seconds=wall, queries_per_second=new / wall if new else None)
    write_json(output_dir / "summary.json", summary)
    return summary


def describe_run(settings: dict, config: Path, checkpoint: Path, step: int, landmarks: Path, queries: dict) -> dict:
    """run.json's content: what a resumed run must match."""
    from .. import __version__

    return {"version": __version__, "settings": settings,
            "map": {"config": str(Path(config).resolve()), "checkpoint": str(Path(checkpoint).resolve()), "step": step},
            "landmarks": {"path": str(Path(landmarks).resolve()), "sha256": sha256(landmarks)}, "queries": queries}


def results_of(path: Path) -> List[QueryResult]:
    """The results of a results.json."""
    try:
        return [QueryResult.from_json(d) for d in json.loads(Path(path).read_text())]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not a results file ({type(e).__name__})") from None
