"""Cameras side by side: our alignment (default: global init, coarse 3D stage, bundle adjustment) against
COLMAP's incremental and global mappers on the same synthetic pair artefacts (the same filter, kept pairs
and matches), all against the scene's ground truth.

Each (scene, method) runs in a fresh subprocess, so that its peak RSS is its own; every method gets one
CPU thread. Printed per row: ATE_rel (camera centres after a Sim(3) fit, relative to the scene's extent),
median / max relative rotation error, median focal error, registered images, wall and CPU seconds, peak RSS.

    PYTHONPATH=. python examples/benchmarks/cameras.py                      # the default scenes
    PYTHONPATH=. python examples/benchmarks/cameras.py --scenes ring48-open-mild street1000-mild
    PYTHONPATH=. python examples/benchmarks/cameras.py --scenes ring48-open-mild --seeds 0 1 2 3
    PYTHONPATH=. python examples/benchmarks/cameras.py --list
    PYTHONPATH=. python examples/benchmarks/cameras.py --scenes street128-mild --width 96 \
        --variants '{}' '{"ba_track_merge_px": 0}' '{"fine_solver": "adam"}'

``--variants`` compares fine stages instead: per scene, one setup and coarse stage, then the fine stage of each
variant (``AlignConfig`` fields as JSON over the default) from that same coarse result, in this process.

``--seeds`` draws each scene with several noise seeds (``SyntheticConfig.seed``: the cameras' jitter, the point
maps' noise, the matches and their outliers) and prints the mean over the seeds per (scene, method) after the rows:
differences between methods of a few tenths of their error are within the spread of one seed.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

SCENES: dict[str, dict] = {
    "ring16-closed-clean": dict(n_images=16, span_deg=360.0, graph="swin-3", preset="clean"),
    "ring16-open-mild": dict(n_images=16, span_deg=337.5, graph="swin-3-noncyclic", preset="mild"),
    "ring48-open-mild": dict(n_images=48, span_deg=352.5, graph="swin-3-noncyclic", preset="mild"),
    "ring48-open-hard": dict(n_images=48, span_deg=352.5, graph="swin-3-noncyclic", preset="hard"),
    "ring48-open-outliers25": dict(n_images=48, span_deg=352.5, graph="swin-3-noncyclic", preset="mild",
                                   outlier_frac=0.25),
    "ring48-doppelgangers": dict(n_images=48, span_deg=352.5, graph="swin-3-noncyclic", preset="mild",
                                 doppelgangers=8),
    "ring128-open-mild": dict(n_images=128, span_deg=357.2, graph="swin-3-noncyclic", preset="mild"),
    "street128-mild": dict(n_images=128, trajectory="street", graph="retrieval-20-10", preset="mild"),
    "street128-5cm-mild": dict(n_images=128, trajectory="street", graph="retrieval-20-10", preset="mild",
                               street_step=0.05, span_deg=360.0, dtype="float16"),  # scale.py's street
    "ring1000-open-mild": dict(n_images=1000, span_deg=359.6, graph="swin-3-noncyclic", preset="mild"),
    "street1000-mild": dict(n_images=1000, trajectory="street", graph="retrieval-20-10", preset="mild"),
}
DEFAULT = ["ring16-closed-clean", "ring16-open-mild", "ring48-open-mild"]
METHODS = ("ours", "ours-coarse", "ours-adam", "colmap-incremental", "colmap-global")
"""'ours': global init, coarse stage, bundle adjustment; 'ours-adam': the earlier Adam fine stage instead."""


def _scene(name: str, width: int, seed: int):
    from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene
    return make_scene(SyntheticConfig(width=width, height=width * 3 // 4, seed=seed, **SCENES[name]))


def one(name: str, method: str, width: int, seed: int = 0) -> dict:
    """Run ``method`` on scene ``name`` in this process; the row as a dict."""
    import torch

    from mast3r_sfm_dpp.core.timing import peak_rss_mb
    from mast3r_sfm_dpp.sfm.align.component import align_scene
    from mast3r_sfm_dpp.sfm.align.config import AlignConfig
    from mast3r_sfm_dpp.sfm.filter import filter_graph

    torch.set_num_threads(1)
    scene = _scene(name, width, seed)
    graph = filter_graph(scene.artefacts, images=scene.names)
    wall, cpu = time.perf_counter(), time.process_time()
    if method.startswith("colmap"):
        from mast3r_sfm_dpp.integrations.colmap.backend import ColmapAligner, ColmapBackendConfig
        with tempfile.TemporaryDirectory() as out:
            aligner = ColmapAligner(out, ColmapBackendConfig(mapper=method.split("-")[1], num_threads=1))
            recon = aligner(scene.artefacts, graph, scene.images, AlignConfig())
    else:
        cfg = AlignConfig(level="coarse" if method == "ours-coarse" else "refine",
                          fine_solver="adam" if method == "ours-adam" else "ba")
        recon = align_scene(scene.artefacts, graph, scene.images, cfg, progress=False)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    comps = sorted(recon.components, key=lambda c: -len(c.images))
    row = {"scene": name, "seed": seed, "method": method, "images": len(scene.names), "components": len(comps),
           "registered": sum(len(c.images) for c in comps), "wall_s": wall, "cpu_s": cpu,
           "peak_rss_mb": peak_rss_mb()}
    if comps:
        m = scene.evaluate(comps[0])
        row.update(ate_rel=m["ate_rel"], rre_med=m["rre_med"], rre_max=m["rre_max"],
                   focal_med=m.get("focal_med", float("nan")), largest=len(comps[0].images))
    return row


def variants(name: str, width: int, overrides: list[dict], seed: int = 0) -> list[dict]:
    """The fine stage of each ``overrides`` (``AlignConfig`` fields) rerun from one coarse result of scene ``name``:
    a row per variant (and one for the coarse result), as :func:`one` without the process-level figures."""
    import copy
    from dataclasses import replace

    import torch

    from mast3r_sfm_dpp.sfm.align import component
    from mast3r_sfm_dpp.sfm.align.config import AlignConfig
    from mast3r_sfm_dpp.sfm.align.problem import prepare
    from mast3r_sfm_dpp.sfm.align.source import Subset
    from mast3r_sfm_dpp.sfm.filter import filter_graph

    torch.set_num_threads(1)
    scene = _scene(name, width, seed)
    graph = filter_graph(scene.artefacts, images=scene.names)
    prob = prepare(Subset(scene.artefacts, graph.component_edges(0)), scene.images, AlignConfig())
    component._coarse(prob, AlignConfig(), progress=False)
    coarse = copy.deepcopy(prob.model.state_dict())
    rows = []
    for label, override in [("coarse", None)] + [(json.dumps(v), v) for v in overrides]:
        prob.model.load_state_dict(coarse)
        cpu = time.process_time()
        level = "coarse" if override is None else "refine"
        comp = component.finish_level(prob, replace(AlignConfig(), **(override or {})), level, {}, progress=False)
        m = scene.evaluate(comp)
        rows.append({"scene": name, "seed": seed, "method": label, "ate_rel": m["ate_rel"], "rre_med": m["rre_med"],
                     "rre_max": m["rre_max"], "cpu_s": time.process_time() - cpu,
                     "observations": comp.stats.get("observations_final")})
    return rows


def _print_variants(rows: list[dict]) -> None:
    for r in rows:
        obs = "" if r["observations"] is None else f"  {r['observations']} observations"
        print(f"{r['scene']:24} {r['seed']:4} {r['method']:40} {100 * r['ate_rel']:.3f}%  RRE {r['rre_med']:.3f}/"
              f"{r['rre_max']:.3f} deg  {r['cpu_s']:.1f} s CPU{obs}", flush=True)


def _print(rows: list[dict]) -> None:
    head = (f"{'scene':24} {'seed':>4} {'method':19} {'ATE_rel':>8} {'RRE med/max deg':>16} {'focal':>8} {'reg':>9} "
            f"{'wall s':>7} {'cpu s':>7} {'RSS MB':>7}")
    print(head)
    for r in rows:
        if "error" in r:
            print(f"{r['scene']:24} {r['seed']:4} {r['method']:19} failed: {r['error']}")
            continue
        ate = f"{100 * r['ate_rel']:.3f}%" if "ate_rel" in r else "-"
        rre = f"{r.get('rre_med', np.nan):.3f}/{r.get('rre_max', np.nan):.3f}"
        reg = f"{r.get('largest', 0)}/{r['images']}"
        print(f"{r['scene']:24} {r['seed']:4} {r['method']:19} {ate:>8} {rre:>16} {r.get('focal_med', np.nan):8.1e} "
              f"{reg:>9} {r['wall_s']:7.1f} {r['cpu_s']:7.1f} {r['peak_rss_mb']:7.0f}", flush=True)


def seed_means(rows: list[dict]) -> list[dict]:
    """Per (scene, method), in first-seen order: the mean and the range of ATE_rel over its seeds, and the mean
    median rotation error (a failed run or one that registered nothing counts as a missing seed)."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scene"], r["method"]), []).append(r)
    out = []
    for (scene, method), rs in groups.items():
        ok = [r for r in rs if "ate_rel" in r]
        ate = np.array([r["ate_rel"] for r in ok]) if ok else np.full(1, np.nan)
        out.append({"scene": scene, "method": method, "seeds": len(ok), "of": len(rs), "ate_rel": float(ate.mean()),
                    "ate_min": float(ate.min()), "ate_max": float(ate.max()),
                    "rre_med": float(np.mean([r["rre_med"] for r in ok])) if ok else float("nan")})
    return out


