"""Scene-graph strings against hand-computed pair sets; retrieval graph; pairs files."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.scene_graph.graphs import (
    default_graph,
    make_pairs,
    read_pairs_file,
    retrieval_pairs,
    write_pairs_file,
)


def _pairs(text: str) -> list[tuple[int, int]]:
    """'01 12' -> [(0, 1), (1, 2)] (sorted)."""
    return sorted((int(p[0]), int(p[1])) for p in text.split())


COMPLETE5 = _pairs("01 02 03 04 12 13 14 23 24 34")
COMPLETE6 = sorted(itertools.combinations(range(6), 2))
RING6_2 = _pairs("01 12 23 34 45 05 02 13 24 35 04 15")  # offsets 1 and 2, wrapping around


@pytest.mark.parametrize("n,graph,expected", [
    (5, "complete", COMPLETE5),
    (6, "complete", COMPLETE6),
    (5, "swin-2", COMPLETE5),  # offsets 1, 2 on a ring of 5 reach everything
    (6, "swin-2", RING6_2),
    (5, "swin-2-noncyclic", _pairs("01 12 23 34 02 13 24")),
    (6, "swin-1", _pairs("01 12 23 34 45 05")),
    (5, "logwin-2", COMPLETE5),
    (6, "logwin-2", RING6_2),
    (6, "logwin-3", RING6_2),  # offset 4 on a ring of 6 is offset 2 backwards
    (6, "logwin-3-noncyclic", _pairs("01 12 23 34 45 02 13 24 35 04 15")),
    (5, "oneref-0", _pairs("01 02 03 04")),
    (5, "oneref-3", _pairs("03 13 23 34")),
    # windows larger than the set are clamped, never duplicated
    (5, "swin-10", COMPLETE5),
    (5, "swin-10-noncyclic", COMPLETE5),
    (6, "logwin-10-noncyclic", _pairs("01 12 23 34 45 02 13 24 35 04 15")),
    (5, "logwin-40", COMPLETE5),
    (1, "complete", []),
    (2, "swin-3", [(0, 1)]),
])
def test_graph_strings(n, graph, expected):
    assert make_pairs(n, graph) == expected


@pytest.mark.parametrize("graph", ["swin-x", "swin", "retrieval-20-1-10-1", "foo", "swin-0", "logwin-3-cyclic",
                                   "oneref", "complete-3", "retrieval-0-10"])
def test_bad_strings_list_the_syntax(graph):
    with pytest.raises(UserError) as exc:
        make_pairs(5, graph, sim=np.eye(5))
    assert graph in str(exc.value)


def test_unknown_string_message_lists_syntax():
    with pytest.raises(UserError, match=r"(?s)complete.*swin-N\[-noncyclic\].*logwin-N.*oneref-K.*retrieval-Na-k"):
        make_pairs(5, "foo")


def test_oneref_out_of_range_and_retrieval_needs_sim():
    with pytest.raises(UserError, match="oneref-9.*5 images"):
        make_pairs(5, "oneref-9")
    with pytest.raises(UserError, match="similarity"):
        make_pairs(5, "retrieval-2-2")


def test_default_graph():
    assert default_graph(2) == "complete" and default_graph(30) == "complete"
    assert default_graph(31) == "retrieval-20-10"


def _two_clusters() -> np.ndarray:
    """8 images: {0..3} and {4..7}; similarity 0.9 inside a cluster, 0.1 across, 1 on the diagonal."""
    labels = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    sim = np.where(labels[:, None] == labels[None], 0.9, 0.1)
    np.fill_diagonal(sim, 1.0)
    return sim


def _expected_two_clusters(first: int) -> list[tuple[int, int]]:
    """retrieval-2-1 by hand: keys = the first pick plus the lowest index of the other cluster; every other
    image joins its cluster's key; the single nearest other image of each is the lowest index of its
    cluster (ties)."""
    key_a, key_b = (first, 4) if first < 4 else (0, first)
    pairs = {(0, 1), (0, 2), (0, 3), (4, 5), (4, 6), (4, 7), (key_a, key_b)}
    pairs |= {(min(i, key_a), max(i, key_a)) for i in range(4) if i != key_a}
    pairs |= {(min(i, key_b), max(i, key_b)) for i in range(4, 8) if i != key_b}
    return sorted(pairs)


def test_retrieval_two_clusters_seeded():
    sim = _two_clusters()
    firsts = set()
    for seed in range(12):
        got = make_pairs(8, "retrieval-2-1", sim=sim, seed=seed)
        assert got == make_pairs(8, "retrieval-2-1", sim=sim, seed=seed)  # deterministic
        matches = [f for f in range(8) if got == _expected_two_clusters(f)]
        assert matches, got
        firsts.update(matches)
        cross = [(i, j) for i, j in got if (i < 4) != (j < 4)]
        assert len(cross) == 1  # only the key-key edge links the clusters
    assert len(firsts) > 1  # the seed does choose the first key


def test_retrieval_k_counts_true_neighbours():
    # nearest other image: 0 -> 1, 1 -> 0, 2 -> 1. With k=1 these edges exist whatever the key image is
    # (the official k-NN, which counts the image itself, would add none and leave only the key's star).
    sim = np.array([[1.0, 0.9, 0.2], [0.9, 1.0, 0.5], [0.2, 0.5, 1.0]])
    for seed in range(10):
        assert {(0, 1), (1, 2)} <= set(make_pairs(3, "retrieval-1-1", sim=sim, seed=seed))
    assert make_pairs(8, "retrieval-20-3", sim=_two_clusters()) == sorted(itertools.combinations(range(8), 2))


def test_pairs_file_roundtrip_and_cleanup(tmp_path):
    names = ["a.jpg", "b.jpg", "sub/c.jpg", "d.jpg"]
    path = tmp_path / "pairs.txt"
    path.write_text("# hloc pairs\n\na.jpg b.jpg\nb.jpg a.jpg\n  sub/c.jpg   d.jpg  \nd.jpg d.jpg\na.jpg d.jpg\n")
    assert read_pairs_file(path, names) == [(0, 1), (0, 3), (2, 3)]
    out = tmp_path / "out" / "pairs.txt"
    write_pairs_file(out, [(names[0], names[1]), (names[2], names[3])])
    assert out.read_text() == "a.jpg b.jpg\nsub/c.jpg d.jpg\n"
    assert read_pairs_file(out, names) == [(0, 1), (2, 3)]


def test_pairs_file_errors(tmp_path):
    names = ["a.jpg", "b.jpg"]
    path = tmp_path / "pairs.txt"
    path.write_text("a.jpg b.jpg\n# fine\nb.jpg x.jpg\n")
    with pytest.raises(UserError, match=r"pairs.txt:3: unknown image 'x.jpg'"):
        read_pairs_file(path, names)
    path.write_text("a.jpg b.jpg 0.5\n")
    with pytest.raises(UserError, match=r"pairs.txt:1: expected 'name1 name2'"):
        read_pairs_file(path, names)
    with pytest.raises(UserError, match="cannot read"):
        read_pairs_file(tmp_path / "missing.txt", names)


def _retrieval_reference(sim: np.ndarray, num_keys: int, k: int, seed: int = 0) -> set:
    """The retrieval graph written out plainly (one stable sort per row), to check the vectorised one."""
    n = len(sim)
    dist = 1.0 - sim
    keys = [int(np.random.default_rng(seed).integers(n))]
    min_dist = dist[keys[0]].copy()
    for _ in range(min(num_keys, n) - 1):
        keys.append(int(np.argmax(np.where(np.isin(np.arange(n), keys), -np.inf, min_dist))))
        min_dist = np.minimum(min_dist, dist[keys[-1]])
    pairs = {(min(a, b), max(a, b)) for a in keys for b in keys if a != b}
    for i in set(range(n)) - set(keys):
        nearest = int(np.array(keys)[np.argmin(dist[i, keys])])
        pairs.add((min(i, nearest), max(i, nearest)))
    for i in range(n):
        row = dist[i].copy()
        row[i] = np.inf
        for j in np.argsort(row, kind="stable")[:min(k, n - 1)]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return pairs


@pytest.mark.parametrize("n, quantise", [(7, None), (50, None), (50, 4), (300, 10)])
def test_retrieval_graph_equals_the_plain_definition_with_ties(n, quantise):
    x = np.random.default_rng(n).standard_normal((n, 6))
    sim = x @ x.T / 6
    if quantise:  # many exact ties: the lowest index wins, as with a stable sort
        sim = np.round(sim * quantise) / quantise
    for num_keys, k in ((20, 10), (3, 2), (1, 100)):
        assert retrieval_pairs(sim, num_keys, k) == _retrieval_reference(sim, num_keys, k)


def test_retrieval_graph_of_5000_images_in_seconds():
    import time

    x = np.random.default_rng(0).standard_normal((5000, 32))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    t0 = time.perf_counter()
    pairs = make_pairs(5000, "retrieval-20-10", sim=x @ x.T)
    assert time.perf_counter() - t0 < 30  # about 1.5 s on a loaded 2-core machine
    assert 5000 * 10 / 2 <= len(pairs) <= 5000 * 10 + 190 + 5000


def _random_names(rng: np.random.Generator, count: int) -> list[str]:
    """Distinct names built from letters, spaces (also doubled), brackets, dots, slashes and non-ASCII,
    never starting or ending with a space (what :func:`~mast3r_sfm_dpp.sfm.images.check_name` accepts)."""
    alphabet = list("abcXYZ019") + [" ", " ", "  ", "(", ")", "-", "_", ".", "/", "é", "日", "#"]
    names: set[str] = set()
    while len(names) < count:
        body = "".join(rng.choice(alphabet, size=int(rng.integers(1, 12))))
        names.add(f"x{body}{rng.integers(100)}.jpg".replace("/.", "/x."))
    return sorted(names)


@pytest.mark.parametrize("seed", range(5))
def test_pairs_file_round_trip_of_names_with_spaces(tmp_path, seed):
    rng = np.random.default_rng(seed)
    names = _random_names(rng, 40)
    pairs = sorted({tuple(sorted(map(int, rng.choice(len(names), 2, replace=False)))) for _ in range(60)})
    path = tmp_path / "pairs.txt"
    write_pairs_file(path, [(names[i], names[j]) for i, j in pairs])
    assert read_pairs_file(path, names) == pairs
    for line in path.read_text(encoding="utf-8").splitlines():  # plain hloc lines where no name has a space
        a, b = line.split("\t") if "\t" in line else line.split(" ")
        assert ("\t" in line) == (" " in a or " " in b)


def test_pairs_file_tab_lines_and_plain_lines_mix(tmp_path):
    names = ["IMG 0001.jpg", "Photo (1).jpg", "a.jpg", "b.jpg"]
    path = tmp_path / "pairs.txt"
    path.write_text("IMG 0001.jpg\tPhoto (1).jpg\na.jpg b.jpg\n  a.jpg\tIMG 0001.jpg  \n", encoding="utf-8")
    assert read_pairs_file(path, names) == [(0, 1), (0, 2), (2, 3)]
    path.write_text("IMG 0001.jpg Photo (1).jpg\n", encoding="utf-8")  # ambiguous without a tab: refused
    with pytest.raises(UserError, match="pairs.txt:1: expected 'name1 name2'.*TAB"):
        read_pairs_file(path, names)
    for bad in ("tab\tname.jpg", " lead.jpg", "line\nbreak.jpg"):
        with pytest.raises(UserError, match="cannot go into a pairs file"):
            write_pairs_file(tmp_path / "out.txt", [(bad, "a.jpg")])
