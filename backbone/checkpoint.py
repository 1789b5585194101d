"""Safe reading, strict loading and writing of MASt3R / Doppelgangers++ checkpoints.

Official files (README §2 of the reference set) are a ``torch.save`` of a dict with ``model``
(the state dict), ``args`` (a pickled :class:`argparse.Namespace` whose ``.model`` is the
constructor string) and training state (``optimizer``, ``epoch``, ...). They are read with
``torch.load(weights_only=True)`` and a minimal allow-list (:data:`SAFE_GLOBALS`); the
constructor string is parsed with the literal-only parser of :mod:`backbone.config`, never
evaluated, and no other field of ``args`` is read.

Loading is strict: the file's tensors must be exactly the model's state dict, up to the
tolerated differences listed in :func:`load_model`. Anything else is reported by name.
"""
from __future__ import annotations

import argparse
import logging
import os
import re
import zipfile
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from backbone.config import ConfigError, ModelConfig
from backbone.errors import UserError
from backbone.files import atomic_write_bytes
from backbone.model import MASt3R

try:  # NumPy >= 2
    from numpy._core.multiarray import scalar as _numpy_scalar
except ImportError:  # NumPy 1.x
    from numpy.core.multiarray import scalar as _numpy_scalar

log = logging.getLogger(__name__)

SAFE_GLOBALS: list = [
    argparse.Namespace,
    # NumPy scalars (e.g. a ``best_so_far`` that is an ``np.float64``) pickle as
    # ``scalar(dtype(code), raw_bytes)`` plus the dtype's state (byte order): these only rebuild
    # a number from a type code and bytes and call nothing else. Only the numeric dtype classes
    # are allowed. Files written under NumPy 1.x name the helper ``numpy.core.multiarray``.
    np.dtype,
    *(type(np.dtype(code)) for code in "?bBhHiIlLqQefdgFDG"),
    (_numpy_scalar, "numpy._core.multiarray.scalar"),
    (_numpy_scalar, "numpy.core.multiarray.scalar"),
]
"""Everything :func:`read_checkpoint` lets the unpickler build besides tensors and builtins."""

DG_GROUPS = ("head3", "head4")
"""Top-level state-dict prefixes of the Doppelgangers++ classifier heads."""

_MAX_LISTED = 8


class CheckpointError(UserError):
    """A checkpoint that cannot be read or does not fit the model it describes."""


