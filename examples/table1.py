"""The protocol of Table 1 of Doppelgangers++ (CVPR 2025): pair classification on the public test sets.

Every model is evaluated on every test set with the paper's test-time rule and the metrics of
:mod:`mast3r_sfm_dpp.classifier.metrics` (AP, ROC AUC, precision at recall 0.85, recall at precision 0.99;
positive = true match). Protocol fixed here:

* scores: the symmetrised 4-prediction vote (both pair orders x head3/head4), network in eval mode,
  float32 (``--autocast`` only on CUDA, and then the numbers are no longer the float32 ones);
* images: the ``loader`` front-end at 512 (long side 512, centre crop to multiples of 16);
* every pair of each test file, labels as published (1 = true match, 0 = doppelganger).

The datasets are not shipped (nor downloaded) by this package. With the public releases unpacked:

* Doppelgangers: ``pairs_metadata/test_pairs.npy`` with the test images folder as image root;
* VisymScenes: its test ``.npy`` with its image folder.

    python examples/table1.py --out table1 \\
        --test doppelgangers DATA/doppelgangers/pairs_metadata/test_pairs.npy DATA/doppelgangers/images/test_set \\
        --test visym DATA/visym/test_pairs.npy DATA/visym/images \\
        --model "DG++ (DG)" dgpp-dg --model "DG++ (DG+Visym)" dgpp

writes ``OUT/<model>/`` (report.json, scores.csv, PR/ROC curves per model) and ``OUT/table1.md``.
Not run in this repository (no datasets, no full-size weights offline): it is documentation that runs.
(after ``pip install -e .``, or with ``PYTHONPATH=.`` from the repository root).
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

from mast3r_sfm_dpp.classifier.evaluate import EvalConfig, evaluate
from mast3r_sfm_dpp.classifier.metrics import METRICS
from mast3r_sfm_dpp.core.jsonsafe import write_json

DEFAULT_MODELS = [("DG++ (DG)", "dgpp-dg"), ("DG++ (DG+Visym)", "dgpp")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--test", nargs=3, action="append", required=True, metavar=("NAME", "PAIRS", "IMAGES"),
                        help="a test set: its name, its pair file and its image folder (repeatable)")
    parser.add_argument("--model", nargs=2, action="append", metavar=("NAME", "WEIGHTS"),
                        help="a model: its name and weights (known name or path); default: both released DG++ models")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--device", default=None, help="cuda, mps or cpu (default: the best available)")
    parser.add_argument("--batch-size", type=int, default=4, help="pairs per decoder call (default 4)")
    parser.add_argument("--autocast", choices=("bf16", "fp16"), default=None, help="CUDA only; default float32")
    args = parser.parse_args()

    names = [name for name, _, _ in args.test]
    rows = []
    for model_name, weights in args.model or DEFAULT_MODELS:
        out = args.out / re.sub(r"[^\w.+-]+", "_", model_name)
        # one pair file per test set, named after the set so that the report's subsets carry its name
        config = EvalConfig(data=[pairs for _, pairs, _ in args.test], out_dir=str(out),
                            image_roots=[images for _, _, images in args.test], weights=weights, vote="four",
                            frontend="loader", size=512, batch_size=args.batch_size, device=args.device,
                            autocast=args.autocast)
        report = evaluate(config)
        subsets = list(report["subsets"].values())
        for test_name, summary in zip(names, subsets):
            rows.append((model_name, test_name, summary))

    header = "| model | test set | pairs | " + " | ".join(METRICS) + " |"
    lines = [header, "|" + "---|" * (3 + len(METRICS))]
    for model_name, test_name, s in rows:
        values = " | ".join("n/a" if s[m] is None else f"{s[m]:.4f}" for m in METRICS)
        lines.append(f"| {model_name} | {test_name} | {s['num_pairs']} | {values} |")
    table = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table1.md").write_text(table)
    write_json(args.out / "table1.json", [{"model": m, "test_set": t, **s} for m, t, s in rows])
    print(table)


if __name__ == "__main__":
    main()
