"""``mine-pairs --metadata meta.csv --pairs matched.txt --out pairs.npy``: label matched pairs from GPS/heading."""
from __future__ import annotations

import argparse
import ast
import inspect
from dataclasses import fields
from pathlib import Path

from mast3r_sfm_dpp.geo.mining import (
    NEGATIVE,
    POSITIVE,
    UNKNOWN,
    MiningConfig,
    mine_pairs_files,
)

HELP = "label matched pairs as doppelgangers / true matches from GPS, compass heading and intrinsics"


def _field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (its one source of documentation)."""
    docs, body = {}, ast.parse(inspect.getsource(cls)).body[0].body
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--metadata", type=Path, required=True, metavar="CSV",
                        help="per image: name,lat,lon[,alt],heading[,pitch] and focal_px,width,height or hfov_deg")
    parser.add_argument("--pairs", type=Path, required=True, metavar="PAIRS",
                        help="matched pairs, one 'name1 name2' per line (hloc/COLMAP pairs file)")
    parser.add_argument("--out", type=Path, required=True, metavar="NPY",
                        help="output .npy (Doppelgangers rows [image1, image2, label]); also writes NPY's .csv "
                             "and _details.csv")
    parser.add_argument("--keep-unknown", action="store_true", help="also write pairs no rule labels (label -1)")
    thresholds = parser.add_argument_group("rule thresholds")
    docs = _field_docs(MiningConfig)
    for f in fields(MiningConfig):
        thresholds.add_argument(f"--{f.name.replace('_', '-')}", type=float, default=f.default, metavar="VALUE",
                                help=f"{docs.get(f.name, '')} (default: %(default).4g)")


def run(args: argparse.Namespace) -> int:
    config = MiningConfig(**{f.name: getattr(args, f.name) for f in fields(MiningConfig)})
    mined = mine_pairs_files(args.metadata, args.pairs, args.out, config, keep_unknown=args.keep_unknown)
    counts = {label: sum(p.label == label for p in mined) for label in (POSITIVE, NEGATIVE, UNKNOWN)}
    print(f"{len(mined)} pairs: {counts[POSITIVE]} positive (true match), {counts[NEGATIVE]} negative "
          f"(doppelganger), {counts[UNKNOWN]} unknown{' (written)' if args.keep_unknown else ' (left out)'}")
    print(f"wrote {args.out}, {args.out.with_suffix('.csv')}, {args.out.with_name(args.out.stem + '_details.csv')}")
    return 0
