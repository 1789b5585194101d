"""Adam with a cosine schedule, the optimiser of both stages (docs/method.md §4.7), with a progress bar."""
from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import torch

from mast3r_sfm_dpp.core.progress import progress_bar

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


@dataclass
class Result:
    """What :func:`minimize` did."""

    losses: list[float] = field(default_factory=list)
    """Loss of every step, at the parameters before the step."""
    best: float | None = None
    """Lowest loss seen (with ``keep_best``, the parameters are left at it)."""
    best_iter: int | None = None
    """Iteration of :attr:`best` (``niter``: the parameters after the last step)."""

    def __len__(self) -> int:
        return len(self.losses)


def minimize(params: list[torch.nn.Parameter], loss_fn: Callable[[int], torch.Tensor], lr: float | list[float],
             niter: int, after_backward: Callable[[], None] | None = None, desc: str = "align",
             keep_best: bool = False, progress: bool = True) -> Result:
    """Run ``niter`` Adam steps on ``loss_fn(iteration)``.

    ``lr``: one learning rate, or one per parameter tensor. ``after_backward`` may edit gradients (e.g.
    freeze the gauge). ``keep_best``: leave the parameters at the iterate of lowest loss (the objective
    must not change with the iteration then), including the one after the last step, so that the
    result is never worse than the start. A non-finite loss stops the loop with the parameters of the
    last finite step (or of the best one). The progress bar shows the current loss and the ETA.
    """
    lrs = list(lr) if isinstance(lr, (list, tuple)) else [lr] * len(params)
    opt = torch.optim.Adam([{"params": [p], "lr": r} for p, r in zip(params, lrs)], betas=BETAS)
    result = Result()
    best_state = None

    def remember(value: float, it: int) -> None:
        nonlocal best_state
        if keep_best and (result.best is None or value < result.best):
            result.best, result.best_iter = value, it
            best_state = [p.detach().clone() for p in params]

    bar = progress_bar(range(niter), enabled=progress, desc=desc, leave=False, mininterval=1.0)
    for it in bar:
        for group, base in zip(opt.param_groups, lrs):
            group["lr"] = cosine_lr(base, it, niter)
        opt.zero_grad(set_to_none=False)
        loss = loss_fn(it)
        if not torch.isfinite(loss):
            log.warning("%s: non-finite loss at iteration %d, stopping", desc, it)
            break
        loss.backward()
        value = float(loss.detach())
        remember(value, it)
        if after_backward is not None:
            after_backward()
        opt.step()
        result.losses.append(value)
        if it % 10 == 0:
            bar.set_postfix(loss=f"{value:.4g}", refresh=False)
    bar.close()
    if keep_best:
        with torch.no_grad():
            final = loss_fn(niter)
        if torch.isfinite(final):
            remember(float(final), niter)
        if best_state is not None:
            with torch.no_grad():
                for p, v in zip(params, best_state):
                    p.copy_(v)
    return result
