"""``evaluate --data PAIRS... --weights W --out DIR``: AP, ROC AUC, P@R0.85, R@P0.99 of the classifier."""
from __future__ import annotations

import argparse

from mast3r_sfm_dpp.classifier.evaluate import REPORT_NAME, EvalConfig, evaluate
from mast3r_sfm_dpp.classifier.metrics import METRICS
from mast3r_sfm_dpp.cli.common import (
    add_device_options,
    add_preprocess_options,
    add_vote_option,
    add_weights_option,
)
from mast3r_sfm_dpp.cli.options import add_config_options

HELP = "evaluate classifier weights on labelled pair sets (the paper's metrics, JSON report, PR/ROC curves)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", required=True, metavar="PAIRS",
                   help="pair files: Doppelgangers/VisymScenes .npy or CSV image1,image2,label "
                        "(1 = true match, 0 = doppelganger); each file is reported as one subset")
    p.add_argument("--image-root", action="append", default=[], metavar="DIR",
                   help="folder the image names are relative to: once for all pair files or once per file "
                        "(default: each pair file's folder)")
    p.add_argument("--out", required=True, metavar="DIR", help=f"output folder ({REPORT_NAME}, scores, curves)")
    add_weights_option(p)
    add_vote_option(p)
    add_device_options(p)
    add_preprocess_options(p)
    add_config_options(p, EvalConfig, ["chunk_pairs"])


def run(args: argparse.Namespace) -> int:
    config = EvalConfig(data=args.data, out_dir=args.out, image_roots=args.image_root, weights=args.weights,
                        vote=args.vote, frontend=args.frontend, size=args.size, batch_size=args.batch_size,
                        device=args.device, autocast=args.autocast, chunk_pairs=args.chunk_pairs)
    report = evaluate(config, progress=not args.quiet)
    for name, summary in report["subsets"].items():
        values = ", ".join(f"{k} {'n/a' if summary[k] is None else f'{summary[k]:.4f}'}" for k in METRICS)
        print(f"{name}: {summary['num_pairs']} pairs ({summary['num_pos']} true, {summary['num_neg']} "
              f"doppelganger): {values}")
    print(f"report: {args.out}/{REPORT_NAME}")
    return 0
