"""``train --data PAIRS... --weights mast3r|dgpp|PATH --out DIR``: train the Doppelgangers++ heads."""
from __future__ import annotations

import argparse

from mast3r_sfm_dpp.classifier.train import TrainConfig, train
from mast3r_sfm_dpp.cli.common import add_preprocess_options
from mast3r_sfm_dpp.cli.options import add_config_options, apply_options

HELP = "train the Doppelgangers++ classifier heads on a frozen MASt3R backbone (checkpoint in the official layout)"

TRAIN_OPTIONS = ["weights", "reinit_heads", "epochs", "batch_size", "lr", "loss", "focal_gamma", "seed",
                 "random_crop", "color_jitter", "cache_dir", "cache_dtype", "device", "autocast", "num_workers",
                 "resume"]
"""The :class:`TrainConfig` fields given as options (the pair files, image folders and run folder are the
command's own arguments; ``--size`` and ``--frontend`` are those of every command)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", required=True, metavar="PAIRS",
                   help="training pair files (Doppelgangers/VisymScenes .npy or CSV image1,image2,label), pooled")
    p.add_argument("--image-root", action="append", default=[], metavar="DIR",
                   help="folder the image names are relative to: once for all pair files or once per file "
                        "(default: each pair file's folder)")
    p.add_argument("--out", required=True, metavar="DIR", help="run folder (config, checkpoint-last.pth, loss log)")
    add_config_options(p, TrainConfig, TRAIN_OPTIONS)
    add_preprocess_options(p)


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The configuration the options ask for."""
    base = TrainConfig(data=args.data, out_dir=args.out, image_roots=args.image_root, frontend=args.frontend,
                       size=args.size)
    return apply_options(base, args, TRAIN_OPTIONS, only_given=False)


def run(args: argparse.Namespace) -> int:
    checkpoint = train(train_config(args), progress=not args.quiet)
    print(f"checkpoint: {checkpoint}")
    return 0
