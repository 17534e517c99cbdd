"""Batching across worker threads: concurrent calls meet in one batch, each gets its own rows."""

import threading

import numpy as np
import pytest
import torch

from ulfloc_ns.loading import load_map
from ulfloc_ns.localization.batching import Batcher, _BatchedRenderer, batched
from ulfloc_ns.localization.localizer import Localizer
from ulfloc_ns.localization.queries import split_queries
from ulfloc_ns.localization.run import localized as localized_loop


def _concurrently(fn, args):
    """fn(*a) for each a in args, all threads released at once; their results in order."""
    out, start = [None] * len(args), threading.Barrier(len(args))

    def run(i):
        start.wait()
        try:
            out[i] = fn(*args[i])
        except Exception as e:  # noqa: BLE001 - handed to the test
            out[i] = e

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(args))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def test_concurrent_calls_meet_by_key_and_get_their_own_rows():
    seen = []

    def fn(key, x, y):
        seen.append((key, len(x)))
        return x * 2 + y, x.sum(1, keepdim=True)

    b = Batcher(fn, max_batch=4, wait_s=2.0)
    xs = [torch.full((1, 3), float(i)) for i in range(6)]
    keys = ["a", "a", "a", "a", "b", "b"]
    out = _concurrently(lambda k, x: b(k, x, x + 1), list(zip(keys, xs)))
    for x, (double, total) in zip(xs, out):
        assert torch.equal(double, x * 2 + x + 1) and torch.equal(total, x.sum(1, keepdim=True))
    # The four "a" calls fill a batch (no waiting), the two "b" calls wait out the window together.
    assert sorted(seen) == [("a", 4), ("b", 2)] and b.sizes == {2: 1, 4: 1} and b.mean_size == 3


def test_a_lone_call_runs_on_its_own_inputs_and_errors_reach_every_caller():
    got = []
    b = Batcher(lambda key, x: got.append(x) or (x,), max_batch=2, wait_s=0.01)
    x = torch.ones(1, 2)
    assert b("k", x)[0] is x and got[0] is x  # nothing concatenated: the serial loop's inputs

    def boom(key, x):
        raise ValueError(f"batch of {len(x)}")

    b = Batcher(boom, max_batch=2, wait_s=2.0)
    out = _concurrently(lambda x: b("k", x), [(torch.ones(1, 2),), (torch.ones(1, 2),)])
    assert all(isinstance(e, ValueError) and str(e) == "batch of 2" for e in out)


def test_batched_renders_meet_on_the_maps_device():
    """Callers hand viewmats and Ks from the host or from the map's device (on a GPU: render-and-match
    and direct alignment): a batch of both reaches the map on its device, each caller gets its rows.
    The meta device stands in for a GPU."""
    class Map:
        device, seen = torch.device("meta"), []

        def render(self, v, K, W, H, mode, sh_degree):
            self.seen.append((len(v), v.device.type, K.device.type))
            return torch.zeros(len(v), H, W, 4, device=v.device), torch.zeros(len(v), H, W, 1, device=v.device)

    m = Map()
    renderer = _BatchedRenderer(m, max_batch=2, wait_s=2.0)
    calls = [(torch.eye(4)[None], torch.eye(3)[None]), (torch.eye(4, device="meta")[None], torch.eye(3)[None])]
    out = _concurrently(lambda v, K: renderer.render(v, K, 8, 6), calls)
    assert m.seen == [(2, "meta", "meta")] and all(r[0].shape == (1, 6, 8, 4) for r in out), out


def test_batched_localization_gives_the_serial_loops_poses(localized):
    """Two workers with their network calls and renders batched (a long window, so that they meet on the
    CPU too): batches form, the extractor and model are restored afterwards, and the poses are the
    unbatched loop's to rounding (batched convolutions differ in the last bits)."""
    config_path, lm, _, _, loc_cmd = localized
    tm = load_map(config_path, "cpu")
    loc = Localizer.from_map(tm, lm, loc_cmd.settings)
    queries = split_queries(tm.split_outputs("test"))[:4]
    serial = list(localized_loop(loc, queries, workers=1, read_ahead=0))
    model = loc.refiner.model
    with batched(loc, 2, wait_s=0.5) as (network, render):
        piped = list(localized_loop(loc, queries, workers=2, read_ahead=2))
    assert network.sizes[2] > 0 and render.sizes[2] > 0
    assert loc.extractor.batcher is None and loc.refiner.model is model
    assert [r.name for r in piped] == [q.name for q in queries]
    assert [r.success for r in piped] == [r.success for r in serial] and sum(r.success for r in serial) >= 3
    diff = [np.abs(a.pose_w2c - b.pose_w2c).max() for a, b in zip(serial, piped) if a.success]
    assert np.median(diff) < 1e-4, diff


def test_streams_and_batches_do_not_combine():
    with pytest.raises(Exception, match="do not combine"):
        list(localized_loop(object(), [], workers=2, streams=True, batch=2))
