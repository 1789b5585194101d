"""Part-by-part profile of a whole command: seconds, FLOP and GFLOP/s per part, and the time outside them.

The benchmark replaces the functions that make up each part (a model method on the instance, a function in
the module that calls it, a method on a class) by timing wrappers for the duration of a ``with`` block, so the
product code runs unchanged and pays nothing outside the benchmark. Times are exclusive: a part called inside
another one counts for itself only. FLOP are counted after the run, once per part and argument shapes
(PyTorch's flop counter on the first call's arguments, see ``measure.gflop_of``), times the number of calls.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import resource
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from measure import Timing, gflop_of  # same folder


@dataclass
class Part:
    """What one part did in a run: wall and CPU ``seconds`` and ``cpu`` (exclusive of the parts it called), its
    ``calls``, ``fresh_mb`` (memory it touched for the first time: minor page faults x page size, exclusive; large
    tensors are mapped fresh on every allocation and each first touch of a page costs a kernel fault) and its
    ``gflop`` (filled by :meth:`PartProfiler.count_flops`)."""

    seconds: float = 0.0
    cpu: float = 0.0
    calls: int = 0
    fresh_mb: float = 0.0
    gflop: float = 0.0


@dataclass
class Profile:
    """The parts of one run, its total timing, and the time outside every part."""

    total: Timing
    parts: dict[str, Part] = field(default_factory=dict)

    @property
    def outside(self) -> float:
        return self.total.wall - sum(p.seconds for p in self.parts.values())

    @property
    def gflop(self) -> float:
        return sum(p.gflop for p in self.parts.values())

    @property
    def rate(self) -> float:
        """Effective GFLOP/s of the whole run (all counted work / total wall seconds)."""
        return self.gflop / self.total.wall if self.total.wall > 0 else 0.0

    def scaled(self, factor: float) -> Profile:
        """The profile of ``factor`` times the work (a measured subset of pairs extrapolated)."""
        parts = {k: Part(p.seconds * factor, p.cpu * factor, round(p.calls * factor), p.fresh_mb * factor,
                         p.gflop * factor) for k, p in self.parts.items()}
        return Profile(self.total.scaled(factor), parts)

    def to_json(self) -> dict:
        """A JSON-safe form (:meth:`from_json` reads it back), to pass a profile between processes."""
        return {"total": dataclasses.asdict(self.total),
                "parts": {k: dataclasses.asdict(p) for k, p in self.parts.items()}}

    @classmethod
    def from_json(cls, data: dict) -> Profile:
        return cls(Timing(**data["total"]), {k: Part(**p) for k, p in data["parts"].items()})

    def __add__(self, other: Profile) -> Profile:
        parts = {k: dataclasses.replace(p) for k, p in self.parts.items()}
        for k, p in other.parts.items():
            q = parts.setdefault(k, Part())
            q.seconds, q.cpu, q.calls = q.seconds + p.seconds, q.cpu + p.cpu, q.calls + p.calls
            q.fresh_mb, q.gflop = q.fresh_mb + p.fresh_mb, q.gflop + p.gflop
        return Profile(self.total + other.total, parts)


def signature(value: Any) -> Any:
    """A hashable summary of call arguments: tensor shapes and dtypes, the values of everything else."""
    if isinstance(value, torch.Tensor):
        return ("tensor", tuple(value.shape), str(value.dtype))
    if isinstance(value, (list, tuple)):
        return tuple(signature(v) for v in value)
    if isinstance(value, dict):
        return tuple((k, signature(v)) for k, v in sorted(value.items(), key=lambda kv: str(kv[0])))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return (type(value).__name__, *(signature(getattr(value, f.name)) for f in dataclasses.fields(value)))
    if isinstance(value, (int, float, str, bool, type(None))):
        return value
    return type(value).__name__


PAGE = resource.getpagesize()


def _faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


class PartProfiler:
    """Collects :class:`Part` timings from wrapped functions (see :meth:`patch` and :meth:`run`)."""

    def __init__(self) -> None:
        self.parts: dict[str, Part] = {}
        self._children: list[list[float]] = []  # per open call: wall, CPU seconds and faults in wrapped callees
        self._examples: dict[tuple[str, Any], tuple[Callable, tuple, dict]] = {}
        self._calls: Counter = Counter()
        self.count = True
        """Whether calls are recorded for FLOP counting (off for parts whose FLOP are not of interest)."""

    def wrap(self, part: str, fn: Callable, flops: bool = True) -> Callable:
        """``fn`` timed as ``part``; with ``flops``, the first call of each argument signature is kept for
        :meth:`count_flops`."""

        @functools.wraps(fn)
        def timed_call(*args, **kwargs):
            self._children.append([0.0, 0.0, 0])
            w0, c0, f0 = time.perf_counter(), time.process_time(), _faults()
            try:
                return fn(*args, **kwargs)
            finally:
                own = [time.perf_counter() - w0, time.process_time() - c0, _faults() - f0]
                inner = self._children.pop()
                if self._children:
                    self._children[-1] = [a + b for a, b in zip(self._children[-1], own)]
                p = self.parts.setdefault(part, Part())
                p.seconds, p.cpu, p.calls = p.seconds + own[0] - inner[0], p.cpu + own[1] - inner[1], p.calls + 1
                p.fresh_mb += (own[2] - inner[2]) * PAGE / 2**20
                if flops:
                    key = (part, signature((args, kwargs)))
                    self._calls[key] += 1
                    self._examples.setdefault(key, (fn, args, kwargs))

        return timed_call

    @contextlib.contextmanager
    def patch(self, targets: list[tuple[Any, str, str]] | list[tuple[Any, str, str, bool]]) -> Iterator[None]:
        """Replace ``getattr(owner, name)`` by its timed wrapper for each ``(owner, name, part[, flops])`` while
        the block runs (an instance, a class or a module); everything is restored afterwards."""
        saved = []
        try:
            for owner, name, part, *flops in targets:
                had_own = name in vars(owner)
                original = getattr(owner, name)
                saved.append((owner, name, had_own, vars(owner).get(name)))
                setattr(owner, name, self.wrap(part, original, *flops))
            yield
        finally:
            for owner, name, had_own, original in reversed(saved):
                if had_own:
                    setattr(owner, name, original)
                else:
                    delattr(owner, name)

    def run(self, fn: Callable[[], Any]) -> tuple[Profile, Any]:
        """Run ``fn`` once with fresh parts: its :class:`Profile` (FLOP not counted yet) and its result."""
        self.parts = {}
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        total = Timing(time.perf_counter() - w0, time.process_time() - c0, torch.get_num_threads())
        return Profile(total, self.parts), out

    def count_flops(self, profile: Profile) -> Profile:
        """Fill ``gflop`` of the parts of ``profile`` (recorded since the last call), then forget the calls."""
        per_part: Counter = Counter()
        with torch.inference_mode():
            for (part, sig), calls in self._calls.items():
                fn, args, kwargs = self._examples[(part, sig)]
                per_part[part] += calls * gflop_of(functools.partial(fn, *args, **kwargs))
        for part, gflop in per_part.items():
            if part in profile.parts:
                profile.parts[part].gflop = gflop
        self._calls.clear()
        self._examples.clear()
        return profile


def module_bindings(function: Callable) -> list[tuple[Any, str]]:
    """Every ``(module, name)`` under which ``function`` is bound among the loaded modules (a function imported
    by name into several modules is looked up through each of them)."""
    return [(module, name) for module in list(sys.modules.values()) if module is not None
            for name, value in list(vars(module).items()) if value is function]
