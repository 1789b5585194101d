"""Reconstruct a folder from Python, inspect the result, and score a few pairs.

    python examples/library_call.py examples/images out/ [--weights dgpp]
"""
from __future__ import annotations

import argparse
import logging

from mast3r_sfm_dpp import RunConfig, load_network, reconstruct, score_pairs
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.images import discover_images


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("images")
    parser.add_argument("out")
    parser.add_argument("--weights", default="dgpp", help="weights file or known name (downloaded on first use)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO)

    config = RunConfig(weights=args.weights, tau=0.8, align=AlignConfig(level="refine"))
    result = reconstruct(args.images, args.out, config)
    for k, comp in enumerate(result.reconstruction.components):
        print(f"component {k}: {len(comp.images)} images, {len(comp.sparse.xyz)} sparse points")
        for im in comp.images:
            print(f"  {im.name}: centre {im.center.round(3)}, focal {im.K[0, 0]:.1f} px")
    for name, why in result.reconstruction.unregistered.items():
        print(f"unregistered {name}: {why}")
    dropped = [e for e in result.graph.record.edges if not e.kept]
    print(f"{len(dropped)} of {len(result.graph.record.edges)} pairs dropped")

    # Scoring alone: any pair list, images by path.
    model, _ = load_network(args.weights)
    paths = [f.path for f in discover_images(args.images)[:3]]
    for s in score_pairs(paths, [(0, 1), (1, 2), (0, 2)], model):
        print(f"{s.image1} / {s.image2}: score {s.score:.3f} ({s.branch}) keep={s.keep}")


if __name__ == "__main__":
    main()
