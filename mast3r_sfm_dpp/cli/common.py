"""Options shared by several sub-commands (one definition each, so help texts agree)."""
from __future__ import annotations

import argparse

from backbone.preprocess import PreprocessConfig
from heads.vote import DEFAULT_TAU
from mast3r_sfm_dpp.network import DEFAULT_WEIGHTS


def add_weights_option(p: argparse.ArgumentParser, default: str = DEFAULT_WEIGHTS) -> None:
    p.add_argument("--weights", default=default,
                   help="weights file or known name (dgpp, dgpp-dg, mast3r); known names are downloaded into the "
                        f"cache on first use (default: {default})")


def add_tau_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tau", type=float, default=DEFAULT_TAU,
                   help=f"keep a pair iff its doppelganger score >= tau; higher tau = stricter (default {DEFAULT_TAU})")


def add_device_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default=None, help="cuda, mps or cpu (default: the best available)")
    p.add_argument("--batch-size", type=int, default=4, help="pairs per decoder call (default 4)")
    p.add_argument("--autocast", choices=("bf16", "fp16"), default=None,
                   help="reduced-precision encoder/decoder (for CUDA; bf16 also on CPU); the heads stay float32")


def add_fast_cpu_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fast-cpu", action="store_true",
                   help="opt-in int8 CPU mode (encoder, decoders, classifier feed-forward); used only if the first "
                        "pairs score within 0.01 of float32 and on the same side of tau, else float32 with a warning")


def add_vote_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vote", choices=("four", "two"), default="four",
                   help="four: both pair orders x both heads (paper, default); two: one order (official MASt3R-SfM)")


def add_preprocess_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--size", type=int, default=512, help="network image size (long side; default 512)")
    p.add_argument("--frontend", choices=("loader", "sfm"), default="loader",
                   help="image front-end: loader (EXIF-aware, default) or sfm (the Doppelgangers++ MASt3R-SfM one)")


def preprocess_from_args(args: argparse.Namespace) -> PreprocessConfig:
    return PreprocessConfig(frontend=args.frontend, size=args.size)


def add_graph_options(p: argparse.ArgumentParser) -> None:
    which = p.add_mutually_exclusive_group()
    which.add_argument("--graph", default=None,
                       help="scene graph: complete, swin-N[-noncyclic], logwin-N[-noncyclic], oneref-K, "
                            "retrieval-Na-k (default: complete up to 30 images, retrieval-20-10 beyond)")
    which.add_argument("--pairs", default=None, help="explicit pair list ('name1 name2' per line) instead of --graph")


def add_bad_image_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--on-bad-image", choices=("skip", "fail"), default="skip",
                   help="unreadable/corrupt images: skip them (listed in the report; default) or stop")
