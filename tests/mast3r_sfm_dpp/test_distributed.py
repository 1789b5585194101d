"""torchrun support: rank environment, the locality-aware split, and real 2-process gloo runs on loopback.

The multi-process tests launch ``python -m torch.distributed.run --nproc_per_node 2`` on a small launcher
that runs the ordinary CLI with ``ArtefactStore.save`` wrapped to log every saved key per rank (and, when
asked, to kill rank 1 right after its first pair). Every launch is bounded in time and killed as a process
group if it overruns. Workers are forked from the launcher (``--start-method fork``) only to save the
second torch import per process on a slow machine; the code under test does not depend on it.
"""
from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
from PIL import Image

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.distributed import (
    RankInfo,
    assign_pairs,
    contiguous_shares,
    distributed_session,
    images_of,
    is_main_process,
    rank_info,
)
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs

pytestmark = pytest.mark.slow  # minutes of CPU: the slow tier (pytest -m slow)

REPO = Path(__file__).resolve().parents[2]
LAUNCH_TIMEOUT_S = 300

LAUNCHER = textwrap.dedent('''\
    """Test launcher: the CLI, logging each saved artefact key per rank; CRASH_RANK exits after its first save."""
    import os
    import sys

    from mast3r_sfm_dpp.cli import app
    from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore

    rank = os.environ["RANK"]
    log_path = os.environ["SAVE_LOG"] + ".rank" + rank
    original = ArtefactStore.save

    def logged_save(self, key, artefact):
        path = original(self, key, artefact)
        with open(log_path, "a") as f:
            f.write(key + "\\n")
        if rank == os.environ.get("CRASH_RANK"):
            os._exit(17)
        return path

    ArtefactStore.save = logged_save
    app.COMMANDS = {"pairwise": "pairwise"}  # import only this command: faster start
    sys.exit(app.main(sys.argv[1:]))
''')