@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint file contained besides its tensors."""

    source: str
    """File path, or ``'<memory>'`` for an in-memory state dict."""
    layout: str
    """``'official'`` (``model`` + ``args``), ``'model-only'`` (``model`` without ``args``) or ``'state-dict'``."""
    constructor: str | None
    """``args.model`` verbatim (never evaluated), ``None`` when absent."""
    keys: tuple[str, ...]
    """Top-level keys of the file (empty for a bare state dict)."""


# ---------------------------------------------------------------------- reading
def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], ModelConfig | None, CheckpointInfo]:
    """Read a checkpoint without executing anything from it.

    Returns ``(state_dict, config, info)``; ``config`` is parsed from ``args.model`` and is
    ``None`` when the file carries no constructor string (bare state dict, ``model`` without
    ``args``): the caller must then supply one. Tensors may be views into shared storages (or
    memory-mapped): copy or clone before converting them.
    """
    state, constructor, info = _unpack(_safe_load(Path(path)), str(path))
    return state, (_parse_config(constructor, info.source) if constructor is not None else None), info


def _safe_load(path: Path) -> Any:
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    is_zip = _check_format(path)
    try:
        with torch.serialization.safe_globals(SAFE_GLOBALS):
            # Memory-map zip checkpoints so that multi-GB files are not read into memory twice.
            return torch.load(path, map_location="cpu", weights_only=True, mmap=is_zip)
    except Exception as exc:  # torch raises many types for damaged files
        raise _load_error(path, exc) from None


def _check_format(path: Path) -> bool:
    """``True`` for a zip checkpoint, ``False`` for the legacy pickle format; raises otherwise."""
    with open(path, "rb") as f:
        head = f.read(4)
    if head == b"PK\x03\x04":
        if not zipfile.is_zipfile(path):
            raise CheckpointError(f"{path}: truncated or damaged checkpoint (its zip directory is missing; "
                                  f"an interrupted download or copy?)")
        return True
    if head[:1] != b"\x80":  # torch's legacy format starts with a binary pickle
        raise CheckpointError(f"{path}: not a PyTorch checkpoint ({'empty file' if not head else 'unknown format'})")
    return False


def _load_error(path: Path, exc: Exception) -> CheckpointError:
    """What went wrong, in our words: torch's own text advises ``weights_only=False``, which we never do."""
    text = str(exc)
    refused = re.search(r"unsupported global(?::? GLOBAL)? ([\w.]+)", text, re.IGNORECASE)
    if refused:
        return CheckpointError(
            f"{path}: refused: the file contains code or objects (the global {refused.group(1)!r}) that are not "
            f"on the allow-list of safe types, and loading it would run them; nothing from the file was executed. "
            f"Only trusted files can contain such objects: re-save the weights as a plain state dict (or the "
            f"official layout) to load them here."
        )
    detail = re.search(r"WeightsUnpickler error:\s*([^\n]+)", text)
    if detail or "Weights only load failed" in text:
        why = detail.group(1) if detail else "it needs objects outside the safe subset"
        return CheckpointError(f"{path}: refused: the file needs unpickling steps outside the safe subset "
                               f"({why}); nothing from the file was executed")
    return CheckpointError(f"{path}: not a readable PyTorch checkpoint (truncated or damaged?): "
                           f"{type(exc).__name__}: {(text.splitlines() or [''])[0]}")


