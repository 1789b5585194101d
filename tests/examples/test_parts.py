"""``examples/benchmarks/parts.py``: timed parts are exclusive, FLOP are counted per shape, patches are undone."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import torch

BENCH = Path(__file__).resolve().parents[2] / "examples" / "benchmarks"
sys.path.insert(0, str(BENCH))
parts = __import__("parts")


class _Net:
    def inner(self, a: torch.Tensor) -> torch.Tensor:
        time.sleep(0.05)
        return a @ a

    def outer(self, a: torch.Tensor) -> torch.Tensor:
        time.sleep(0.05)
        return self.inner(a) + self.inner(a)


def test_exclusive_times_flops_and_restore():
    net, original = _Net(), _Net.inner
    profiler = parts.PartProfiler()
    with profiler.patch([(_Net, "inner", "inner"), (_Net, "outer", "outer", False)]):
        profile, out = profiler.run(lambda: [net.outer(torch.ones(8, 8)), net.inner(torch.ones(4, 4))])
    profiler.count_flops(profile)
    assert _Net.inner is original and "inner" not in vars(net)  # the class is as before
    inner, outer = profile.parts["inner"], profile.parts["outer"]
    assert (inner.calls, outer.calls) == (3, 1)
    assert 0.15 <= inner.seconds < 0.3 and 0.05 <= outer.seconds < 0.1  # outer excludes its two inner calls
    assert inner.gflop == (2 * 2 * 8**3 + 2 * 4**3) / 1e9 and outer.gflop == 0  # per call signature, times calls
    assert 0 <= profile.outside < profile.total.wall - 0.2
    assert torch.equal(out[0], torch.full((8, 8), 16.0))


def test_scaled_and_summed_profiles():
    p = parts.Profile(parts.Timing(2.0, 2.0, 1), {"a": parts.Part(1.0, 1.0, 2, 10.0, 4.0)})
    q = p.scaled(3) + p
    assert q.total.wall == 8.0 and q.parts["a"].seconds == 4.0 and q.parts["a"].calls == 8
    assert q.gflop == 16.0 and q.rate == 2.0 and q.outside == 4.0
    back = parts.Profile.from_json(json.loads(json.dumps(q.to_json())))  # as passed between processes
    assert back == q and back.total.share == q.total.share


def test_module_bindings_finds_every_import():
    module = SimpleNamespace()
    sys.modules["_parts_probe"] = module  # a module that bound a function under another name
    try:
        module.alias = parts.signature
        assert (module, "alias") in parts.module_bindings(parts.signature)
    finally:
        del sys.modules["_parts_probe"]
