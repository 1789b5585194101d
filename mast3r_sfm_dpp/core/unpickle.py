"""The one allow-list unpickler of the package: pickles of NumPy arrays and plain containers, nothing else.

A pickle is a program: ``pickle.load`` imports and calls whatever globals the stream names. Files that can
only exist as pickles (the published Doppelgangers pair lists, the ASMK codebook) are read with
:func:`load_allowed`, which resolves only the globals of :data:`NUMPY_ARRAY_GLOBALS` (what NumPy needs to
rebuild an array) from a fixed table, without importing anything; any other global is refused before it is
called, so nothing from the file runs.
"""
from __future__ import annotations

import pickle
from typing import IO, Any

import numpy as np

_MULTIARRAY = ("numpy.core.multiarray", "numpy._core.multiarray")  # NumPy 1.x and 2.x names of one module
NUMPY_ARRAY_GLOBALS: dict[tuple[str, str], Any] = {
    **{(mod, "_reconstruct"): np.ndarray.__reduce__(np.zeros(1))[0] for mod in _MULTIARRAY},
    **{(mod, "scalar"): np.int64(0).__reduce__()[0] for mod in _MULTIARRAY},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
}
"""``(module, name) -> object`` of every global a NumPy array pickle may name."""


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle that names a global outside the allow-list (nothing of it was called)."""

    def __init__(self, module: str, name: str):
        super().__init__(f"refused global {module}.{name} (nothing from the file was executed)")
        self.module, self.name = module, name


class _AllowListUnpickler(pickle.Unpickler):
    def __init__(self, file: IO[bytes], allowed: dict[tuple[str, str], Any]):
        super().__init__(file, encoding="latin1")  # latin1: arrays pickled by Python 2 NumPy
        self.allowed = allowed

    def find_class(self, module: str, name: str):
        try:
            return self.allowed[(module, name)]
        except KeyError:
            raise RefusedGlobal(module, name) from None


def load_allowed(file: IO[bytes], allowed: dict[tuple[str, str], Any] = NUMPY_ARRAY_GLOBALS) -> Any:
    """The object pickled in the open binary ``file``, built from builtins and the globals of ``allowed`` only
    (callers name the file in their errors).

    Raises:
        RefusedGlobal: the stream names another global (an ``UnpicklingError``).
        pickle.UnpicklingError, EOFError, ValueError: a damaged stream.
    """
    return _AllowListUnpickler(file, allowed).load()
