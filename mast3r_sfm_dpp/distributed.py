"""Rank logic for ``torchrun``: who am I, which pairs are mine, and the few collectives the jobs need.

``torchrun --nproc_per_node=G [--nnodes=N ...] -m mast3r_sfm_dpp pairwise ...`` starts one process per
GPU with ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` (plus ``MASTER_ADDR``/``MASTER_PORT``) in the
environment. :func:`distributed_session` reads them, opens the process group (NCCL on CUDA, gloo
otherwise) and hands out a :class:`Session`; without those variables it is a one-process session
and every collective is the identity, so the same code runs with and without ``torchrun``.

Work is split with :func:`assign_pairs`: pairs are put in a locality order (greedy region growing over
the images, each image's remaining pairs together) and cut into contiguous, equally sized shares, so an
image's pairs mostly stay on one rank and each rank encodes few images beyond its share. The split
depends only on the pair list and the world size: it is the same on every rank and on every rerun.
Only picklable Python objects travel between ranks (lists of images, descriptors, statistics);
results that are large (pair artefacts) go through the shared artefact store instead.
"""
from __future__ import annotations

import contextlib
import heapq
import logging
import os
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, TypeVar

import torch
import torch.distributed as dist

from mast3r_sfm_dpp.core.device import resolve_device
from mast3r_sfm_dpp.core.errors import UserError

log = logging.getLogger(__name__)

T = TypeVar("T")

ENV_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
"""The variables ``torchrun`` sets for each process (all three, or none)."""

DEFAULT_TIMEOUT_S = 12 * 3600.0
"""How long a rank waits for the others at a collective (seconds). The slowest rank's whole share of
pairs runs between two collectives, hence hours; a crashed rank is noticed by ``torchrun`` long
before (it stops the other ranks), the timeout only bounds a silently lost machine."""


@dataclass(frozen=True)
class RankInfo:
    """Position of this process in the job."""

    rank: int = 0
    """Global rank, 0 .. world_size - 1 (0 = the main process)."""
    world_size: int = 1
    """Number of processes."""
    local_rank: int = 0
    """Rank on this machine (the GPU index to use)."""

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1


def rank_info(environ: Mapping[str, str] | None = None) -> RankInfo:
    """The :class:`RankInfo` from ``torchrun``'s variables (one process when none is set).

    Raises:
        UserError: only some of the variables are set, or they are not consistent integers.
    """
    env = os.environ if environ is None else environ
    present = [name for name in ENV_VARS if name in env]
    if not present:
        return RankInfo()
    if len(present) != len(ENV_VARS):
        missing = sorted(set(ENV_VARS) - set(present))
        raise UserError(f"distributed environment incomplete: {', '.join(present)} set but not {', '.join(missing)} "
                        "(launch with torchrun, or unset them for one process)")
    try:
        info = RankInfo(int(env["RANK"]), int(env["WORLD_SIZE"]), int(env["LOCAL_RANK"]))
    except ValueError:
        raise UserError("distributed environment: RANK, WORLD_SIZE and LOCAL_RANK must be integers, got "
                        + ", ".join(f"{k}={env[k]!r}" for k in ENV_VARS)) from None
    if not (0 <= info.rank < info.world_size and 0 <= info.local_rank <= info.rank):
        raise UserError(f"distributed environment: inconsistent RANK={info.rank}, WORLD_SIZE={info.world_size}, "
                        f"LOCAL_RANK={info.local_rank}")
    return info


def is_main_process(environ: Mapping[str, str] | None = None) -> bool:
    """Whether this process continues after a sharded stage (rank 0, or the only process)."""
    return rank_info(environ).is_main


def rank_device(device: str | None, info: RankInfo) -> torch.device:
    """The compute device of this rank: ``cuda`` (or auto on a CUDA machine) becomes ``cuda:LOCAL_RANK``.

    An explicit index (``cuda:1``) or another device type is used as given.

    Raises:
        UserError: an unavailable device (:func:`resolve_device`), or more local ranks than visible GPUs.
    """
    resolved = resolve_device(device)
    if resolved.type != "cuda" or resolved.index is not None or not info.is_distributed:
        return resolved
    count = torch.cuda.device_count()
    if info.local_rank >= count:
        raise UserError(f"rank {info.rank} has LOCAL_RANK {info.local_rank} but this machine shows {count} GPU(s); "
                        "use --nproc_per_node <= the number of GPUs")
    return torch.device("cuda", info.local_rank)


