"""Compute devices: what this machine offers and the one a config names (every command resolves here)."""
from __future__ import annotations

import torch

from backbone.inference import default_device
from mast3r_sfm_dpp.core.errors import UserError


def available_devices() -> list[str]:
    """The compute devices this machine offers, e.g. ``['cuda', 'cuda:0', 'cuda:1', 'cpu']``."""
    found = []
    if torch.cuda.is_available():
        found += ["cuda", *(f"cuda:{k}" for k in range(torch.cuda.device_count()))]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        found.append("mps")
    return found + ["cpu"]


def resolve_device(device: str | None) -> torch.device:
    """The device ``device`` names (``None``: the best available); every command resolves devices here.

    Raises:
        UserError: an unknown device name, or one this machine does not have (the available ones are listed).
    """
    if device is None:
        return default_device()
    available = available_devices()
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError):
        resolved = None
    if resolved is None or (str(resolved) not in available and resolved.type != "cpu"):
        raise UserError(f"device {device!r} is not available on this machine; available: {', '.join(available)}")
    return resolved
