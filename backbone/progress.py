"""The progress bar of the whole project (:func:`progress_bar`), re-exported by :mod:`mast3r_sfm_dpp.core.progress`.

It lives here, at the bottom of the stack, because the network package shows bars too (encoding, decoding,
downloads). Every bar goes through it so that ``progress=False`` silences it everywhere.
"""
from __future__ import annotations

from collections.abc import Iterable

from tqdm.auto import tqdm


def progress_bar(iterable: Iterable | None = None, *, enabled: bool = True, **kwargs) -> tqdm:
    """A tqdm bar over ``iterable`` (or a manual one with ``total=``), silent when ``enabled`` is False.

    ``kwargs`` go to tqdm (``desc``, ``unit``, ``total``, ``leave``...). When enabled, tqdm's own rules apply,
    e.g. ``TQDM_DISABLE=1`` (set by the command line's ``--quiet``) silences it too.
    """
    if not enabled:
        kwargs["disable"] = True
    return tqdm(iterable, **kwargs)
