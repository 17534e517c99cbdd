"""The run folder without a map (a stub localizer): shards, resuming, run.json, the lock, strict JSON."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from ulfloc_ns.common.errors import UserError
from ulfloc_ns.common.queries import Query
from ulfloc_ns.common.results import QueryResult
from ulfloc_ns.localization.distributed import Shard, default_processes
from ulfloc_ns.localization.run import _append, run_queries

RUN = {"version": "test", "settings": {"refine": {"iters": 1}}, "queries": {"split": "test"}}


class StubLocalizer:
    def __init__(self):
        self.calls = []

    def localize(self, q: Query) -> QueryResult:
        self.calls.append(q.name)
        if q.name == "q0":
            return QueryResult(q.name, True, pose_w2c=np.eye(4), gt_w2c=np.eye(4), timing_s={"total": 0.5})
        return QueryResult.failed(q.name, "coarse", "stub", gt_w2c=q.gt_w2c)


def queries(n=5):
    return [Query(f"q{i}", None, np.eye(3), (64, 48), gt_w2c=np.eye(4), index=i) for i in range(n)]


def test_shards_partition_the_queries():
    taken = [[i for i in range(11) if Shard(r, 3).takes(i)] for r in range(3)]
    assert sorted(sum(taken, [])) == list(range(11)) and taken[1] == [1, 4, 7, 10]


def test_more_processes_than_gpus_share_them(monkeypatch):
    """torchrun's local ranks beyond the GPUs there are wrap round (4 processes on one GPU share it)."""
    monkeypatch.setattr("torch.cuda.is_available", lambda: True)
    monkeypatch.setattr("torch.cuda.device_count", lambda: 2)
    assert [Shard(r, 4, r).device() for r in range(4)] == ["cuda:0", "cuda:1", "cuda:0", "cuda:1"]
    monkeypatch.setattr("torch.cuda.is_available", lambda: False)
    assert Shard(1, 2, 1).device() == "cpu"


def test_processes_default_to_several_per_gpu_for_long_query_lists(monkeypatch):
    """--processes's default: 4 per GPU (all on a named GPU), fewer on a GPU with little memory, at most one
    per 4 CPU cores, only on CUDA for 500 queries or more and never under torchrun."""
    memory = {0: 80e9, 1: 80e9}
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    monkeypatch.setattr("torch.cuda.is_available", lambda: True)
    monkeypatch.setattr("torch.cuda.device_count", lambda: 2)
    monkeypatch.setattr("torch.cuda.get_device_properties", lambda i: SimpleNamespace(total_memory=int(memory[i])))
    monkeypatch.setattr("os.cpu_count", lambda: 64)
    assert [default_processes(n, None) for n in (499, 500, 5000)] == [1, 8, 8]
    assert default_processes(500, "cuda:1") == 4 and default_processes(500, "cpu") == 1
    memory[1] = 12e9  # 11.2 GiB: room for 2 processes of 4 GiB, on each GPU (the smallest decides)
    assert default_processes(500, "cuda:1") == 2 and default_processes(500, None) == 4
    memory[1] = 8e9
    assert default_processes(500, "cuda:1") == 1 and default_processes(500, "cuda") == 4
    memory[1] = 80e9
    monkeypatch.setattr("os.cpu_count", lambda: 12)
    assert default_processes(500, None) == 3
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert default_processes(500, None) == 1
    monkeypatch.delenv("WORLD_SIZE")
    monkeypatch.setattr("torch.cuda.is_available", lambda: False)
    assert default_processes(5000, None) == 1


def test_resume_skips_queries_finished_by_any_rank(tmp_path):
    # An interrupted 2-process run: rank 1 finished q1, its line for q3 was cut mid-write.
    done = QueryResult.failed("q1", "input", "done by rank 1", gt_w2c=np.eye(4)).to_json()
    (tmp_path / "results.rank1.jsonl").write_text(json.dumps(done) + '\n{"name": "q3", "succ')
    stub = StubLocalizer()
    summary = run_queries(stub, queries(), tmp_path, RUN)
    assert sorted(stub.calls) == ["q0", "q2", "q3", "q4"]  # two workers: any order
    assert summary["failures"]["q1"] == "done by rank 1" and summary["num_queries"] == 5
    assert summary["failures_by_kind"] == {"coarse": 3, "input": 1}
    assert [r["name"] for r in json.loads((tmp_path / "results.json").read_text())] == [q.name for q in queries()]


def test_a_cut_line_is_removed_before_appending(tmp_path):
    log = tmp_path / "results.jsonl"
    log.write_text(json.dumps(QueryResult.failed("q1", "input", "x").to_json()) + '\n{"name": "q2", "su')
    stub = StubLocalizer()
    run_queries(stub, queries(3), tmp_path, RUN)
    lines = log.read_text().splitlines()
    assert sorted(stub.calls) == ["q0", "q2"] and len(lines) == 3 and all(json.loads(ln) for ln in lines)