class Session:
    """This process's view of the job: rank, device and the collectives (identities in one process)."""

    def __init__(self, info: RankInfo, device: torch.device):
        self.info = info
        """Rank of this process."""
        self.device = device
        """Compute device of this rank (:func:`rank_device`)."""

    @property
    def is_main(self) -> bool:
        return self.info.is_main

    def broadcast(self, obj: T) -> T:
        """Rank 0's ``obj`` on every rank (other ranks' values are ignored; pass ``None`` there)."""
        if not self.info.is_distributed:
            return obj
        box = [obj if self.is_main else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def all_gather(self, obj: T) -> list[T]:
        """Every rank's ``obj``, in rank order, on every rank (also a barrier)."""
        if not self.info.is_distributed:
            return [obj]
        out: list[Any] = [None] * self.info.world_size
        dist.all_gather_object(out, obj)
        return out

    def map_shards(self, shares: Sequence[Sequence[int]], fn: Callable[[list[int]], Sequence[T]]) -> list[T]:
        """Run ``fn`` on this rank's share of indices and gather the results in index order on every rank.

        ``shares[r]`` lists the indices of rank ``r`` (together a permutation of ``0 .. n-1``);
        ``fn(indices)`` returns one result per index, in the same order.
        """
        mine = list(shares[self.info.rank])
        results = list(fn(mine))
        if len(results) != len(mine):
            raise ValueError(f"map_shards: {len(results)} results for {len(mine)} indices")
        gathered = self.all_gather(results)
        out: dict[int, T] = {}
        for share, part in zip(shares, gathered):
            out.update(zip(share, part))
        return [out[k] for k in range(len(out))]

    def map_pairs(self, pairs: Sequence[tuple[int, int]], fn: Callable[[list[tuple[int, int]]], Sequence[T]]
                  ) -> list[T]:
        """``fn`` over this rank's :func:`assign_pairs` share of ``pairs``; every result, in pair order.

        ``fn(share)`` returns one result per pair of ``share``; it is not called for an empty share.
        E.g. ``session.map_pairs(pairs, lambda share: score_pairs(paths, share, model, ...))``.
        """
        return self.map_shards(assign_pairs(pairs, self.info.world_size),
                               lambda indices: fn([pairs[k] for k in indices]) if indices else [])


def single_process_session(device: str | None = None) -> Session:
    """The session of a process that works alone (collectives are identities)."""
    return Session(RankInfo(), rank_device(device, RankInfo()))


@contextlib.contextmanager
def distributed_session(device: str | None = None, timeout_s: float = DEFAULT_TIMEOUT_S,
                        environ: Mapping[str, str] | None = None) -> Iterator[Session]:
    """A :class:`Session` for the current process; under ``torchrun`` the process group lives as long as it.

    The group is opened with NCCL when this rank computes on CUDA, gloo otherwise, and destroyed on exit,
    so the main process can go on alone afterwards. A group the caller already opened is reused (and left
    open).
    """
    info = rank_info(environ)
    resolved = rank_device(device, info)
    if info.is_distributed and not dist.is_available():
        raise UserError(f"WORLD_SIZE={info.world_size} but this PyTorch build has no torch.distributed")
    if not info.is_distributed or dist.is_initialized():
        yield Session(info, resolved)
        return
    backend = "nccl" if resolved.type == "cuda" else "gloo"
    if resolved.type == "cuda":
        torch.cuda.set_device(resolved)
    dist.init_process_group(backend, timeout=timedelta(seconds=timeout_s))
    log.info("rank %d/%d (local %d): %s process group, device %s", info.rank, info.world_size, info.local_rank,
             backend, resolved)
    try:
        yield Session(info, resolved)
    finally:
        dist.destroy_process_group()


# ---------------------------------------------------------------------- splitting work
def balanced_sizes(n: int, parts: int) -> list[int]:
    """Sizes of ``parts`` contiguous shares of ``n`` items (differing by at most one, larger first)."""
    if parts < 1:
        raise ValueError(f"parts must be >= 1, got {parts}")
    return [n // parts + (r < n % parts) for r in range(parts)]


def contiguous_shares(order: Sequence[int], parts: int) -> list[list[int]]:
    """Cut ``order`` into ``parts`` contiguous shares of :func:`balanced_sizes`."""
    shares, start = [], 0
    for size in balanced_sizes(len(order), parts):
        shares.append(list(order[start:start + size]))
        start += size
    return shares


def locality_order(pairs: Sequence[tuple[int, int]]) -> list[int]:
    """Pair indices in an order that keeps the pairs of an image together, whatever the image numbering.

    The images are visited by greedy region growing: from the lowest image index of each connected
    component, the next image is always the unvisited one with the most pairs to the images visited so
    far (ties: lowest index), and each visited image emits its pairs not emitted yet (by partner index).
    A contiguous piece of this order is then a compact region of the pair graph (one arc of a sliding
    window, one cluster of a retrieval graph), so its pairs need few images.
    """
    adjacency: dict[int, list[tuple[int, int]]] = defaultdict(list)
    for k, (i, j) in enumerate(pairs):
        adjacency[i].append((j, k))
        adjacency[j].append((i, k))
    for partners in adjacency.values():
        partners.sort()
    emitted = [False] * len(pairs)
    links: dict[int, int] = defaultdict(int)  # unvisited image -> its pairs to visited images
    visited: set[int] = set()
    order: list[int] = []
    for seed in sorted(adjacency):
        heap = [] if seed in visited else [(0, seed)]
        while heap:
            negative_links, image = heapq.heappop(heap)
            if image in visited or -negative_links != links[image]:  # visited, or an outdated entry
                continue
            visited.add(image)
            for partner, k in adjacency[image]:
                if not emitted[k]:
                    emitted[k] = True
                    order.append(k)
                if partner not in visited:
                    links[partner] += 1
                    heapq.heappush(heap, (-links[partner], partner))
    return order


def assign_pairs(pairs: Sequence[tuple[int, int]], world_size: int,
                 subset: Sequence[int] | None = None) -> list[list[int]]:
    """Indices of ``pairs`` (or of the ``subset`` of indices) for each rank, locality-aware and balanced.

    Returns ``world_size`` lists whose sizes differ by at most one: contiguous pieces of
    :func:`locality_order`. Deterministic in ``(pairs, world_size, subset)``.
    """
    index = list(range(len(pairs))) if subset is None else list(subset)
    order = locality_order([pairs[k] for k in index])
    return [[index[k] for k in share] for share in contiguous_shares(order, world_size)]


def images_of(pairs: Sequence[tuple[int, int]], indices: Sequence[int]) -> set[int]:
    """The images the pairs ``indices`` need (what a rank encodes)."""
    return {i for k in indices for i in pairs[k]}
