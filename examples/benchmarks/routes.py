"""The two sides of the scoring benchmark, each a whole run over one pair list, and the parts they are cut into.

* **ours, score**: the ``score`` command itself (``mast3r_sfm_dpp.cli.app.main``: image checks, the resume
  cache, one encoding per image, both orders and several pairs per decoder call, DG heads only, the CSV),
  with ``load_network`` answered by the benchmark's model;
* **ours, pairwise**: :func:`~mast3r_sfm_dpp.sfm.pairwise.stage.compute_artefacts` with ``geometry='all'`` (it reads
  and prepares the images itself; 3D heads, matching and an artefact for every pair);
* **authors' route**: their scripts' shape: every image loaded once, then per pair one full forward of the
  symmetric batch of 2 (pass i->j and pass j->i, all four images encoded, DG and 3D/descriptor heads), the
  scores written to the same CSV; for the pairwise stage the same matching and artefact per pair.

:func:`part_targets` lists what :class:`parts.PartProfiler` wraps; everything else counts as outside the parts.
"""
from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from parts import PartProfiler, Profile, module_bindings  # same folder

from backbone.inference import PairGeometry, PairResult, ViewGeometry
from backbone.model import MASt3R
from backbone.preprocess import PreprocessConfig, PreprocessedImage
from backbone.quantize import quantized_copy
from heads.vote import DEFAULT_TAU, keep, vote_probs
from mast3r_sfm_dpp.classifier.score_cache import ScoreCache
from mast3r_sfm_dpp.classifier.scoring import PairScore, read_scores_csv, write_scores_csv
from mast3r_sfm_dpp.cli.app import build_parser, main
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.network import load_network
from mast3r_sfm_dpp.sfm.images import ImageFile, check_image
from mast3r_sfm_dpp.sfm.pairwise import stage
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, PairArtefact, pair_key
from mast3r_sfm_dpp.sfm.pairwise.matching import match_pair_symmetric
from mast3r_sfm_dpp.sfm.pairwise.precision import positive_probs
from mast3r_sfm_dpp.sfm.scene_graph.graphs import write_pairs_file

PARTS = ("read + preprocess", "image checks + hashing", "int8 copy (fast mode)", "encoder", "decoders", "DG heads",
         "3D/desc heads", "matching", "artefact assembly", "writing (CSV, cache, artefacts)")
"""The parts, in the order of a run."""


def part_targets(flops: bool = True) -> list[tuple]:
    """``(owner, name, part, flops)`` of every function that makes up a part. Network parts are patched on the
    class, so that the int8 copy of the fast mode is timed too; FLOP are counted for the leaf parts only."""
    bound = [(m, n, "image checks + hashing", False) for f in (check_image, file_sha256) for m, n in module_bindings(f)]
    int8 = [(m, n, "int8 copy (fast mode)", False) for m, n in module_bindings(quantized_copy)]
    return [(PreprocessConfig, "load", "read + preprocess", False), *bound, *int8,
            (MASt3R, "encode", "encoder", flops), (MASt3R, "decode", "decoders", flops),
            (MASt3R, "classify", "DG heads", flops), (MASt3R, "head_3d", "3D/desc heads", flops),
            *[(m, n, "matching", flops) for m, n in module_bindings(match_pair_symmetric)],
            (stage, "_geometry_arrays", "artefact assembly", False),
            *[(m, n, "writing (CSV, cache, artefacts)", False) for m, n in module_bindings(write_scores_csv)],
            (ScoreCache, "save", "writing (CSV, cache, artefacts)", False),
            (ArtefactStore, "save", "writing (CSV, cache, artefacts)", False)]


def profiled(profiler: PartProfiler, fn: Callable, flops: bool = True):
    """(:class:`Profile` with FLOP, result) of one run of ``fn`` with every part wrapped."""
    with profiler.patch(part_targets(flops)):
        profile, out = profiler.run(fn)
    return profiler.count_flops(profile), out


# ---------------------------------------------------------------------------------------------- ours
def score_command(model: MASt3R, folder: Path, names: Sequence[str], pairs: Sequence[tuple[int, int]], size: int,
                  extra: Sequence[str] = ()) -> Callable[[], np.ndarray]:
    """A call of the ``score`` command on ``pairs`` (indices into ``names``, files in ``folder``) in a fresh
    output folder; it returns the (P,) scores read back from the CSV, in the order of ``pairs``."""
    build_parser("score")  # imports the command, so that its binding of load_network is found

    def run() -> np.ndarray:
        with tempfile.TemporaryDirectory() as tmp:
            pairs_file, out = Path(tmp) / "pairs.txt", Path(tmp) / "scores.csv"
            write_pairs_file(pairs_file, [(names[i], names[j]) for i, j in pairs])
            bindings = module_bindings(load_network)
            try:
                for module, name in bindings:
                    setattr(module, name, lambda *args, **kwargs: (model, "random-weights"))
                code = main(["score", str(folder), "--pairs", str(pairs_file), "--out", str(out), "--size",
                             str(size), "--quiet", *extra])
            finally:
                for module, name in bindings:
                    setattr(module, name, load_network)
            if code:
                raise RuntimeError(f"score exited with {code}")
            scores = read_scores_csv(out)
        return np.array([scores[frozenset((names[i], names[j]))] for i, j in pairs])

    return run


