"""Replace-on-success outputs: a command builds its results in ``OUT/.staging`` and swaps them in at the end.

So an output folder always holds one complete result: the previous one until the new command succeeds,
then the new one, and never a mix. :func:`staged_output` holds the folder's lock
(:func:`mast3r_sfm_dpp.core.lock.folder_lock`) for the whole command; on success :meth:`StagedOutput.commit`
replaces every result name of the folder by the staged one, or removes it when the new command did not
produce it (an ``unfiltered/`` of an earlier option set, a COLMAP model of another command): one command's
folder is that command's. A name the command reuses unchanged is marked with :meth:`StagedOutput.keep`.
Anything that is not a result name (content-keyed caches such as ``artefacts/``, the user's own files) is
never touched. Any error leaves the previous results byte-identical; a :class:`~mast3r_sfm_dpp.core.errors.NothingToDo`
is a finished result (the record of why nothing was kept) and is committed, except a
:class:`~mast3r_sfm_dpp.core.errors.NothingFound` (raised before any record was written: COLMAP found no
verified pair).
"""
from __future__ import annotations

import logging
import os
import shutil
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path

from mast3r_sfm_dpp.core.errors import NothingFound, NothingToDo
from mast3r_sfm_dpp.core.lock import folder_lock

log = logging.getLogger(__name__)

STAGING = ".staging"
"""Where the new results are built."""
REPLACED = ".replaced"
"""Where the previous results go during the swap (removed right after)."""


class StagedOutput:
    """The new results of one command in ``folder``, built in ``folder/.staging`` (:attr:`root`)."""

    def __init__(self, folder: str | os.PathLike, results: Sequence[str], manifest: str | None = None):
        self.folder = Path(folder)
        """The output folder."""
        self.results = list(results)
        """Top-level names of the folder that are results (replaced or removed by :meth:`commit`)."""
        self.manifest = manifest
        """The result name that describes the others: taken out first and put in last by the swap."""
        self.root = self.folder / STAGING
        """Staging folder: write the new results here."""
        self._kept: set[str] = set()

    def path(self, name: str) -> Path:
        """Where the new result ``name`` is written."""
        return self.root / name

    def keep(self, name: str) -> None:
        """The existing ``folder/name`` is part of the new result, unchanged (not replaced nor removed)."""
        self._kept.add(name)

    def begin(self) -> None:
        """Remove what an interrupted command left (the caller holds the lock) and create :attr:`root`."""
        if (self.folder / REPLACED).exists():
            log.warning("%s: an earlier command was interrupted while replacing its results; removing what it "
                        "left in %s", self.folder, REPLACED)
        for name in (STAGING, REPLACED):
            _remove(self.folder / name)
        self.root.mkdir(parents=True)

    def commit(self) -> list[str]:
        """Swap the staged results in; every other result name of the folder goes. Returns the names removed."""
        staged = sorted(p.name for p in self.root.iterdir())
        names = [n for n in dict.fromkeys([*self.results, *staged]) if n not in self._kept]
        if self.manifest in names:  # the description goes first and comes back last
            names.remove(self.manifest)
            names = [self.manifest, *names, self.manifest]
        replaced = self.folder / REPLACED
        replaced.mkdir(exist_ok=True)
        removed = []
        for k, name in enumerate(names):
            old, new = self.folder / name, self.root / name
            last = name == self.manifest and k == len(names) - 1
            if (old.exists() or old.is_symlink()) and not (replaced / name).exists():
                os.replace(old, replaced / name)
                if not new.exists():
                    removed.append(name)
            if new.exists() and (name != self.manifest or last):
                os.replace(new, old)
        _remove(replaced)
        _remove(self.root)
        if removed:
            log.info("%s: removed the previous results the new ones replace (%s)", self.folder, ", ".join(removed))
        return removed

    def discard(self) -> None:
        """Drop the staged results; the folder keeps its previous ones."""
        _remove(self.root)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


_active = threading.local()


def _active_map() -> dict[str, tuple[int, StagedOutput]]:
    if not hasattr(_active, "outputs"):
        _active.outputs = {}
    return _active.outputs


@contextmanager
def staged_output(folder: str | os.PathLike, command: str, results: Sequence[str], manifest: str | None = None,
                  lock: bool = True) -> Iterator[StagedOutput]:
    """Lock ``folder`` and stage its new results (module docstring); commit on success or on a
    :class:`NothingToDo` other than :class:`NothingFound`.

    Re-entrant: a nested call for the same folder in the same thread shares the outer staging, and only the
    outermost call commits. ``lock=False``: the caller coordinates writers some other way (not used by the
    commands).
    """
    key = str(Path(folder).resolve())
    active = _active_map()
    entry = active.get(key)
    if entry is not None and entry[0] == os.getpid():
        yield entry[1]
        return
    with folder_lock(folder, command) if lock else nullcontext():
        stage = StagedOutput(folder, results, manifest)
        stage.begin()
        active[key] = (os.getpid(), stage)
        try:
            yield stage
        except NothingFound:
            stage.discard()
            raise
        except NothingToDo:
            stage.commit()
            raise
        except BaseException:
            stage.discard()
            raise
        else:
            stage.commit()
        finally:
            active.pop(key, None)
