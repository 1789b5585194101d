"""Benchmark of the sparse global alignment on synthetic scenes (swin-3 graphs, 512x384, 'mild' noise).

Prints, for the official setup (8 images, swin-2-noncyclic) and then per image count, the number of
pairs and matches, seconds per coarse and fine iteration, the total alignment time and the peak-RSS
growth of the alignment, and the ratio of the coarse seconds per iteration to the official figure
(about 0.15 s per coarse iteration for 8 images / 13 pairs / 33k matches on these 2-core CPUs,
docs/method.md §8.2 and shared/docs/performance.md), also per match.

    python examples/benchmarks/align.py                    # 8, 32, 128 images, default iterations (300 + 150)
    python examples/benchmarks/align.py --sizes 8 32 --threads 1 --device cuda

With ``--iters N`` both stages run N iterations (seconds per iteration stay comparable; the total is then
also extrapolated to the default iterations).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from mast3r_sfm_dpp.core.timing import peak_rss_mb
from mast3r_sfm_dpp.sfm.align.component import align_component
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

OFFICIAL_S_PER_ITER = 0.15
"""Official coarse seconds per iteration, 8 images / 13 pairs (about 33k matches), idle 2-core CPU."""
OFFICIAL_MATCHES = 33e3
"""Unique matches of that official run."""


def run(n: int, iters: int | None, threads: int | None, device: str, graph: str = "swin-3-noncyclic") -> dict:
    scene = make_scene(SyntheticConfig(n_images=n, span_deg=360.0 if n > 12 else 120.0, graph=graph,
                                       preset="mild", dtype="float16"))
    cfg = AlignConfig(level="refine", num_threads=threads, device=device)
    if iters is not None:
        cfg = replace(cfg, niter1=iters, niter2=iters)
    before = peak_rss_mb()
    t0 = time.perf_counter()
    comp = align_component(scene.artefacts, scene.images, cfg)
    total = time.perf_counter() - t0
    st = comp.stats
    default = AlignConfig()
    full = (total + (default.niter1 - st["coarse_iters"]) * st["coarse_s_per_iter"]
            + (default.niter2 - st["fine_iters"]) * st["fine_s_per_iter"])
    m = scene.evaluate(comp)
    return {"graph": graph, "images": n, "pairs": st["pairs"], "matches": st["matches"],
            "setup_s": st["setup_seconds"],
            "coarse_s_it": st["coarse_s_per_iter"], "fine_s_it": st["fine_s_per_iter"], "total_s": total,
            "total_default_s": full, "rss_growth_mb": peak_rss_mb() - before, "ate_rel": m["ate_rel"],
            "rre_med": m["rre_med"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[8, 32, 128], help="image counts")
    parser.add_argument("--iters", type=int, default=None, help="iterations per stage (default: AlignConfig's)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--device", default="cpu", help="torch device")
    args = parser.parse_args()
    header = ("images", "pairs", "matches", "setup_s", "coarse_s_it", "fine_s_it", "total_s", "total_default_s",
              "rss_growth_mb", "ate_rel", "rre_med")
    print(" ".join(f"{h:>15s}" for h in header))
    baseline = run(8, args.iters, args.threads, args.device, graph="swin-2-noncyclic")
    print(" ".join(f"{baseline[h]:15.4g}" for h in header), " <- the official setup (swin-2)", flush=True)
    rows = []
    for n in sorted(args.sizes):
        row = run(n, args.iters, args.threads, args.device)
        rows.append(row)
        print(" ".join(f"{row[h]:15.4g}" for h in header), flush=True)
    for row in [baseline] + rows:
        per_match = row["coarse_s_it"] / row["matches"] * 1e6
        official = OFFICIAL_S_PER_ITER / OFFICIAL_MATCHES * 1e6
        ratio = OFFICIAL_S_PER_ITER / row["coarse_s_it"]
        print(f"{row['images']:4d} images {row['graph']:16s}: coarse {row['coarse_s_it']:.4f} s/iter "
              f"(official 8 images: {OFFICIAL_S_PER_ITER} s/iter, ratio {ratio:.2f}); "
              f"{per_match:.2f} us per match and iteration vs official {official:.2f} "
              f"(ratio {official / per_match:.1f}); RSS growth {row['rss_growth_mb'] / row['matches'] * 1e3:.2f} "
              "kB per match")
    if len(rows) > 1:
        growth = np.polyfit(np.log([r["matches"] for r in rows]), np.log([r["coarse_s_it"] for r in rows]), 1)[0]
        print(f"coarse time per iteration grows as matches^{growth:.2f}")


if __name__ == "__main__":
    main()
