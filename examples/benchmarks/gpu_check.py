"""GPU check: throughput, memory, bf16 accuracy, alignment and a 2-process NCCL run, on a CUDA machine.

Prints, within about 8 minutes on one recent GPU (each section is timed; sections stop being started
once ``--budget-s`` is spent):

1. the device and its float32 / bf16 matmul rates;
2. pairs/s of ``score`` (:func:`~mast3r_sfm_dpp.classifier.scoring.score_pairs`) and of the pairwise stage
   (:func:`~mast3r_sfm_dpp.sfm.pairwise.stage.compute_artefacts`, geometry and matching for every pair) at full
   size (DGPP_VITL_512, random weights, the example renders at 512x384), in float32 and in bf16 autocast,
   with the peak GPU memory of each run;
3. the bf16-vs-float32 score deviation on the benchmark pairs and on the reference pair (tiny reference
   checkpoint, when ``../shared/reference`` is present), and how many pairs change side of tau;
4. the alignment of a synthetic scene (:mod:`mast3r_sfm_dpp.testing`) on the GPU against the CPU: time,
   pose errors against the truth, largest camera-centre difference between the two;
5. with two or more GPUs: the pairwise stage in 2 processes (``torchrun``, NCCL), each rank its share, then
   a merge pass that must find every pair on disk.

Every section runs as a function of the device, so ``--device cpu --quick`` runs the whole script on a CPU
(small model, 3 images at 224; the 2-process run then uses gloo): ``tests/examples/test_gpu_check.py`` does.

    PYTHONPATH=. python examples/benchmarks/gpu_check.py            # on a CUDA machine
    PYTHONPATH=. python examples/benchmarks/gpu_check.py --device cpu --quick
"""
from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from forward import random_model  # same folder
from measure import Timing, matmul_peak, timed
from scoring import REFERENCE, TAU, example_images, reference_scores

from backbone.config import DGPP_VITL_512
from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.classifier.scoring import score_pairs
from mast3r_sfm_dpp.distributed import assign_pairs, distributed_session
from mast3r_sfm_dpp.sfm.align.component import align_component
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig, compute_artefacts
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

REPO = Path(__file__).resolve().parents[2]
QUICK_CONFIG = DGPP_VITL_512.with_(enc_depth=2, dec_embed_dim=192, dec_num_heads=4, dec_depth=10)
"""A small architecture with the Doppelgangers++ heads, for ``--quick`` (CPU dry runs and tests)."""
PRECISIONS = {"float32": None, "bf16": "bf16"}
"""Label -> the ``autocast`` argument of ``score_pairs`` / ``PairwiseConfig``."""


# ---------------------------------------------------------------------------------------------- device
def sync_of(device: torch.device) -> Callable[[], None]:
    """A function that waits for the device's queued work (nothing to wait for on the CPU)."""
    return (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)


