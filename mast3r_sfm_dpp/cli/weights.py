"""``weights list | path NAME | download NAME``: the released weights and the local cache."""
from __future__ import annotations

import argparse

from backbone.weights import (
    KNOWN_WEIGHTS,
    cached_path,
    default_cache_dir,
    resolve_weights,
)

HELP = "list the known weights, show where one is cached, or download it now"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--cache-dir", default=None,
                        help="cache folder (default: $MAST3R_SFM_DPP_CACHE, else $XDG_CACHE_HOME/mast3r_sfm_dpp, "
                             "else ~/.cache/mast3r_sfm_dpp)")
    actions = parser.add_subparsers(dest="weights_action", metavar="ACTION", required=True)
    actions.add_parser("list", parents=[common], help="known names, their URL and whether they are cached")
    for action, text in (("path", "print the cache path of NAME (exit 1 if not downloaded yet)"),
                         ("download", "download NAME into the cache (no-op if cached); print its path")):
        sub = actions.add_parser(action, parents=[common], help=text)
        sub.add_argument("name", choices=sorted(KNOWN_WEIGHTS), metavar="NAME", help=", ".join(KNOWN_WEIGHTS))


def run(args: argparse.Namespace) -> int:
    if args.weights_action == "list":
        print(f"cache: {args.cache_dir or default_cache_dir()}")
        for name, spec in KNOWN_WEIGHTS.items():
            path = cached_path(name, args.cache_dir)
            state = "cached" if path.is_file() else "not downloaded"
            print(f"{name:8s} {state:15s} {spec.effective_url()}\n{'':8s} {spec.description}")
        return 0
    if args.weights_action == "path":
        path = cached_path(args.name, args.cache_dir)
        print(path)
        return 0 if path.is_file() else 1
    print(resolve_weights(args.name, cache_dir=args.cache_dir))
    return 0