# ---------------------------------------------------------------------- rank environment
def test_rank_info_from_torchrun_variables():
    assert rank_info({}) == RankInfo(0, 1, 0) and is_main_process({})
    info = rank_info({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1"})
    assert (info.rank, info.world_size, info.local_rank, info.is_main, info.is_distributed) == (3, 4, 1, False, True)
    assert not is_main_process({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1"})
    for bad in ({"RANK": "0"}, {"RANK": "x", "WORLD_SIZE": "2", "LOCAL_RANK": "0"},
                {"RANK": "2", "WORLD_SIZE": "2", "LOCAL_RANK": "0"}):
        with pytest.raises(UserError):
            rank_info(bad)


def test_one_process_session_opens_no_group():
    with distributed_session(device="cpu", environ={}) as session:
        assert session.is_main and not session.info.is_distributed and not dist.is_initialized()
        assert session.broadcast([1, 2]) == [1, 2] and session.all_gather("x") == ["x"]
        pairs = [(0, 1), (2, 3), (1, 2)]
        calls = []
        out = session.map_pairs(pairs, lambda share: calls.append(share) or [f"{i}-{j}" for i, j in share])
        assert out == ["0-1", "2-3", "1-2"] and len(calls) == 1 and sorted(calls[0]) == sorted(pairs)


# ---------------------------------------------------------------------- the split
def relabelled(pairs: list[tuple[int, int]], n: int, seed: int = 0) -> list[tuple[int, int]]:
    perm = list(range(n))
    random.Random(seed).shuffle(perm)
    return sorted((min(perm[i], perm[j]), max(perm[i], perm[j])) for i, j in pairs)


@pytest.mark.parametrize("graph", ["complete", "swin-2-noncyclic", "logwin-3", "oneref-0"])
@pytest.mark.parametrize("world", [1, 2, 3, 7])
def test_assign_pairs_is_a_balanced_deterministic_partition(graph, world):
    pairs = relabelled(make_pairs(9, graph), 9)
    shares = assign_pairs(pairs, world)
    flat = [k for share in shares for k in share]
    assert sorted(flat) == list(range(len(pairs)))  # every pair on exactly one rank
    assert len(shares) == world and max(map(len, shares)) - min(map(len, shares)) <= 1
    assert assign_pairs(pairs, world) == shares
    subset = list(range(0, len(pairs), 2))
    assert sorted(k for share in assign_pairs(pairs, world, subset) for k in share) == subset


def test_assign_pairs_keeps_an_images_pairs_on_one_rank():
    """A sliding-window ring with shuffled image numbers: each rank should get about one arc."""
    n, window, world = 120, 3, 4
    pairs = relabelled(make_pairs(n, f"swin-{window}"), n, seed=1)
    ours = sum(len(images_of(pairs, share)) for share in assign_pairs(pairs, world))
    naive = sum(len(images_of(pairs, share)) for share in contiguous_shares(range(len(pairs)), world))
    # one arc per rank: its n/world images plus at most 2 * window at the ends
    assert ours <= n + 2 * window * world
    assert naive > 1.5 * n  # sorted (i, j) chunks of shuffled numbers scatter the images


# ---------------------------------------------------------------------- 2 processes, gloo, loopback
@pytest.fixture(scope="module")
def job_inputs(reference, manifest, tiny_checkpoint, tmp_path_factory):
    """Six 64x48 views, the launcher, and the command line shared by all runs."""
    root = tmp_path_factory.mktemp("dist")
    images = root / "images"
    images.mkdir()
    src = Image.open(reference / manifest["cases"][0]["q"]).convert("RGB").resize((144, 108))
    for k in range(6):
        src.crop((14 * k, 10 * (k % 3), 14 * k + 64, 10 * (k % 3) + 48)).save(images / f"img{k}.png")
    (root / "launch.py").write_text(LAUNCHER)
    args = ["pairwise", str(images), "--weights", str(tiny_checkpoint), "--size", "64", "--device", "cpu",
            "--graph", "retrieval-2-2", "--batch-size", "2", "--min-matches", "4"]
    return root, args


@pytest.fixture(scope="module")
def single(job_inputs, monkeypatch_module):
    """The same job in this process, without torchrun."""
    root, args = job_inputs
    out = root / "single"
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # as torchrun's workers (OMP_NUM_THREADS=1)
    try:
        assert main([*args, "-q", "--out", str(out)]) == 0
    finally:
        torch.set_num_threads(before)
    return out


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    mp.setenv("TQDM_DISABLE", "1")
    yield mp
    mp.undo()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(job_inputs, out: Path, save_log: Path, crash_rank: int | None = None) -> subprocess.CompletedProcess:
    root, args = job_inputs
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env.update(PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", TQDM_DISABLE="1", SAVE_LOG=str(save_log),
               MAST3R_SFM_DPP_CACHE=str(root / "cache"))
    if crash_rank is not None:
        env["CRASH_RANK"] = str(crash_rank)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(free_port()), "--max_restarts", "0",
           "--monitor_interval", "0.5", "--start-method", "fork", str(root / "launch.py"), *args,
           "--out", str(out), "--dist-timeout-s", "360"]
    proc = subprocess.Popen(cmd, env=env, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        stdout, _ = proc.communicate(timeout=LAUNCH_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"torchrun did not finish within {LAUNCH_TIMEOUT_S} s")
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout)


def saved_keys(save_log: Path) -> dict[int, list[str]]:
    """Keys saved by each rank (from the launcher's logs)."""
    out = {}
    for rank in (0, 1):
        path = save_log.with_name(f"{save_log.name}.rank{rank}")
        out[rank] = path.read_text().split() if path.exists() else []
    return out


def match_set(art) -> set[tuple[int, ...]]:
    return set(map(tuple, np.concatenate([art.geometry["xy_i"], art.geometry["xy_j"]], 1).tolist()))


def assert_same_outputs(out: Path, single: Path) -> None:
    """Record, kept pairs and every artefact of a distributed run equal the single-process ones.

    Ranks batch other pairs together than one process does, which changes float rounding: values are
    compared to float16 precision and matches (argmax decisions) as sets.
    """
    ours, ref = (json.loads((d / "scene_graph.json").read_text()) for d in (out, single))
    assert [(e["image_i"], e["image_j"], e["kept"], e["reason"]) for e in ours["edges"]] == \
        [(e["image_i"], e["image_j"], e["kept"], e["reason"]) for e in ref["edges"]]
    np.testing.assert_allclose([e["probs"] for e in ours["edges"]], [e["probs"] for e in ref["edges"]], atol=1e-6)
    assert (ours["components"], ours["isolated"]) == (ref["components"], ref["isolated"])
    assert (out / "pairs.txt").read_text() == (single / "pairs.txt").read_text()
    a, b = ArtefactStore(out / "artefacts"), ArtefactStore(single / "artefacts")
    assert a.keys() == b.keys() and len(a.keys()) == len(ref["edges"])
    for key in a.keys():
        x, y = a.load(key), b.load(key)
        assert x.has_geometry == y.has_geometry and (x.image_i, x.image_j) == (y.image_i, y.image_j)
        if x.has_geometry:
            for name in ("pts_ii", "conf_ii", "pts_jj", "conf_jj", "pts_ji", "conf_ji", "pts_ij", "conf_ij"):
                np.testing.assert_allclose(x.geometry[name].astype(np.float32), y.geometry[name].astype(np.float32),
                                           rtol=2e-3, atol=1e-4, err_msg=name)
            mx, my = match_set(x), match_set(y)
            assert len(mx & my) >= 0.98 * max(len(mx), len(my))


@pytest.mark.slow
def test_two_ranks_equal_one_process_and_compute_each_pair_once(job_inputs, single, tmp_path):
    res = torchrun(job_inputs, tmp_path / "out", tmp_path / "saves")
    assert res.returncode == 0, res.stdout[-4000:]
    saves = saved_keys(tmp_path / "saves")
    assert saves[0] and saves[1], "both ranks must have had pairs to compute"
    every = saves[0] + saves[1]
    assert len(every) == len(set(every)) == len(ArtefactStore(tmp_path / "out" / "artefacts").keys())
    assert_same_outputs(tmp_path / "out", single)


@pytest.mark.slow
def test_killed_rank_loses_only_its_unfinished_pairs(job_inputs, single, tmp_path):
    out = tmp_path / "out"
    crashed = torchrun(job_inputs, out, tmp_path / "first", crash_rank=1)
    assert crashed.returncode != 0
    first = saved_keys(tmp_path / "first")
    assert len(first[1]) == 1  # rank 1 died right after its first pair
    store = ArtefactStore(out / "artefacts")
    done = {k: (store.path(k).stat().st_ino, store.path(k).stat().st_mtime_ns) for k in store.keys()}
    assert set(done) == set(first[0] + first[1])  # everything finished is on disk, nothing else
    total = len(json.loads((single / "scene_graph.json").read_text())["edges"])
    assert len(done) < total and not (out / "scene_graph.json").exists()

    rerun = torchrun(job_inputs, out, tmp_path / "second")
    assert rerun.returncode == 0, rerun.stdout[-4000:]
    second = saved_keys(tmp_path / "second")
    again = second[0] + second[1]
    assert not set(again) & set(done), "finished pairs were recomputed"
    assert len(again) == len(set(again)) == total - len(done)
    assert all((store.path(k).stat().st_ino, store.path(k).stat().st_mtime_ns) == v for k, v in done.items())
    assert_same_outputs(out, single)
