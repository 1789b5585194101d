"""One command at a time per output folder: an advisory lock file ``OUT/.lock``.

Every command that writes an output folder (``run``, ``pairwise``, ``align``, ``colmap``, ``view``) holds
:func:`folder_lock` on it for its whole duration; a second one on the same folder stops at once with
:class:`FolderBusy`, naming the holder's process id, host and command (kept in the lock file).

The lock is a kernel lock (``fcntl.flock``) on ``OUT/.lock``: it is released when its process ends, however
it ends, so a lock file left by a killed process is *stale* and the next command takes it over (logging the
dead holder). The holder removes the file when it is done. The lock is re-entrant within one thread of one
process (``reconstruct`` holds it and calls ``run_pairwise``, which takes it again); another thread or a
forked child of the holder is refused like any other process.
"""
from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.jsonsafe import JsonFileError, read_json

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"
"""The lock file of an output folder."""


@dataclass(frozen=True)
class LockHolder:
    """Who holds (or last held) the lock of a folder: written into the lock file."""

    pid: int
    """Process id of the holder."""
    host: str
    """Host name of the holder."""
    command: str
    """What it runs (e.g. ``run``, ``align``)."""
    started: float
    """When it took the lock (seconds since the epoch)."""

    def describe(self) -> str:
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.started))
        return f"`{self.command}` (process {self.pid} on {self.host}, since {when})"


class FolderBusy(UserError):
    """Another command holds the lock of the output folder."""


_held = threading.local()
"""Folders this thread holds: resolved path -> (pid, depth); the pid guards against forked children."""


def _held_map() -> dict[str, tuple[int, int]]:
    if not hasattr(_held, "folders"):
        _held.folders = {}
    return _held.folders


def read_holder(path: str | os.PathLike) -> LockHolder | None:
    """The holder recorded in the lock file ``path``; None if it is missing, empty or unreadable."""
    try:
        data = read_json(path, "lock file")
        return LockHolder(int(data["pid"]), str(data["host"]), str(data["command"]), float(data["started"]))
    except (JsonFileError, ValueError, KeyError, TypeError):
        return None


def holds_lock(folder: str | os.PathLike) -> bool:
    """Whether this thread holds the lock of ``folder``."""
    entry = _held_map().get(str(Path(folder).resolve()))
    return entry is not None and entry[0] == os.getpid()


@contextmanager
def folder_lock(folder: str | os.PathLike, command: str) -> Iterator[Path]:
    """Hold the lock of the output folder ``folder`` (created if missing) for the ``with`` block.

    Raises:
        FolderBusy: another process (or thread) holds it; the message names its process id and command.
        UserError: the folder cannot be created or the lock file cannot be written there.
    """
    folder = Path(folder)
    key = str(folder.resolve())
    held = _held_map()
    if holds_lock(folder):
        pid, depth = held[key]
        held[key] = (pid, depth + 1)
        try:
            yield folder / LOCK_NAME
        finally:
            held[key] = (pid, held[key][1] - 1)
        return
    fd = _acquire(folder, command)
    held[key] = (os.getpid(), 1)
    try:
        yield folder / LOCK_NAME
    finally:
        del held[key]
        _release(folder / LOCK_NAME, fd)


def _acquire(folder: Path, command: str) -> int:
    path = folder / LOCK_NAME
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{folder}: cannot create the output folder ({exc.strerror or exc})") from None
    for _ in range(20):  # a holder that just released may have removed the file we opened: open again
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise UserError(f"{path}: cannot write the lock file of the output folder "
                            f"({exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise UserError(f"{path}: cannot lock the output folder ({exc.strerror or exc})") from None
            raise FolderBusy(_busy_message(folder, read_holder(path))) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # removed by its previous holder after we opened it: that inode is nobody's lock
            os.close(fd)
            continue
        previous = read_holder(path)
        if previous is not None and (previous.pid, previous.host) != (os.getpid(), socket.gethostname()):
            log.warning("%s: taking over the stale lock of %s, which is no longer running", folder,
                        previous.describe())
        me = LockHolder(os.getpid(), socket.gethostname(), command, time.time())
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(asdict(me)).encode(), 0)
        return fd
    raise FolderBusy(f"{folder}: the output folder's lock keeps changing hands; try again")


def _release(path: Path, fd: int) -> None:
    try:
        os.unlink(path)  # while still locked: a waiting opener sees another inode and opens again
    except FileNotFoundError:
        pass
    finally:
        os.close(fd)


def _busy_message(folder: Path, holder: LockHolder | None) -> str:
    who = holder.describe() if holder is not None else "another command"
    return (f"{folder}: output folder is busy: {who} is writing it; wait for it to finish or choose another "
            f"output folder")
