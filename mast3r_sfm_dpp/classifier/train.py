"""Training of the Doppelgangers++ classifier heads on a frozen MASt3R backbone.

Recipe (the paper's, as defaults): the backbone (encoder, decoders, 3D heads) is frozen and in
evaluation mode (``model.eval()``); only ``head3``/``head4`` are trained (in training mode, so their dropout is
active). Every pair is used in both orders (i->j and j->i), giving four predictions (head3 and head4
per order), each trained against the pair's label with cross-entropy (or the focal loss of the
authors' code, as an option). Adam, lr 1e-4, batch 8 pairs, 5 epochs, constant learning rate.

Outputs in ``out_dir``:

* ``train_config.json`` -- the resolved :class:`TrainConfig`;
* ``checkpoint-last.pth`` -- after every epoch, in the official layout (full state dict + ``args``
  with the constructor string and the training options, ``optimizer``, ``epoch`` = index of the last
  completed epoch, plus ``rng_state``), so both the authors' loader and
  :func:`backbone.checkpoint.load_model` read it;
* ``loss_log.csv`` (one row per step) and ``history.json`` (one entry per epoch).

Resume (``resume=True``) continues from ``checkpoint-last.pth``: heads, optimizer, epoch and the
global RNG state (dropout) are restored, and the per-epoch shuffles and augmentation draws depend
only on (seed, epoch), so a resumed run ends with the same weights as an uninterrupted one.

Feature cache (``cache_dir``): the frozen backbone's outputs that the heads read (encoder tokens
and the decoder tokens at the heads' hooks, both orders) are stored per pair, keyed by the content
hash of both images, a fingerprint of the backbone tensors and the preprocessing id, so later
epochs (and later runs) cost only the heads. Per pair it takes
``4 * (N1 + N2) * (E + 6 * D)`` bytes in float32 (N tokens per image, E = 1024, D the decoder width;
about 35 MB at 512x384 for the released model, half with ``cache_dtype='float16'``). It cannot be
combined with augmentations (the features would change every epoch).
"""
from __future__ import annotations

import csv
import io
import logging
import math
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from backbone.checkpoint import SAFE_GLOBALS, load_model, save_checkpoint
from backbone.model import MASt3R
from backbone.weights import resolve_weights
from heads.doppelganger import DoppelgangerHead
from mast3r_sfm_dpp.classifier.datasets import (
    PairDataset,
    PairSample,
    load_pair_sets,
)
from mast3r_sfm_dpp.classifier.features import (
    FeatureCache,
    PairFeatures,
    backbone_fingerprint,
    compute_features,
    head_logits,
)
from mast3r_sfm_dpp.classifier.train_config import TrainConfig, current
from mast3r_sfm_dpp.core.device import resolve_device
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.jsonsafe import read_json, write_json
from mast3r_sfm_dpp.core.progress import progress_bar

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint-last.pth"
CONFIG_NAME = "train_config.json"
LOSS_LOG_NAME = "loss_log.csv"
HISTORY_NAME = "history.json"
RESUMABLE_CHANGES = {"epochs", "resume", "device", "num_workers", "cache_dir"}
"""Options that may differ between a run and its resumption."""


def pair_loss(logits: torch.Tensor, labels: torch.Tensor, loss: str = "ce", gamma: float = 2.0) -> torch.Tensor:
    """Mean loss of ``(B, K, 2)`` logits against ``(B,)`` labels (each of the K predictions counts once).

    ``'ce'``: cross-entropy. ``'focal'``: ``-(1 - p_t)^gamma log p_t`` with ``p_t`` the probability of
    the true class.
    """
    flat = logits.reshape(-1, 2)
    target = labels.to(flat.device).long().repeat_interleave(logits.shape[1])
    log_p = F.log_softmax(flat.float(), dim=-1).gather(1, target[:, None])[:, 0]
    if loss == "ce":
        return -log_p.mean()
    return (-(1 - log_p.exp()).pow(gamma) * log_p).mean()


class _TrainItems(torch.utils.data.Dataset):
    """Dataset items for training: cached features when available, else the preprocessed images."""

    def __init__(self, dataset: PairDataset, cache: FeatureCache | None):
        self.dataset, self.cache = dataset, cache

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> tuple[int, str | None, PairFeatures | PairSample]:
        """``(label, cache key or None, cached features or preprocessed pair)``."""
        pair = self.dataset.pairs[index]
        key = None
        if self.cache is not None:
            key = self.cache.key(pair)
            features = self.cache.load(key)
            if features is not None:
                return pair.label, key, features
        return pair.label, key, self.dataset[index]


def _collate(items: list) -> list:
    return items


