"""One command per output folder: the lock refuses a second holder at once (naming it), is released however
its holder ends, and a stale lock file of a killed process is taken over; checked with real processes."""
from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.lock import LOCK_NAME, FolderBusy, folder_lock, holds_lock, read_holder

REPO = Path(__file__).resolve().parents[3]
HOLDER = """
import sys, time
from mast3r_sfm_dpp.core.lock import folder_lock
with folder_lock(sys.argv[1], "run"):
    print("locked", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def hold(folder: Path, seconds: float = 30.0) -> subprocess.Popen:
    """Another process holding the lock of ``folder`` (returns once it has it)."""
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder), str(seconds)], stdout=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONPATH=str(REPO)), cwd=REPO)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_process_is_refused_at_once_naming_the_holder(tmp_path):
    proc = hold(tmp_path / "out")
    try:
        t0 = time.perf_counter()
        with pytest.raises(FolderBusy) as err, folder_lock(tmp_path / "out", "align"):
            pass
        assert time.perf_counter() - t0 < 0.5
        assert f"process {proc.pid}" in str(err.value) and "`run`" in str(err.value)
        assert isinstance(err.value, UserError) and str(tmp_path / "out") in str(err.value)
        assert read_holder(tmp_path / "out" / LOCK_NAME).pid == proc.pid
    finally:
        proc.kill()
        proc.wait()


def test_released_on_exit_and_the_file_removed(tmp_path):
    proc = hold(tmp_path / "out", seconds=0.0)
    assert proc.wait(timeout=30) == 0
    assert not (tmp_path / "out" / LOCK_NAME).exists()  # a normal exit leaves nothing
    with folder_lock(tmp_path / "out", "align") as path:
        assert read_holder(path).pid == os.getpid() and read_holder(path).command == "align"
    assert not path.exists()


def test_stale_lock_of_a_killed_process_is_taken_over_with_a_note(tmp_path, caplog):
    proc = hold(tmp_path / "out")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert read_holder(tmp_path / "out" / LOCK_NAME).pid == proc.pid  # the dead holder's file is still there
    with caplog.at_level(logging.WARNING, logger="mast3r_sfm_dpp.core.lock"), folder_lock(tmp_path / "out", "run"):
        assert read_holder(tmp_path / "out" / LOCK_NAME).pid == os.getpid()
    assert f"process {proc.pid}" in caplog.text and "stale" in caplog.text


def test_garbage_lock_file_without_holder_is_taken_over(tmp_path):
    (tmp_path / LOCK_NAME).write_text("not json")
    with folder_lock(tmp_path, "run"):
        assert read_holder(tmp_path / LOCK_NAME).pid == os.getpid()


def _worker(folder: str, log: str, rounds: int) -> None:
    for _ in range(rounds):
        while True:
            try:
                with folder_lock(folder, "run"):
                    with open(log, "a") as f:
                        f.write(f"in {os.getpid()}\n")
                    time.sleep(0.002)
                    with open(log, "a") as f:
                        f.write(f"out {os.getpid()}\n")
                break
            except FolderBusy:
                time.sleep(0.001)


@pytest.mark.slow
def test_two_processes_never_hold_it_together(tmp_path):
    log = tmp_path / "log.txt"
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(str(tmp_path / "out"), str(log), 25)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    lines = log.read_text().split("\n")[:-1]
    assert len(lines) == 100 and {line.split()[1] for line in lines} == {str(p.pid) for p in procs}
    for enter, leave in zip(lines[::2], lines[1::2]):  # strictly alternating: in A, out A, in B, out B, ...
        assert enter.split()[0] == "in" and leave == enter.replace("in", "out")


def test_reentrant_in_one_thread_refused_in_another(tmp_path):
    errors = []

    def other():
        try:
            with folder_lock(tmp_path, "view"):
                pass
        except FolderBusy as exc:
            errors.append(str(exc))

    with folder_lock(tmp_path, "run"):
        with folder_lock(tmp_path, "pairwise"):  # reconstruct -> run_pairwise
            assert holds_lock(tmp_path)
        assert holds_lock(tmp_path) and (tmp_path / LOCK_NAME).exists()
        thread = threading.Thread(target=other)
        thread.start()
        thread.join()
    assert len(errors) == 1 and f"process {os.getpid()}" in errors[0]
    assert not holds_lock(tmp_path) and not (tmp_path / LOCK_NAME).exists()


def _try_lock(folder: str, queue) -> None:
    try:
        with folder_lock(folder, "align"):
            queue.put("got it")
    except FolderBusy as exc:
        queue.put(str(exc))


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="needs fork")
def test_a_forked_child_of_the_holder_is_refused(tmp_path):
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    with folder_lock(tmp_path, "run"):
        child = ctx.Process(target=_try_lock, args=(str(tmp_path), queue))
        child.start()
        answer = queue.get(timeout=30)
        child.join(timeout=30)
    assert f"process {os.getpid()}" in answer


def test_unwritable_folder_is_a_user_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="cannot create the output folder"):
        with folder_lock(tmp_path / "file" / "out", "run"):
            pass