def _unpack(obj: Any, source: str) -> tuple[dict[str, torch.Tensor], str | None, CheckpointInfo]:
    """Split a loaded object into (state dict, constructor string or None, info)."""
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{source}: expected a dict (state dict or checkpoint), got {type(obj).__name__}")
    if "model" in obj and not isinstance(obj["model"], torch.Tensor):
        state, keys = obj["model"], tuple(map(str, obj))
        constructor = None
        if "args" in obj:
            model_arg = getattr(obj["args"], "model", None) if isinstance(obj["args"], argparse.Namespace) else None
            if isinstance(model_arg, str):
                constructor = model_arg
            else:
                log.warning("%s: 'args' holds no constructor string in args.model; a config must be given", source)
        layout = "official" if constructor is not None else "model-only"
    else:
        state, keys, constructor, layout = obj, (), None, "state-dict"
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{source}: 'model' is a {type(state).__name__}, expected a state dict")
    bad = [str(k) for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{source}: state dict has non-tensor entries: {_listing(bad)}")
    return dict(state), constructor, CheckpointInfo(source=source, layout=layout, constructor=constructor, keys=keys)


def _parse_config(constructor: str, source: str) -> ModelConfig:
    try:
        return ModelConfig.from_constructor_string(constructor)
    except (ConfigError, TypeError) as exc:  # TypeError: a literal of the wrong type (e.g. dec_depth='x')
        raise CheckpointError(f"{source}: unusable model constructor in args.model: {exc}") from None


# ---------------------------------------------------------------------- loading into a model
def load_model(
    path_or_state: str | os.PathLike | Mapping[str, torch.Tensor],
    config: ModelConfig | None = None,
    device: str | torch.device = "cpu",
    require_dg_heads: bool | None = None,
) -> MASt3R:
    """Build a :class:`backbone.model.MASt3R` from a checkpoint, strictly, in evaluation mode (``model.eval()``).

    ``path_or_state`` is a checkpoint file or an in-memory state dict / checkpoint dict.
    ``config`` overrides the file's constructor string and is required when the file has none.
    ``require_dg_heads``: ``True`` fails on a checkpoint without ``head3``/``head4`` (a plain
    MASt3R checkpoint cannot score pairs); ``False`` builds plain MASt3R (classifier tensors in
    the file are skipped); ``None`` follows the file.

    Tolerated differences to the model's state dict: an alias name (the 8 ``layer_rn`` entries)
    given under only one of its names, and a file without any ``dec_blocks2`` key (CroCo
    pre-training), whose ``dec_blocks`` are used for both decoders. Missing tensors (reported per
    group), unexpected tensors and shape mismatches raise :class:`CheckpointError`.
    """
    if isinstance(path_or_state, Mapping):
        state, constructor, info = _unpack(path_or_state, "<memory>")
    else:
        state, constructor, info = _unpack(_safe_load(Path(path_or_state)), str(path_or_state))
    source = info.source
    if config is None:
        if constructor is None:
            raise CheckpointError(f"{source}: no model constructor string (args.model) to build the model "
                                  f"from; pass a config")
        config = _parse_config(constructor, source)
    state = _with_dec_blocks2(state, source)
    config = _choose_dg_heads(state, config, require_dg_heads, source)
    if not config.add_dg_pred_head:
        state = {k: v for k, v in state.items() if k.split(".", 1)[0] not in DG_GROUPS}

    with torch.device("meta"):
        skeleton = MASt3R(config)
    state = _check_state(state, skeleton.state_dict(keep_vars=True), source)
    model = _materialise(skeleton, config, torch.device(device))
    model.load_state_dict(state, strict=True)
    log.info("loaded %s (%d tensors, %s layout, DG heads: %s)", source, len(state), info.layout,
             config.add_dg_pred_head)
    return model.eval()


def _with_dec_blocks2(state: dict[str, torch.Tensor], source: str) -> dict[str, torch.Tensor]:
    if any(k.startswith("dec_blocks2") for k in state) or not any(k.startswith("dec_blocks.") for k in state):
        return state
    log.info("%s: no dec_blocks2 tensors (CroCo pre-training file): using dec_blocks for both decoders", source)
    extra = {"dec_blocks2." + k[len("dec_blocks."):]: v for k, v in state.items() if k.startswith("dec_blocks.")}
    return {**state, **extra}


def _choose_dg_heads(state: Mapping[str, torch.Tensor], config: ModelConfig, require: bool | None,
                     source: str) -> ModelConfig:
    has_heads = any(k.split(".", 1)[0] in DG_GROUPS for k in state)
    if require and not has_heads:
        raise CheckpointError(
            f"{source}: this checkpoint has no Doppelgangers++ heads (head3/head4): it is a plain MASt3R "
            f"checkpoint without the classifier heads, so it cannot score pairs. Use Doppelgangers++ weights "
            f"(e.g. 'dgpp') or train the heads first."
        )
    want = has_heads if require is None else require
    if config.add_dg_pred_head and not has_heads:
        log.warning("%s: this checkpoint has no Doppelgangers++ heads (head3/head4); building plain MASt3R "
                    "without classifier heads", source)
    elif has_heads and not want:
        log.info("%s: skipping the classifier heads (head3/head4) of this checkpoint", source)
    try:
        return config.with_(add_dg_pred_head=want)
    except ConfigError as exc:
        raise CheckpointError(f"{source}: {exc}") from None


def _check_state(state: dict[str, torch.Tensor], expected: Mapping[str, torch.Tensor],
                 source: str) -> dict[str, torch.Tensor]:
    """Complete alias names and compare ``state`` with the model's ``expected`` entries."""
    state = dict(state)
    aliases: dict[int, list[str]] = {}
    for key, param in expected.items():
        aliases.setdefault(id(param), []).append(key)
    for names in aliases.values():
        present = [n for n in names if n in state]
        if not present or len(names) == 1:
            continue
        first = state[present[0]]
        for other in present[1:]:
            if not torch.equal(state[other], first):
                raise CheckpointError(f"{source}: {present[0]} and {other} must be the same tensor but differ")
        for name in names:
            state.setdefault(name, first)

    problems = []
    missing = [k for k in expected if k not in state]
    if missing:
        problems += _missing_by_group(missing, expected)
    unexpected = [k for k in state if k not in expected]
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected tensors: "
                        + _listing([f"{k} {tuple(state[k].shape)}" for k in unexpected]))
    misshaped = [k for k in state if k in expected and state[k].shape != expected[k].shape]
    if misshaped:
        problems.append(f"{len(misshaped)} tensors of the wrong shape: " + _listing(
            [f"{k} {tuple(state[k].shape)} (model: {tuple(expected[k].shape)})" for k in misshaped]))
    if problems:
        raise CheckpointError(f"{source}: does not fit the model it describes:\n  " + "\n  ".join(problems))
    return state