# ---------------------------------------------------------------------- the run
def _autocast_dtype(config: TrainConfig, device: torch.device) -> torch.dtype | None:
    if config.autocast is None or device.type != "cuda":
        return None
    if config.autocast == "fp16":
        return torch.float16
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def _add_fresh_heads(model: MASt3R, seed: int) -> MASt3R:
    """Give ``model`` newly initialised ``head3``/``head4`` (seeded), e.g. on plain MASt3R weights."""
    c = model.config
    model.config = c.with_(add_dg_pred_head=True)
    device = next(model.parameters()).device
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model.head3 = DoppelgangerHead(c.dec_embed_dim, c.dec_depth, c.enc_embed_dim).to(device)
        model.head4 = DoppelgangerHead(c.dec_embed_dim, c.dec_depth, c.enc_embed_dim).to(device)
    return model


def _prepare_out_dir(config: TrainConfig) -> Path | None:
    """Create the run folder; return the checkpoint to resume from (or ``None``)."""
    out = Path(config.out_dir)
    ckpt, saved = out / CHECKPOINT_NAME, out / CONFIG_NAME
    if not config.resume:
        if ckpt.exists():
            raise UserError(f"{ckpt} exists: pass --resume to continue that run, or choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        return None
    if not ckpt.is_file():
        raise UserError(f"{ckpt}: nothing to resume from (no checkpoint in {out})")
    if saved.is_file():
        before = current(read_json(saved, "training configuration"))
        changed = sorted(k for k, v in config.to_dict().items()
                         if k not in RESUMABLE_CHANGES and k in before and before[k] != v)
        if changed:
            raise UserError(f"{saved}: cannot resume with different options: "
                            + ", ".join(f"{k} ({before[k]!r} -> {getattr(config, k)!r})" for k in changed))
    return ckpt


def _read_training_state(path: Path) -> dict:
    """The whole training checkpoint (state dict, args, optimizer, epoch, RNG), read safely."""
    try:
        with torch.serialization.safe_globals(SAFE_GLOBALS):
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise UserError(f"{path}: cannot read the training checkpoint ({type(exc).__name__}: {exc})") from None
    missing = [k for k in ("model", "args", "optimizer", "epoch", "rng_state") if k not in state]
    if missing:
        raise UserError(f"{path}: not a checkpoint of this trainer (missing {', '.join(missing)}); "
                        "start a new run with --weights instead of --resume")
    return state


def _build_model(config: TrainConfig, device: torch.device, resume_from: Path | None,
                 progress: bool) -> tuple[MASt3R, dict | None]:
    if resume_from is not None:
        state = _read_training_state(resume_from)
        return load_model(state, device=device, require_dg_heads=True), state
    model = load_model(resolve_weights(config.weights, progress=progress), device=device, require_dg_heads=False)
    if not model.has_dg_heads or config.reinit_heads:
        log.info("starting from freshly initialised classifier heads (seed %d)", config.seed)
        model = _add_fresh_heads(model, config.seed)
    return model, None


def _set_trainable(model: MASt3R) -> list[torch.nn.Parameter]:
    """Freeze everything but head3/head4; backbone in eval mode, heads in training mode."""
    model.eval().requires_grad_(False)
    params = []
    for head in (model.head3, model.head4):
        head.train().requires_grad_(True)
        params += list(head.parameters())
    return params


def train(config: TrainConfig, progress: bool = True) -> Path:
    """Run (or resume) a training run; returns the path of the last checkpoint (``progress``: a bar per epoch)."""
    resume_from = _prepare_out_dir(config)
    out = Path(config.out_dir)
    pair_sets = load_pair_sets(config.data, config.image_roots)
    pairs = [p for s in pair_sets for p in s.pairs]
    device = resolve_device(config.device)
    model, state = _build_model(config, device, resume_from, progress)
    params = _set_trainable(model)
    optimizer = torch.optim.Adam(params, lr=config.lr)
    start_epoch, history, log_rows = 0, [], []
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        start_epoch = int(state["epoch"]) + 1
        torch.set_rng_state(state["rng_state"])
        if device.type == "cuda" and state.get("cuda_rng_state") is not None:
            torch.cuda.set_rng_state(state["cuda_rng_state"])
        history = _read_history(out / HISTORY_NAME, start_epoch)
        log_rows = [r for r in _read_loss_log(out / LOSS_LOG_NAME) if int(r["epoch"]) < start_epoch]
        log.info("resuming %s after epoch %d", out, start_epoch)
    else:
        torch.manual_seed(config.seed)
    write_json(out / CONFIG_NAME, config.to_dict())

    cache = None
    if config.cache_dir:
        cache = FeatureCache(config.cache_dir, backbone_fingerprint(model), config.preprocess.id(), config.cache_dtype)
    dataset = PairDataset(pairs, config.preprocess, config.augment, seed=config.seed)
    items = _TrainItems(dataset, cache)
    autocast_dtype = _autocast_dtype(config, device)
    ckpt = out / CHECKPOINT_NAME
    if start_epoch >= config.epochs:
        log.info("%s already holds %d epochs; nothing to do", ckpt, start_epoch)
    for epoch in range(start_epoch, config.epochs):
        dataset.set_epoch(epoch)
        order = torch.randperm(len(items), generator=torch.Generator().manual_seed(config.seed * 100003 + epoch))
        loader = torch.utils.data.DataLoader(items, batch_size=config.batch_size, sampler=order.tolist(),
                                             num_workers=config.num_workers, collate_fn=_collate,
                                             generator=torch.Generator().manual_seed(config.seed))
        t0, losses, computed = time.perf_counter(), [], 0
        for step, batch in enumerate(progress_bar(loader, enabled=progress, desc=f"epoch {epoch + 1}/{config.epochs}",
                                                   unit="batch")):
            features, computed_now = _batch_features(model, batch, cache, device, autocast_dtype)
            computed += computed_now
            labels = torch.tensor([label for label, _, _ in batch])
            loss = pair_loss(head_logits(model, features), labels, config.loss, config.focal_gamma)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            value = float(loss.detach())
            losses.append(value)
            log_rows.append({"epoch": epoch, "step": step, "loss": f"{value:.6g}",
                             "seconds": f"{time.perf_counter() - t0:.3f}"})
            if not math.isfinite(value):
                raise UserError(f"training diverged at epoch {epoch + 1}, step {step + 1} (loss {value})")
        history.append({"epoch": epoch, "mean_loss": sum(losses) / len(losses), "steps": len(losses),
                        "seconds": time.perf_counter() - t0, "pairs_through_backbone": computed})
        log.info("epoch %d/%d: mean loss %.4f (%.1f s, %d pairs through the backbone)", epoch + 1, config.epochs,
                 history[-1]["mean_loss"], history[-1]["seconds"], computed)
        _save(ckpt, model, config, optimizer, epoch, device)
        _write_loss_log(out / LOSS_LOG_NAME, log_rows)
        write_json(out / HISTORY_NAME, history)
    return ckpt


def _batch_features(model: MASt3R, batch: list, cache: FeatureCache | None, device: torch.device,
                    autocast_dtype: torch.dtype | None) -> tuple[list[PairFeatures], int]:
    """Features of a batch of :class:`_TrainItems` items: cached ones moved to ``device``, the others
    computed (and cached). Returns the features and how many pairs went through the backbone."""
    features: list[PairFeatures | None] = [None] * len(batch)
    todo = [k for k, (_, _, item) in enumerate(batch) if isinstance(item, PairSample)]
    for k, (_, _, item) in enumerate(batch):
        if isinstance(item, PairFeatures):
            features[k] = item.to(device, torch.float32)
    if todo:
        computed = compute_features(model, [batch[k][2] for k in todo], device, autocast_dtype)
        for k, f in zip(todo, computed):
            if cache is not None:
                cache.save(batch[k][1], f)
                f = f.to(device, cache.dtype).to(device, torch.float32)  # train on what later epochs will read
            features[k] = f
    return features, len(todo)  # type: ignore[return-value]


def _save(path: Path, model: MASt3R, config: TrainConfig, optimizer: torch.optim.Optimizer, epoch: int,
          device: torch.device) -> None:
    others = {"optimizer": optimizer.state_dict(), "epoch": epoch, "rng_state": torch.get_rng_state()}
    if device.type == "cuda":
        others["cuda_rng_state"] = torch.cuda.get_rng_state()
    save_checkpoint(path, model, extra_args={f"train_{k}": v for k, v in config.to_dict().items()}, **others)


def _read_history(path: Path, before_epoch: int) -> list[dict]:
    """The epochs of ``history.json`` before ``before_epoch`` (none without the file); :class:`UserError` naming
    the file if it is not a history."""
    if not path.is_file():
        return []
    history = read_json(path, "training history")
    if not isinstance(history, list) or not all(isinstance(h, dict) and isinstance(h.get("epoch"), int)
                                                for h in history):
        raise UserError(f"{path}: not a training history (a list of epochs); delete it to resume without it")
    return [h for h in history if h["epoch"] < before_epoch]


def _write_loss_log(path: Path, rows: list[dict]) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=["epoch", "step", "loss", "seconds"])
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(path, lambda f: f.write(text.getvalue().encode()))


def _read_loss_log(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))