def reset_peak_memory(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_memory(device: torch.device) -> str:
    """Peak allocated GPU memory since the last reset, as text ('n/a' off CUDA)."""
    if device.type != "cuda":
        return "peak GPU memory n/a (not CUDA)"
    return f"peak GPU memory {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB"


def gpu_count() -> int:
    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def wants_two_processes(device: torch.device, quick: bool) -> bool:
    """The 2-process section runs with two GPUs, or as a gloo dry run in ``--quick`` CPU mode."""
    return (device.type == "cuda" and gpu_count() >= 2) or (device.type == "cpu" and quick)


def describe(device: torch.device) -> str:
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        return (f"{props.name}, {props.total_memory / 2**30:.0f} GiB, {gpu_count()} GPU(s), torch {torch.__version__}, "
                f"CUDA {torch.version.cuda}, bf16 {'yes' if torch.cuda.is_bf16_supported() else 'no'}")
    return f"CPU ({torch.get_num_threads()} threads), torch {torch.__version__}"


# ---------------------------------------------------------------------------------------------- sections
def matmul_rates(device: torch.device) -> dict[str, float]:
    """GFLOP/s of a 4096^3 product (CPU dry run: 256^3) in float32 and bf16."""
    n, repeats = (4096, 10) if device.type == "cuda" else (256, 2)
    return {name: matmul_peak(n, repeats, device, dtype, sync_of(device))[0]
            for name, dtype in (("float32", torch.float32), ("bf16", torch.bfloat16))}


def score_run(model, images, pairs, device: torch.device, autocast: str | None) -> tuple[Timing, np.ndarray, str]:
    """Timed ``score_pairs`` (after a one-pair warm-up): timing, scores, peak memory."""
    score_pairs(images, pairs[:1], model, device=str(device), autocast=autocast, progress=False)
    reset_peak_memory(device)
    t, scores = timed(lambda: score_pairs(images, pairs, model, tau=TAU, device=str(device), autocast=autocast,
                                          progress=False), sync_of(device))
    return t, np.array([s.score for s in scores]), peak_memory(device)


def pairwise_run(model, files, images, pairs, device: torch.device, autocast: str | None) -> tuple[Timing, int, str]:
    """Timed pairwise stage with geometry for every pair: timing, matches, peak memory."""
    pre = PreprocessConfig(size=max(images[0].shape))
    config = PairwiseConfig(geometry="all", device=str(device), autocast=autocast)
    with tempfile.TemporaryDirectory() as tmp:
        compute_artefacts(files, pairs[:1], model, "random", ArtefactStore(Path(tmp) / "warm"), config, pre,
                          progress=False, prepared=images)
        reset_peak_memory(device)
        t, (arts, _) = timed(lambda: compute_artefacts(files, pairs, model, "random", ArtefactStore(Path(tmp) / "run"),
                                                       config, pre, progress=False, prepared=images), sync_of(device))
    return t, sum(len(a.geometry["xy_i"]) for a in arts), peak_memory(device)


def deviation(label: str, bf16: np.ndarray, fp32: np.ndarray) -> str:
    flips = int(((bf16 >= TAU) != (fp32 >= TAU)).sum())
    return (f"{label}: bf16 vs float32 max |score diff| {np.abs(bf16 - fp32).max():.2e} over {len(fp32)} pair(s), "
            f"{flips} change side of tau={TAU}")


def reference_deviation(device: torch.device) -> list[str]:
    """bf16 vs float32 on every reference pair (tiny checkpoint); empty without the reference set."""
    scores = reference_scores({name: {"device": str(device), "autocast": ac} for name, ac in PRECISIONS.items()})
    return [deviation(f"reference pair {label}", np.array([got["bf16"]]), np.array([got["float32"]]))
            for label, got in scores.items()]


def alignment(device: torch.device, quick: bool) -> list[str]:
    """A synthetic scene aligned on ``device`` and on the CPU: timings, pose errors, centre difference."""
    scene = make_scene(SyntheticConfig(n_images=4 if quick else 8, preset="clean" if quick else "mild"))
    iters = {"niter1": 30, "niter2": 10} if quick else {}
    results = {}
    for name, dev in (("cpu", "cpu"), (device.type, str(device))):
        if name in results:
            continue
        t, comp = timed(lambda dev=dev: align_component(scene.artefacts, scene.images,
                                                        AlignConfig(device=dev, **iters)),
                        sync_of(torch.device(dev)))
        results[name] = (t, comp, scene.evaluate(comp))
    lines = [f"alignment on {name}: {t}, {len(comp.names)} images, "
             + ", ".join(f"{k} {v:.3g}" for k, v in sorted(m.items())) for name, (t, comp, m) in results.items()]
    if len(results) == 2:
        (_, a, _), (_, b, _) = results.values()
        def centre(comp):
            return np.stack([im.cam2world[:3, 3] for im in comp.images])

        lines.append(f"alignment {device.type} vs cpu: largest camera-centre difference "
                     f"{np.abs(centre(a) - centre(b)).max():.2e} (scene units)")
    return lines


def nccl_run(device: torch.device, quick: bool, out: Path, launcher: Callable[..., subprocess.CompletedProcess]
             = subprocess.run) -> list[str]:
    """The pairwise stage in 2 processes under ``torchrun`` (NCCL on CUDA, gloo on the CPU); its report lines."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(Path(__file__)),
           "--nccl-worker", str(out), "--device", device.type] + (["--quick"] if quick else [])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    if device.type == "cpu":
        env["OMP_NUM_THREADS"] = "1"
    done = launcher(cmd, env=env, capture_output=True, text=True, timeout=300)
    report = [ln for ln in done.stdout.splitlines() if ln.startswith("nccl:")]
    if done.returncode != 0 or not report:
        return [f"2-process run FAILED (exit {done.returncode}): {done.stderr.strip()[-2000:]}"]
    return report


def nccl_worker(out: Path, device: str, quick: bool) -> None:
    """One rank of :func:`nccl_run`: its share of the pairs into a shared store, then rank 0 merges."""
    with distributed_session(device) as session:
        model, files, images, pairs = workload(quick, 0)
        store = ArtefactStore(out)
        config = PairwiseConfig(geometry="all", device=str(session.device))
        pre = PreprocessConfig(size=max(images[0].shape))
        mine = [pairs[k] for k in assign_pairs(pairs, session.info.world_size)[session.info.rank]]
        t, _ = timed(lambda: compute_artefacts(files, mine, model, "random", store, config, pre, progress=False,
                                               prepared=images), sync_of(session.device))
        shares = session.all_gather((len(mine), t.wall, str(session.device)))
        if session.is_main:
            _, stats = compute_artefacts(files, pairs, model, "random", store, config, pre, progress=False,
                                         prepared=images)
            slowest = max(s[1] for s in shares)
            print(f"nccl: {session.info.world_size} processes ({', '.join(s[2] for s in shares)}): {len(pairs)} pairs "
                  f"in {slowest:.1f} s (slowest rank) = {len(pairs) / slowest:.2f} pairs/s; shares "
                  f"{[s[0] for s in shares]}; merge pass loaded {stats.loaded}/{len(pairs)}, computed {stats.computed}",
                  flush=True)


# ---------------------------------------------------------------------------------------------- main
def workload(quick: bool, seed: int):
    """Model, image files, prepared images and pairs of the check (the same on every rank)."""
    torch.manual_seed(seed)
    model = random_model(QUICK_CONFIG if quick else DGPP_VITL_512)
    files, images = example_images(3 if quick else 12, 224 if quick else 512)
    return model, files, images, make_pairs(len(images), "swin-1" if quick else "swin-3")


def section(title: str, fn: Callable[[], list[str]], deadline: float) -> bool:
    """Print a section's lines (or its error); False if the time budget was already spent."""
    if time.perf_counter() > deadline:
        print(f"[{title}] skipped: time budget spent", flush=True)
        return False
    start = time.perf_counter()
    try:
        lines = fn()
    except Exception:  # report and go on: one failing section must not hide the others
        lines = ["FAILED:\n" + traceback.format_exc()]
    for ln in lines:
        print(f"[{title}] {ln}", flush=True)
    print(f"[{title}] ({time.perf_counter() - start:.1f} s)", flush=True)
    return True


def run_checks(device: torch.device, quick: bool, budget_s: float) -> None:
    deadline = time.perf_counter() + budget_s
    print(f"device: {describe(device)}", flush=True)
    section("matmul", lambda: [f"{k} {v:.0f} GFLOP/s" for k, v in matmul_rates(device).items()], deadline)
    model, files, images, pairs = workload(quick, 0)
    h, w = images[0].shape
    print(f"workload: {'QUICK_CONFIG' if quick else 'DGPP_VITL_512'} (random weights), {len(images)} images at "
          f"{w}x{h}, {len(pairs)} pairs", flush=True)
    scores: dict[str, np.ndarray] = {}

    def score_lines(name: str, autocast: str | None) -> list[str]:
        t, scores[name], mem = score_run(model, images, pairs, device, autocast)
        return [f"score {name}: {len(pairs) / t.wall:.2f} pairs/s ({t}), {mem}"]

    def pairwise_lines(name: str, autocast: str | None) -> list[str]:
        t, matches, mem = pairwise_run(model, files, images, pairs, device, autocast)
        return [f"pairwise stage {name}: {len(pairs) / t.wall:.2f} pairs/s ({t}), {matches} matches, {mem}"]

    for name, autocast in PRECISIONS.items():
        section(f"score {name}", lambda name=name, autocast=autocast: score_lines(name, autocast), deadline)
    for name, autocast in PRECISIONS.items():
        section(f"pairwise {name}", lambda name=name, autocast=autocast: pairwise_lines(name, autocast), deadline)
    section("bf16 deviation", lambda: ([deviation("benchmark pairs", scores["bf16"], scores["float32"])]
                                       if len(scores) == 2 else ["needs both score runs"])
            + (reference_deviation(device) or [f"reference pair: {REFERENCE} not found, skipped"]), deadline)
    section("alignment", lambda: alignment(device, quick), deadline)
    if wants_two_processes(device, quick):
        with tempfile.TemporaryDirectory() as tmp:
            section("2 processes", lambda: nccl_run(device, quick, Path(tmp)), deadline)
    else:
        print(f"[2 processes] skipped: {gpu_count()} GPU(s), 2 needed", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="cuda (default) or cpu (a dry run of every section)")
    parser.add_argument("--quick", action="store_true", help="small model, 3 images at 224 (CPU dry runs)")
    parser.add_argument("--budget-s", type=float, default=420.0, help="no section starts after this many seconds")
    parser.add_argument("--nccl-worker", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.nccl_worker is not None:
        nccl_worker(args.nccl_worker, args.device, args.quick)
        return 0
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("no CUDA device: run on a GPU machine, or pass --device cpu --quick for a dry run", flush=True)
        return 2
    torch.backends.cuda.matmul.allow_tf32 = False  # float32 means float32
    torch.backends.cudnn.allow_tf32 = False
    run_checks(device, args.quick, args.budget_s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