def test_summary_is_strict_json_with_units(tmp_path):
    run_queries(StubLocalizer(), queries(), tmp_path, RUN, scene_units=True)
    text = (tmp_path / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    s = json.loads(text)
    assert s["units"] == {"translation": "scene units", "rotation": "deg"} and s["thresholds"]["set"] == "indoor"
    assert s["final"]["median_translation"] is None and s["final"]["recall"]["0.05units/5deg"] == 0.2  # 1 of 5
    # By the wall clock, not 1 / the stub's 0.5 s latency; a resumed run with nothing left reports none.
    assert s["queries_per_second"] == pytest.approx(5 / s["wall_seconds"]) and s["queries_per_second"] > 2
    assert run_queries(StubLocalizer(), queries(), tmp_path, RUN, scene_units=True)["queries_per_second"] is None


def test_resuming_with_other_settings_is_refused(tmp_path):
    run_queries(StubLocalizer(), queries(2), tmp_path, RUN)
    other = {**RUN, "settings": {"refine": {"iters": 3}}}
    with pytest.raises(UserError, match=r"other settings \(settings.refine.iters: 1 -> 3\).*delete the folder"):
        run_queries(StubLocalizer(), queries(2), tmp_path, other)
    stub = StubLocalizer()
    run_queries(stub, queries(3), tmp_path, RUN)  # the same run resumes: only the new query runs
    assert stub.calls == ["q2"]


def test_output_folder_problems_are_user_errors(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="the output folder is a file"):
        run_queries(StubLocalizer(), queries(1), tmp_path / "file", RUN)
    with _append(tmp_path / "results.jsonl"):  # a second process on the same folder
        with pytest.raises(UserError, match="another process is writing"):
            run_queries(StubLocalizer(), queries(1), tmp_path, RUN)


def test_pipelined_loop_keeps_order_results_and_bounded_memory(tmp_path):
    """Three workers and two images read ahead: the results are the serial loop's, in query order, never
    more than workers + read_ahead images are in memory at once, and three threads read them."""
    import threading
    import time

    import cv2

    from ulfloc_ns.localization.run import localized

    rng = np.random.default_rng(0)
    qs = []
    for i in range(12):
        cv2.imwrite(str(tmp_path / f"{i}.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
        qs.append(Query(f"q{i}", tmp_path / f"{i}.png", np.diag([50.0, 50, 1]) + np.array([[0, 0, 32], [0, 0, 24], [0, 0, 0]]),
                        (64, 48), index=i))
    lock, state, readers = threading.Lock(), {"held": 0, "peak": 0}, set()
    original = Query._read

    def counted(self):
        out = original(self)
        time.sleep(0.01)  # reads overlap: the pool starts a thread for each while it has fewer than 3
        with lock:
            state["held"] += 1
            state["peak"] = max(state["peak"], state["held"])
            readers.add(threading.current_thread().name)
        return out

    class Loader:
        def localize(self, q):
            img, _ = q.load()
            time.sleep(0.02 * (len(q.name) % 3 + (int(q.name[1:]) % 4)))  # finish out of order
            with lock:
                state["held"] -= 1
            return QueryResult(q.name, True, pose_w2c=np.eye(4) * float(img.mean()))

    Query._read = counted
    try:
        serial = [r.to_json() for r in localized(Loader(), qs, workers=1, read_ahead=0)]
        state["peak"] = 0
        readers.clear()
        piped = [r.to_json() for r in localized(Loader(), qs, workers=3, read_ahead=2)]
    finally:
        Query._read = original
    assert piped == serial and [r["name"] for r in piped] == [q.name for q in qs]
    assert 3 <= state["peak"] <= 5
    assert len(readers) == 3 and all(n.startswith("ulfloc-read") for n in readers), readers


def test_streams_give_each_worker_a_cuda_stream_drained_per_query(monkeypatch):
    """With `streams` on a CUDA localizer, every query runs under its worker thread's own stream, which is
    synchronized before the result is handed on; the results are the serial loop's. CUDA's stream API is
    replaced by a recorder, so this runs on the CPU."""
    import contextlib
    import threading

    import torch

    from ulfloc_ns.localization.run import localized

    current = threading.local()
    made = []

    class Stream:
        def __init__(self, device):
            assert torch.device(device).type == "cuda"
            self.threads, self.synced = set(), 0
            made.append(self)

        def synchronize(self):
            self.synced += 1

    @contextlib.contextmanager
    def stream(s):
        current.s = s
        try:
            yield
        finally:
            current.s = None

    monkeypatch.setattr(torch.cuda, "Stream", Stream)
    monkeypatch.setattr(torch.cuda, "stream", stream)
    seen = []

    class OnCuda(StubLocalizer):
        device = torch.device("cuda:0")

        def localize(self, q):
            s = getattr(current, "s", None)
            if s is not None:
                s.threads.add(threading.get_ident())
                seen.append((q.name, s))
            return super().localize(q)

    qs = queries(9)
    serial = [r.to_json() for r in localized(OnCuda(), qs, workers=1, read_ahead=0, streams=True)]
    assert not seen  # the serial loop stays on the default stream
    piped = [r.to_json() for r in localized(OnCuda(), qs, workers=3, read_ahead=1, streams=True)]
    assert piped == serial and sorted(n for n, _ in seen) == sorted(q.name for q in qs)
    assert 1 <= len(made) <= 3 and all(len(s.threads) == 1 for s in made)
    assert sum(s.synced for s in made) == len(qs)
    seen.clear()
    list(localized(OnCuda(), qs, workers=3, read_ahead=1, streams=False))  # the default stream
    assert not seen


@pytest.mark.parametrize("workers", [1, 3])
def test_blas_runs_on_one_thread_while_queries_run(workers):
    """NumPy's BLAS threads are limited to one inside the query loop (serial and pipelined; its idle
    threads spin after each small call) and restored when the loop ends."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from ulfloc_ns.localization.run import localized

    def blas_threads():
        return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]

    class Recording(StubLocalizer):
        def localize(self, q):
            seen.append(blas_threads())
            return super().localize(q)

    seen = []
    with threadpool_limits(limits=2, user_api="blas"):  # this machine's own number may be 1
        before = blas_threads()
        assert max(before) == 2  # NumPy's OpenBLAS is there to limit
        results = list(localized(Recording(), queries(4), workers=workers, read_ahead=0 if workers == 1 else 2))
        assert blas_threads() == before
    assert [r.name for r in results] == [f"q{i}" for i in range(4)]
    assert seen and all(set(s) == {1} for s in seen)