def _print_means(rows: list[dict]) -> None:
    means = seed_means(rows)
    if all(m["of"] == 1 for m in means):
        return
    print(f"\nmean over seeds\n{'scene':24} {'method':40} {'seeds':>5} {'ATE_rel':>8} {'range':>17} {'RRE med':>8}")
    for m in means:
        print(f"{m['scene']:24} {m['method']:40} {m['seeds']:>2}/{m['of']:<2} {100 * m['ate_rel']:7.3f}% "
              f"{100 * m['ate_min']:7.3f}-{100 * m['ate_max']:.3f}% {m['rre_med']:8.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=DEFAULT, choices=sorted(SCENES))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], help="noise seeds of every scene (default: 0)")
    parser.add_argument("--width", type=int, default=256, help="image width (px; height 3/4 of it)")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per run before it is abandoned")
    parser.add_argument("--list", action="store_true", help="list the scenes and exit")
    parser.add_argument("--variants", nargs="+", metavar="JSON",
                        help="fine stages to compare from one coarse result (AlignConfig fields as JSON objects)")
    parser.add_argument("--one", nargs=3, metavar=("SCENE", "METHOD", "SEED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.list:
        for k, v in SCENES.items():
            print(k, v)
        return
    if args.one:
        print(json.dumps(one(args.one[0], args.one[1], args.width, int(args.one[2]))))
        return
    rows = []
    if args.variants:
        overrides = [json.loads(v) for v in args.variants]
        for name in args.scenes:
            for seed in args.seeds:
                rows += variants(name, args.width, overrides, seed)
                _print_variants(rows[-len(overrides) - 1:])
        _print_means(rows)
        return
    env = dict(os.environ, OMP_NUM_THREADS="1")
    for name in args.scenes:
        for seed in args.seeds:
            for method in args.methods:
                cmd = [sys.executable, __file__, "--one", name, method, str(seed), "--width", str(args.width)]
                try:
                    done = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, env=env)
                    last = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
                    rows.append(json.loads(last) if done.returncode == 0 else
                                {"scene": name, "seed": seed, "method": method,
                                 "error": done.stderr.strip().splitlines()[-1:]})
                except subprocess.TimeoutExpired:
                    rows.append({"scene": name, "seed": seed, "method": method,
                                 "error": f"timeout after {args.timeout:.0f} s"})
                _print(rows[-1:] if len(rows) > 1 else rows)
    print()
    _print(rows)
    _print_means(rows)


if __name__ == "__main__":
    main()
