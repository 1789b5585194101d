"""How the alignment scales: synthetic scenes of N cameras with retrieval-like graphs, N up to 1,000+.

Each N runs in its own process (so that its peak RSS is its own): the scene is generated straight into a
temporary artefact store (96x72 images by default, ``mild`` noise) and aligned from there with the
default :class:`~mast3r_sfm_dpp.sfm.align.config.AlignConfig` (``refine``: coarse + fine). The scene is
a street-like sequence (forward-looking cameras 5 cm apart going round a 26 m block inside the box
room: 1,000 cameras go round about twice, so the second lap revisits the first; fewer cameras cover a
shorter stretch at the same density) with the ``retrieval-20-10`` graph computed on noisy true
overlaps: about 10 neighbours per image, some of them on the other lap. Printed per N: pairs, matches, seconds per
coarse and fine iteration, setup and total seconds, peak RSS, ATE_rel, median and max RRE, and which
stage produced the result; then the growth exponents of time and memory in N (least-squares slopes in
log-log). ``--ring`` adds the 128-camera 360-degree ring with a non-cyclic window graph.

    python examples/benchmarks/scale.py                              # N = 8 32 128 512 1000
    python examples/benchmarks/scale.py --sizes 8 32 128 --ring      # smaller, plus the ring
    python examples/benchmarks/scale.py --sizes 1000 --trajectory ring --outliers 0.25 --threads 1
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

COLUMNS = ("N", "pairs", "matches", "gen_s", "setup_s", "coarse_s_it", "fine_s_it", "total_s", "peak_rss_mb",
           "ate_rel", "rre_med", "rre_max", "stage")


def worker(args: argparse.Namespace) -> dict:
    """One scene, in this process: generate into a temporary store, align, evaluate."""
    import torch

    from mast3r_sfm_dpp.core.timing import peak_rss_mb
    from mast3r_sfm_dpp.sfm.align.component import align_component
    from mast3r_sfm_dpp.sfm.align.config import AlignConfig
    from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
    from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

    if args.threads:
        torch.set_num_threads(args.threads)
    n = args.worker
    scfg = SyntheticConfig(n_images=n, width=args.size, height=args.size * 3 // 4, preset=args.preset,
                           outlier_frac=args.outliers, graph=args.graph, dtype="float16", seed=args.seed,
                           trajectory=args.trajectory, span_deg=360.0, street_step=args.step)
    with tempfile.TemporaryDirectory(prefix="scale_bench_") as tmp:
        t0 = time.perf_counter()
        scene = make_scene(scfg, store=ArtefactStore(tmp) if not args.in_memory else None)
        gen = time.perf_counter() - t0
        cfg = AlignConfig(level=args.level, device=args.device, init=args.init)
        if args.iters is not None:
            cfg = replace(cfg, niter1=args.iters, niter2=args.iters)
        t0 = time.perf_counter()
        comp = align_component(scene.artefacts, scene.images, cfg, progress=not args.quiet)
        total = time.perf_counter() - t0
        m = scene.evaluate(comp)
    st = comp.stats
    return {"N": n, "pairs": st["pairs"], "matches": st["matches"], "gen_s": gen, "setup_s": st["setup_seconds"],
            "coarse_s_it": st["coarse_s_per_iter"], "fine_s_it": st.get("fine_s_per_iter", float("nan")),
            "total_s": total, "peak_rss_mb": peak_rss_mb(), "ate_rel": m["ate_rel"], "rre_med": m["rre_med"],
            "rre_max": m["rre_max"], "stage": st["stage"], "graph": args.graph, "trajectory": args.trajectory}


def _run_one(n: int, args: argparse.Namespace, graph: str | None = None, trajectory: str | None = None) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", str(n), "--quiet",
           "--size", str(args.size), "--preset", args.preset, "--graph", graph or args.graph,
           "--trajectory", trajectory or args.trajectory, "--level", args.level, "--device", args.device,
           "--init", args.init, "--seed", str(args.seed), "--step", str(args.step)]
    for flag, value in (("--outliers", args.outliers), ("--iters", args.iters), ("--threads", args.threads)):
        if value is not None:
            cmd += [flag, str(value)]
    if args.in_memory:
        cmd.append("--in-memory")
    out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _fmt(row: dict) -> str:
    cells = []
    for c in COLUMNS:
        v = row[c]
        cells.append(f"{v:>12s}" if isinstance(v, str) else f"{v:12d}" if isinstance(v, int) else f"{v:12.4g}")
    return " ".join(cells)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[8, 32, 128, 512, 1000], help="camera counts N")
    parser.add_argument("--size", type=int, default=96, help="image width (height = 3/4 of it); default 96")
    parser.add_argument("--preset", default="mild", help="noise preset (clean, mild, hard); default mild")
    parser.add_argument("--outliers", type=float, default=None, help="fraction of outlier matches (preset's)")
    parser.add_argument("--graph", default="retrieval-20-10", help="scene graph; default retrieval-20-10")
    parser.add_argument("--trajectory", default="street", choices=("street", "ring"), help="camera path")
    parser.add_argument("--step", type=float, default=0.05,
                        help="street: metres between consecutive cameras (default 0.05: 1,000 cameras go about "
                             "twice round the 26 m block, fewer cover a shorter stretch of it)")
    parser.add_argument("--ring", action="store_true",
                        help="also the 128-camera 360-degree ring with a non-cyclic window graph (swin-3-noncyclic)")
    parser.add_argument("--level", default="refine", help="alignment level; default refine")
    parser.add_argument("--init", default="global", choices=("global", "tree"), help="first poses")
    parser.add_argument("--iters", type=int, default=None, help="iterations of each stage (default: the config's)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--device", default="cpu", help="torch device of the optimisation (cpu, cuda)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--in-memory", action="store_true", help="keep the artefacts in memory, not in a store")
    parser.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        print(json.dumps(worker(args)), flush=True)
        return
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; {args.trajectory} scenes, {args.graph}, "
          f"{args.size}x{args.size * 3 // 4}, preset {args.preset}"
          + (f", {args.outliers:.0%} outliers" if args.outliers is not None else ""), flush=True)
    print(" ".join(f"{c:>12s}" for c in COLUMNS), flush=True)
    rows = []
    for n in sorted(args.sizes):
        rows.append(_run_one(n, args))
        print(_fmt(rows[-1]), flush=True)
    if args.ring:
        ring = _run_one(128, args, graph="swin-3-noncyclic", trajectory="ring")
        print(_fmt(ring), " <- 360-degree ring, swin-3-noncyclic", flush=True)
    big = [r for r in rows if r["N"] >= 32]
    if len(big) >= 2:
        logn = np.log([r["N"] for r in big])
        for name, key in (("total time", "total_s"), ("coarse s/iter", "coarse_s_it"), ("peak RSS", "peak_rss_mb"),
                          ("matches", "matches")):
            slope = np.polyfit(logn, np.log([r[key] for r in big]), 1)[0]
            print(f"{name} grows as N^{slope:.2f} (N = {', '.join(str(r['N']) for r in big)})")
        per_match = [r["coarse_s_it"] / r["matches"] * 1e6 for r in big]
        print("coarse us per match and iteration: " + ", ".join(f"{p:.2f}" for p in per_match))
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
