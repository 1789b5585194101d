"""The run manifest ``OUT/config.json`` (:class:`RunManifest`) and what is read back through it."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

from mast3r_sfm_dpp.core.config import config_from_dict, config_to_dict
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.jsonsafe import read_json, write_json
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, PairArtefact, pair_key

from .run_config import RunConfig

log = logging.getLogger(__name__)

MANIFEST_VERSION = 1


@dataclass
class RunManifest:
    """``OUT/config.json``: how an output folder was made, enough to redo every stage after the pairwise one."""

    config: RunConfig
    images: str | None = None
    """The input folder (absolute path)."""
    inputs: list[tuple[str, str]] = field(default_factory=list)
    """``(name, sha256)`` of every valid input image, in index order."""
    pairs: list[tuple[int, int]] = field(default_factory=list)
    """The evaluated pairs (indices into :attr:`inputs`)."""
    producer_id: str = ""
    """Producer id of the pair artefacts (weights, preprocessing, precision, matching)."""
    skipped: dict[str, str] = field(default_factory=dict)
    """Input files not used, with the reason."""
    masks: dict[str, str] = field(default_factory=dict)
    """Image name -> SHA-256 of its mask file (:attr:`RunConfig.masks`); empty without masks."""
    video: dict = field(default_factory=dict)
    """Video input: the source and every sampled frame, used or skipped and why
    (:meth:`~mast3r_sfm_dpp.sfm.video.FrameSelection.to_dict`); empty for a folder of photos."""
    known_cameras: dict = field(default_factory=dict)
    """``'intrinsics'`` / ``'poses'`` -> ``{"path": absolute path, "sha256": hex}`` of the known-camera files
    used (:attr:`RunConfig.intrinsics`, :attr:`RunConfig.poses`); empty without."""

    def write(self, path: Path) -> None:
        write_json(path, {"version": MANIFEST_VERSION, **config_to_dict(self)})

    @classmethod
    def read(cls, path: Path) -> RunManifest:
        """The manifest at ``path``; :class:`UserError` naming the file if it is missing or not one."""
        if not Path(path).exists():
            raise UserError(f"{path}: no run manifest (run `pairwise` or `run` into this folder first)")
        data = read_json(path, "run manifest")
        if not isinstance(data, dict) or data.pop("version", None) != MANIFEST_VERSION:
            raise UserError(f"{path}: not a run manifest of version {MANIFEST_VERSION}")
        missing = [k for k in ("config",) if k not in data]
        if missing:
            raise UserError(f"{path}: not a complete run manifest (no {', '.join(missing)!s} entry)")
        _drop_legacy_keys(data["config"])
        manifest = config_from_dict(cls, data, source=str(path))
        n = len(manifest.inputs)
        if any(not (0 <= i < n and 0 <= j < n) or i == j for i, j in manifest.pairs):
            if n == 0:
                raise UserError(f"{path}: the manifest lists pairs but no input images")
            raise UserError(f"{path}: a pair refers to an image index outside 0..{n - 1}")
        return manifest


def _drop_legacy_keys(config: object) -> None:
    """Forget what manifests of earlier releases hold that the current :class:`RunConfig` has not: a copy of
    ``tau`` in ``pairwise`` (always equal to the run's ``tau``, which is what is read)."""
    if isinstance(config, dict) and isinstance(config.get("pairwise"), dict):
        config["pairwise"].pop("tau", None)


def previous_manifest(path: Path) -> RunManifest | None:
    """The manifest an earlier run left at ``path``, or None (none there, unreadable, or unfinished)."""
    try:
        manifest = RunManifest.read(path) if Path(path).is_file() else None
    except UserError as exc:
        log.info("previous run manifest not usable, all photos count as new: %s", exc)
        return None
    return manifest if manifest is not None and manifest.producer_id else None


def input_changes(previous: RunManifest | None, current: RunManifest) -> dict:
    """What is new in ``current`` compared with ``previous`` (the last run into the same folder), logged.

    Photos are compared by name and content hash (a photo replaced under its name is new), pairs by the
    content of their two photos; ``new_pairs`` are the pairs whose artefacts the run had to compute unless an
    older run left them.
    """
    names = [name for name, _ in current.inputs]
    pairs = [(current.inputs[i], current.inputs[j]) for i, j in current.pairs]
    if previous is None:
        log.info("no previous run in this folder: %d photos, %d pairs", len(names), len(pairs))
        return {"previous_run": False, "new_images": names, "removed_images": [],
                "new_pairs": [[a[0], b[0]] for a, b in pairs]}
    before = set(previous.inputs)
    before_pairs = {frozenset((previous.inputs[i][1], previous.inputs[j][1])) for i, j in previous.pairs}
    new_images = [name for name, sha in current.inputs if (name, sha) not in before]
    now = set(current.inputs)
    removed = sorted(name for name, sha in previous.inputs if (name, sha) not in now)
    new_pairs = [[a[0], b[0]] for a, b in pairs if frozenset((a[1], b[1])) not in before_pairs]
    log.info("compared with the previous run: %d new photo(s)%s, %d removed, %d new pair(s) of %d", len(new_images),
             f" ({', '.join(new_images[:5])}{', ...' if len(new_images) > 5 else ''})" if new_images else "",
             len(removed), len(new_pairs), len(pairs))
    return {"previous_run": True, "new_images": new_images, "removed_images": removed, "new_pairs": new_pairs}


def load_run_artefacts(manifest: RunManifest, store: ArtefactStore) -> list[PairArtefact]:
    """The artefacts of every pair of ``manifest``, named and oriented as the manifest says.

    Raises:
        UserError: an artefact is missing or unusable (naming the pair and what to rerun).
    """
    out = []
    for i, j in manifest.pairs:
        (name_i, hash_i), (name_j, hash_j) = manifest.inputs[i], manifest.inputs[j]
        art = store.load_valid(pair_key(hash_i, hash_j, manifest.producer_id), hash_i, hash_j, need_geometry=False)
        if art is None:
            raise UserError(f"{store.root}: the artefact of pair {name_i} {name_j} is missing or unusable; "
                            "rerun `pairwise` (or `run`) into this folder to recompute it")
        out.append(replace(art, image_i=name_i, image_j=name_j))
    return out
