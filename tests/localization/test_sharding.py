"""Query shards and resuming across world sizes, without a map (a stub localizer)."""

import json

import numpy as np

from ulfloc_ns.localization.distributed import Shard
from ulfloc_ns.localization.localize import Query, run_queries


class StubLocalizer:
    def __init__(self):
        self.calls = []

    def localize(self, q: Query) -> dict:
        self.calls.append(q.name)
        return {"name": q.name, "success": False, "failure": "stub"}


def test_shards_partition_the_queries():
    taken = [[i for i in range(11) if Shard(r, 3).takes(i)] for r in range(3)]
    assert sorted(sum(taken, [])) == list(range(11)) and taken[1] == [1, 4, 7, 10]


def test_resume_skips_queries_finished_by_any_rank(tmp_path):
    queries = [Query(f"q{i}", None, np.eye(3), error="unreadable", index=i) for i in range(5)]
    # An interrupted 2-process run: rank 1 finished q1, its line for q3 was cut mid-write.
    (tmp_path / "results.rank1.jsonl").write_text(
        json.dumps({"name": "q1", "success": False, "failure": "done by rank 1"}) + '\n{"name": "q3", "succ')
    stub = StubLocalizer()
    summary = run_queries(stub, queries, tmp_path)
    assert stub.calls == ["q0", "q2", "q3", "q4"]
    assert summary["failures"]["q1"] == "done by rank 1" and summary["num_queries"] == 5
    assert [r["name"] for r in json.loads((tmp_path / "results.json").read_text())] == [q.name for q in queries]