def _missing_by_group(missing: list[str], expected: Mapping[str, torch.Tensor]) -> list[str]:
    totals = Counter(k.split(".", 1)[0] for k in expected)
    counts = Counter(k.split(".", 1)[0] for k in missing)
    lines = []
    heads = [g for g in DG_GROUPS if counts.get(g) == totals.get(g)]
    if heads:
        lines.append(f"this checkpoint has no Doppelgangers++ heads ({'/'.join(heads)})")
    for group, n in counts.items():
        if group in heads:
            continue
        names = [k for k in missing if k.split(".", 1)[0] == group]
        lines.append(f"missing {n} of {totals[group]} tensors of {group}: {_listing(names)}")
    return lines


def _listing(items: list[str]) -> str:
    shown = ", ".join(items[:_MAX_LISTED])
    return shown + (f", ... (+{len(items) - _MAX_LISTED} more)" if len(items) > _MAX_LISTED else "")


def _materialise(skeleton: MASt3R, config: ModelConfig, device: torch.device) -> MASt3R:
    """Real-device model with uninitialised weights (the strict load overwrites all of them).

    Skips the random initialisation of the full-size model (seconds on a CPU). Falls back to a
    normal construction if the model holds tensors a state dict does not restore.
    """
    restored = set(skeleton.state_dict())
    names = [n for n, _ in skeleton.named_parameters(remove_duplicate=False)]
    names += [n for n, _ in skeleton.named_buffers(remove_duplicate=False)]
    if set(names) <= restored:
        return skeleton.to_empty(device=device)
    return MASt3R(config).to(device)


# ---------------------------------------------------------------------- writing
def save_checkpoint(path: str | os.PathLike, model: MASt3R, extra_args: dict[str, Any] | None = None,
                    **others: Any) -> Path:
    """Write ``model`` in the official layout, atomically; returns the path.

    The file holds ``model`` (the state dict), ``args`` (an :class:`argparse.Namespace` with
    ``model = model.config.to_constructor_string()`` plus ``extra_args``) and every keyword in
    ``others`` (e.g. ``optimizer=opt.state_dict(), epoch=3``). Values must be tensors or plain
    Python data (numbers, strings, bools, None, lists/tuples/dicts of those) so that
    :func:`read_checkpoint` can read the file back without allow-listing anything new.
    """
    extra_args = dict(extra_args or {})
    if "model" in extra_args:
        raise ValueError("extra_args must not contain 'model': it is the model's constructor string")
    if "args" in others:
        raise ValueError("pass training options as extra_args, not as 'args'")
    for name, value in {**extra_args, **others}.items():
        _check_plain(value, name)
    args = argparse.Namespace(model=model.config.to_constructor_string(), **extra_args)
    checkpoint = {"model": model.state_dict(), "args": args, **others}
    path = Path(path)
    atomic_write_bytes(path, lambda f: torch.save(checkpoint, f))
    return path


def _check_plain(value: Any, where: str) -> None:
    if value is None or isinstance(value, (bool, int, float, str, bytes, torch.Tensor)):
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
    elif isinstance(value, dict):
        for key, item in value.items():
            _check_plain(key, f"{where} key {key!r}")
            _check_plain(item, f"{where}[{key!r}]")
    else:
        raise TypeError(f"{where}: {type(value).__name__} cannot be stored in a checkpoint that loads with "
                        f"weights_only=True; convert it to plain Python data")