def pairwise_stage(model: MASt3R, files: Sequence[ImageFile], pairs, config: stage.PairwiseConfig,
                   pre: PreprocessConfig) -> Callable[[], list[PairArtefact]]:
    """A call of the pairwise stage into a fresh store (the stage reads and prepares the images)."""
    def run() -> list[PairArtefact]:
        with tempfile.TemporaryDirectory() as tmp:
            return stage.compute_artefacts(files, pairs, model, "random-weights", ArtefactStore(Path(tmp)), config,
                                           pre, progress=False)[0]

    return run


# ---------------------------------------------------------------------------------------------- authors
@torch.inference_mode()
def symmetric_forward(model: MASt3R, a: PreprocessedImage, b: PreprocessedImage):
    """One official forward of the batch (a -> b, b -> a): the (2 orders, 2 heads, 2) logits and the
    pair's :class:`PairGeometry` (all heads run, as in the authors' inference)."""
    if a.img.shape != b.img.shape:
        raise ValueError("the authors' symmetric batch needs two images of one shape")
    sa, sb = torch.as_tensor(a.true_shape), torch.as_tensor(b.true_shape)
    res1, res2, lg3, lg4 = model(torch.cat([a.img, b.img]), torch.cat([sa, sb]), torch.cat([b.img, a.img]),
                                 torch.cat([sb, sa]))
    res2["pts3d"] = res2.pop("pts3d_in_other_view")

    def view(res: dict, row: int) -> ViewGeometry:
        return ViewGeometry(**{k: res[k][row] for k in ("pts3d", "conf", "desc", "desc_conf")})

    geometry = PairGeometry(ii=view(res1, 0), ji=view(res2, 0), jj=view(res1, 1), ij=view(res2, 1))
    return torch.stack([torch.stack((lg3[r], lg4[r])) for r in range(2)]), geometry


def authors_route(model: MASt3R, files: Sequence[ImageFile], pairs: Sequence[tuple[int, int]], pre: PreprocessConfig,
                  profiler: PartProfiler, budget_s: float | None, max_pairs: int | None,
                  config: stage.PairwiseConfig | None = None) -> tuple[Profile, np.ndarray, list]:
    """The authors' route on ``pairs``, profiled: loading all images (once), the per-pair loop until
    ``budget_s`` seconds or ``max_pairs`` pairs (at least one), extrapolated to every pair, and the output.

    With ``config`` (the pairwise stage) every pair is matched and written as an artefact, else the scores go
    to a CSV. Returns the profile, the (N,) four-vote scores and the N artefacts (empty for scoring) of the N
    timed pairs.
    """
    images: list[PreprocessedImage] = []
    setup, _ = profiled(profiler, lambda: images.extend(pre.load(f.path) for f in files))
    probs, arts = [], []
    hashes = [f.sha256 or file_sha256(f.path) for f in files]
    producer = config.producer_id("random-weights", pre) if config else ""

    def loop() -> None:
        start = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            store = ArtefactStore(Path(tmp))
            for i, j in pairs[: max_pairs or len(pairs)]:
                logits, geometry = symmetric_forward(model, images[i], images[j])
                probs.append(positive_probs(logits))
                if config is not None:
                    res = PairResult(i, j, logits, geometry)
                    art = stage._artefact(res, (images[i].shape, images[j].shape), files, hashes, producer,
                                          "random-weights", pre, config)
                    store.save(pair_key(hashes[i], hashes[j], producer), art)
                    arts.append(art)
                if budget_s is not None and time.perf_counter() - start >= budget_s:
                    break

    body, _ = profiled(profiler, loop)
    done = len(probs)
    body = body.scaled(len(pairs) / done)
    if config is None:
        out, _ = profiled(profiler, lambda: _write_csv(files, pairs[:done], np.stack(probs)))
        body = body + out
    return setup + body, vote_probs(np.stack(probs), "four")[0], arts


def _write_csv(files: Sequence[ImageFile], pairs, probs: np.ndarray) -> None:
    """The scores CSV of the authors' route, with the same writer as ours."""
    score, branch = vote_probs(probs, "four")
    rows = [PairScore(files[i].name, files[j].name, p, float(s), str(b), 0, 0, bool(keep(s, DEFAULT_TAU)))
            for (i, j), p, s, b in zip(pairs, probs, score, branch)]
    with tempfile.TemporaryDirectory() as tmp:
        write_scores_csv(Path(tmp) / "scores.csv", rows)
