"""``examples/benchmarks/gpu_check.py`` on the CPU: every section for real (``--device cpu --quick``, the
2-process run with gloo), and the CUDA-only calls (memory counters, synchronisation, device properties)
mocked where no GPU exists."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

pytestmark = pytest.mark.slow  # minutes of CPU: the slow tier (pytest -m slow)

BENCH = Path(__file__).resolve().parents[2] / "examples" / "benchmarks"
sys.path.insert(0, str(BENCH))
gpu_check = pytest.importorskip("gpu_check")

CUDA = torch.device("cuda")
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def dry_run(reference) -> str:
    """stdout of the whole check on the CPU (small model, 3 images at 224, 3 pairs)."""
    done = subprocess.run([sys.executable, str(BENCH / "gpu_check.py"), "--device", "cpu", "--quick",
                           "--budget-s", "1e9"],
                          capture_output=True, text=True, timeout=1500,
                          env={**os.environ, "PYTHONPATH": str(BENCH.parents[1]), "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.mark.slow
def test_dry_run_prints_every_section(dry_run, manifest):
    out = dry_run
    assert "FAILED" not in out, out
    assert "skipped" not in out, out
    for name in ("float32", "bf16"):
        rate = re.search(rf"\[score {name}\] score {name}: ([0-9.]+) pairs/s", out)
        assert rate and float(rate.group(1)) > 0, out
        assert re.search(rf"\[pairwise {name}\] pairwise stage {name}: [0-9.]+ pairs/s .* [1-9][0-9]* matches", out)
    assert out.count("peak GPU memory n/a (not CUDA)") == 4
    bench = re.search(r"benchmark pairs: bf16 vs float32 max \|score diff\| ([0-9.e+-]+) over 3 pair", out)
    assert bench and float(bench.group(1)) < 0.1  # bf16 rounding, not a different computation
    for case in manifest["cases"]:  # every case of the reference set, whatever its size
        label = re.escape(f"{case['name']} at {case['size']}")
        assert re.search(rf"reference pair {label}: bf16 vs float32 max \|score diff\| [0-9.e+-]+ over 1 pair", out)
    assert re.search(r"\[alignment\] alignment on cpu: .* 4 images", out)
    two = re.search(r"nccl: 2 processes \(cpu, cpu\): 3 pairs .* shares \[(\d+), (\d+)\]; merge pass loaded 3/3, "
                    r"computed 0", out)
    assert two and int(two.group(1)) + int(two.group(2)) == 3, out


def test_cuda_only_calls_are_mocked_honestly(monkeypatch):
    calls = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: calls.append(("sync", device)))
    monkeypatch.setattr(torch.cuda, "reset_peak_memory_stats", lambda device=None: calls.append(("reset", device)))
    monkeypatch.setattr(torch.cuda, "max_memory_allocated", lambda device=None: 3 * 2**30)
    gpu_check.sync_of(CUDA)()
    gpu_check.reset_peak_memory(CUDA)
    assert gpu_check.peak_memory(CUDA) == "peak GPU memory 3.00 GiB"
    assert calls == [("sync", CUDA), ("reset", CUDA)]
    gpu_check.sync_of(CPU)()
    gpu_check.reset_peak_memory(CPU)
    assert len(calls) == 2 and gpu_check.peak_memory(CPU).endswith("n/a (not CUDA)")

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_properties",
                        lambda d: SimpleNamespace(name="H100", total_memory=80 * 2**30))
    assert gpu_check.describe(CUDA).startswith("H100, 80 GiB, 2 GPU(s)")
    assert gpu_check.wants_two_processes(CUDA, quick=False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert not gpu_check.wants_two_processes(CUDA, quick=False)
    assert not gpu_check.wants_two_processes(CPU, quick=False) and gpu_check.wants_two_processes(CPU, quick=True)


def test_no_cuda_exits_with_a_message(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert gpu_check.main([]) == 2
    assert "no CUDA device" in capsys.readouterr().out


def test_nccl_run_reports_a_failed_launch(tmp_path):
    seen = {}

    def launcher(cmd, **kwargs):
        seen["cmd"], seen["env"] = cmd, kwargs["env"]
        return SimpleNamespace(returncode=1, stdout="", stderr="NCCL error: unhandled system error")

    lines = gpu_check.nccl_run(CUDA, False, tmp_path, launcher)
    assert lines[0].startswith("2-process run FAILED (exit 1)") and "NCCL error" in lines[0]
    assert "--nproc_per_node=2" in seen["cmd"] and seen["cmd"][-2:] == ["--device", "cuda"]
    assert str(BENCH.parents[1]) in seen["env"]["PYTHONPATH"]


def test_section_budget_and_errors(capsys):
    assert not gpu_check.section("late", lambda: ["never"], deadline=0.0)
    assert gpu_check.section("boom", lambda: [][1], deadline=float("inf"))
    out = capsys.readouterr().out
    assert "[late] skipped: time budget spent" in out and "never" not in out
    assert "[boom] FAILED:" in out and "IndexError" in out
