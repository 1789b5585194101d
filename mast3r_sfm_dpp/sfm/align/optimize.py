"""Adam with a cosine schedule, the optimiser of both stages (method notes §4.7)."""
from __future__ import annotations

import contextlib
import logging
import math
from typing import Callable, Iterator

import torch
from tqdm.auto import tqdm

log = logging.getLogger(__name__)

BETAS = (0.9, 0.9)
"""Adam betas (official)."""


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` intra-op torch threads (unchanged if ``None``), then restore the setting."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def cosine_lr(base: float, it: int, niter: int) -> float:
    """``base (1 + cos(pi it / niter)) / 2``: from ``base`` down to 0."""
    return base * (1.0 + math.cos(math.pi * it / niter)) / 2.0


def minimize(params: list[torch.nn.Parameter], loss_fn: Callable[[int], torch.Tensor], lr: float, niter: int,
             after_backward: Callable[[], None] | None = None, desc: str = "align") -> list[float]:
    """Run ``niter`` Adam steps on ``loss_fn(iteration)``; returns the loss of every step.

    ``after_backward`` may edit gradients (e.g. freeze the gauge). A non-finite loss stops the loop
    with the parameters of the last finite step.
    """
    opt = torch.optim.Adam(params, lr=lr, betas=BETAS)
    losses: list[float] = []
    for it in tqdm(range(niter), desc=desc, leave=False, mininterval=1.0):
        for group in opt.param_groups:
            group["lr"] = cosine_lr(lr, it, niter)
        opt.zero_grad(set_to_none=False)
        loss = loss_fn(it)
        if not torch.isfinite(loss):
            log.warning("%s: non-finite loss at iteration %d, stopping", desc, it)
            break
        loss.backward()
        if after_backward is not None:
            after_backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses
