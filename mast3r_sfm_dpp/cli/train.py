"""``train --data PAIRS... --weights mast3r|dgpp|PATH --out DIR``: train the Doppelgangers++ heads."""
from __future__ import annotations

import argparse
from dataclasses import MISSING, fields

from mast3r_sfm_dpp.classifier.train import LOSSES, TrainConfig, train
from mast3r_sfm_dpp.cli.common import add_preprocess_options

HELP = "train the Doppelgangers++ classifier heads on a frozen MASt3R backbone (checkpoint in the official layout)"

_DEFAULTS = {f.name: f.default for f in fields(TrainConfig) if f.default is not MISSING}


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = _DEFAULTS
    p.add_argument("--data", nargs="+", required=True, metavar="PAIRS",
                   help="training pair files (Doppelgangers/VisymScenes .npy or CSV image1,image2,label), pooled")
    p.add_argument("--image-root", action="append", default=[], metavar="DIR",
                   help="folder the image names are relative to: once for all pair files or once per file "
                        "(default: each pair file's folder)")
    p.add_argument("--out", required=True, metavar="DIR", help="run folder (config, checkpoint-last.pth, loss log)")
    p.add_argument("--weights", default=d["weights"], metavar="NAME",
                   help="weights to start from: file or known name (dgpp, dgpp-dg, mast3r), downloaded into the "
                        f"cache on first use (default: {d['weights']})")
    p.add_argument("--reinit-heads", action="store_true", help="start from fresh heads even if the weights have some")
    p.add_argument("--epochs", metavar="N", type=int, default=d["epochs"],
                   help="epochs, the paper's (default: %(default)s)")
    p.add_argument("--batch-size", metavar="N", type=int, default=d["batch_size"],
                   help="pairs per step (default: %(default)s)")
    p.add_argument("--lr", metavar="VALUE", type=float, default=d["lr"],
                   help="Adam learning rate (default: %(default)s)")
    p.add_argument("--loss", choices=LOSSES, default=d["loss"],
                   help="ce: cross-entropy (paper, default); focal: focal loss (authors' code)")
    p.add_argument("--focal-gamma", metavar="VALUE", type=float, default=d["focal_gamma"],
                   help="focal loss gamma (default: %(default)s)")
    p.add_argument("--seed", metavar="N", type=int, default=d["seed"],
                   help="training seed (default: %(default)s)")
    add_preprocess_options(p)
    p.add_argument("--random-crop", action="store_true",
                   help="augmentation: random crop among the 512-wide training aspect ratios")
    p.add_argument("--color-jitter", action="store_true", help="augmentation: colour jitter")
    p.add_argument("--cache-dir", default=None, metavar="DIR",
                   help="cache the frozen backbone's features per pair here (later epochs cost only the heads; "
                        "not with augmentations)")
    p.add_argument("--cache-dtype", choices=("float32", "float16"), default=d["cache_dtype"],
                   help="precision of cached features (default: %(default)s)")
    p.add_argument("--device", default=None, metavar="DEVICE", help="cuda, mps or cpu (default: the best available)")
    p.add_argument("--autocast", choices=("bf16", "fp16"), default=d["autocast"],
                   help="on CUDA, autocast dtype of the frozen backbone; bf16 falls back to fp16 on a GPU without "
                        "bf16 (default: %(default)s)")
    p.add_argument("--no-autocast", dest="amp", action="store_false",
                   help="on CUDA, run the frozen backbone in float32")
    p.add_argument("--num-workers", metavar="N", type=int, default=d["num_workers"],
                   help="data loader workers (default: %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint-last.pth")


def run(args: argparse.Namespace) -> int:
    config = TrainConfig(
        data=args.data, out_dir=args.out, image_roots=args.image_root, weights=args.weights,
        reinit_heads=args.reinit_heads, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, loss=args.loss,
        focal_gamma=args.focal_gamma, seed=args.seed, frontend=args.frontend, size=args.size,
        random_crop=args.random_crop, color_jitter=args.color_jitter, cache_dir=args.cache_dir,
        cache_dtype=args.cache_dtype, device=args.device, amp=args.amp, autocast=args.autocast,
        num_workers=args.num_workers, resume=args.resume)
    checkpoint = train(config, progress=not args.quiet)
    print(f"checkpoint: {checkpoint}")
    return 0
