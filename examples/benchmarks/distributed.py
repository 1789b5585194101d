"""Benchmark: the ``pairwise`` command with 1 vs 2 processes (``torchrun``, gloo) on this CPU machine.

Each configuration runs ``torchrun --nproc_per_node P -m mast3r_sfm_dpp pairwise`` twice on the same
output folder: the first run computes every pair, the second finds them all on disk, so its time is the
fixed cost (interpreter and torch start, weights, image validation, loading the artefacts). Pair
throughput = pairs / (first - second). Configurations (same 2 cores in all):

* 1 process x 2 threads (what one process gets without torchrun),
* 1 process x 1 thread (the per-process baseline of the next line),
* 2 processes x 1 thread (torchrun, gloo).

Then an estimate for G GPUs from the per-pair arithmetic of ``shared/docs/performance.md``, stated as an
estimate (no GPU measured here).

    python examples/benchmarks/distributed.py [--images DIR] [--num-images 8] [--size 224] [--graph swin-2]

(after ``pip install -e .``, or with ``PYTHONPATH=.`` from the repository root).
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from PIL import Image

from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"

# performance.md: TFLOP per unordered pair of the full-size model at 512x384
SCORE_TFLOP = 1.7  # both decoder orders + 4 Doppelgangers++ head calls, encoder amortised over k = 10 pairs
GEOMETRY_TFLOP = 4 * 0.5  # DPT + descriptor heads on the 4 views, only for kept pairs
GPUS = {  # name: (dense peak TFLOPS, assumed fraction reached by these transformer blocks)
    "H100 SXM, bf16 autocast": (989.0, 0.35),
    "H100 SXM, fp32 (TF32 off)": (67.0, 0.6),
    "A100, bf16 autocast": (312.0, 0.4),
}
ARTEFACT_MB = 4.0  # per pair with geometry at 512x384 (artefact.py), float16 point maps


def prepare_images(src: Path, dst: Path, count: int) -> None:
    """``count`` images of ``src`` (evenly spaced by name), downscaled to at most 640 px, into ``dst``."""
    names = sorted(p.name for p in src.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if len(names) < count:
        sys.exit(f"{src}: {len(names)} images, {count} asked for")
    step = len(names) / count
    dst.mkdir(parents=True)
    for k in range(count):
        with Image.open(src / names[int(k * step)]) as im:
            im.thumbnail((640, 640))
            im.save(dst / names[int(k * step)], quality=95)


def run(procs: int, threads: int, images: Path, out: Path, args: argparse.Namespace) -> float:
    """Seconds of one ``torchrun`` of the pairwise command."""
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env.update(PYTHONPATH=str(REPO), OMP_NUM_THREADS=str(threads), TQDM_DISABLE="1",
               MAST3R_SFM_DPP_CACHE=str(out.parent / "cache"))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(procs),
           "-m", "mast3r_sfm_dpp", "-q", "pairwise", str(images), "--out", str(out), "--weights", str(args.weights),
           "--size", str(args.size), "--graph", args.graph, "--device", "cpu", "--batch-size", str(args.batch_size),
           "--geometry", args.geometry]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if res.returncode:
        sys.exit(f"failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return seconds


def measure(procs: int, threads: int, images: Path, work: Path, args: argparse.Namespace) -> tuple[float, float]:
    """Median (compute + fixed, fixed) seconds over ``args.repeats`` fresh output folders."""
    full, fixed = [], []
    for r in range(args.repeats):
        out = work / f"out_p{procs}_t{threads}_{r}"
        full.append(run(procs, threads, images, out, args))
        fixed.append(run(procs, threads, images, out, args))
        shutil.rmtree(out)
    return statistics.median(full), statistics.median(fixed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=Path, default=SHARED / "data" / "yan2017_cup" / "images")
    parser.add_argument("--weights", type=Path, default=SHARED / "reference" / "tiny_dpp_checkpoint.pth")
    parser.add_argument("--num-images", type=int, default=8)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--graph", default="swin-2")
    parser.add_argument("--geometry", default="kept", choices=("kept", "all", "none"))
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--kept-fraction", type=float, default=0.5,
                        help="for the GPU estimate: share of pairs that get point maps and matches")
    args = parser.parse_args()

    num_pairs = len(make_pairs(args.num_images, args.graph))
    with tempfile.TemporaryDirectory(prefix="bench_dist_") as tmp:
        work = Path(tmp)
        images = work / "images"
        prepare_images(args.images, images, args.num_images)
        configs = [(1, 2), (1, 1), (2, 1)]
        rates = {}
        print(f"{args.num_images} images, graph {args.graph}: {num_pairs} pairs, tiny checkpoint, size {args.size}, "
              f"geometry={args.geometry}, CPU ({os.cpu_count()} cores), median of {args.repeats}")
        print(f"{'processes x threads':>20} {'run s':>8} {'fixed s':>8} {'pairs s':>8} {'pairs/s':>8}")
        for procs, threads in configs:
            full, fixed = measure(procs, threads, images, work, args)
            rates[procs, threads] = num_pairs / max(full - fixed, 1e-9)
            print(f"{procs:>11d} x {threads:<6d} {full:8.1f} {fixed:8.1f} {full - fixed:8.1f} "
                  f"{rates[procs, threads]:8.2f}")
    print(f"2 processes x 1 thread vs 1 process x 2 threads: {rates[2, 1] / rates[1, 2]:.2f}x; "
          f"vs 1 process x 1 thread: {rates[2, 1] / rates[1, 1]:.2f}x")
    print("All three share the same 2 cores: a second process only replaces intra-op threads, so on an idle machine "
          "expect ~1x (a bit more where small ops do not use 2 threads well, a bit less for a second copy of the "
          "weights and start-up). On a loaded machine 2-thread processes lose most (threads wait for each other "
          "while descheduled). torchrun pays with one process per GPU, not per CPU core.")

    tflop = SCORE_TFLOP + args.kept_fraction * GEOMETRY_TFLOP
    print(f"\nEstimate, full-size model at 512x384: {tflop:.1f} TFLOP per pair "
          f"({SCORE_TFLOP} scoring + {args.kept_fraction:.0%} x {GEOMETRY_TFLOP} geometry, performance.md)")
    for name, (peak, frac) in GPUS.items():
        per_gpu = peak * frac / tflop
        write = per_gpu * args.kept_fraction * ARTEFACT_MB
        print(f"  {name:28s} ~{per_gpu:6.0f} pairs/s per GPU (at {frac:.0%} of {peak:g} TFLOPS); G GPUs ~G x that, "
              f"i.e. 10^5 pairs in ~{1e5 / per_gpu / 60:.0f} min / G; artefact writes ~{write:.0f} MB/s per GPU")


if __name__ == "__main__":
    main()
