"""The whole run (:func:`reconstruct`) and the run again from a folder's artefacts (:func:`align_output`)."""
from __future__ import annotations

import os
from pathlib import Path

from mast3r_sfm_dpp.core.checks import check_type
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.sfm.images import ImageFile
from mast3r_sfm_dpp.sfm.known_cameras import with_known_cameras
from mast3r_sfm_dpp.sfm.layout import CONFIG, OutputLayout
from mast3r_sfm_dpp.sfm.masks import with_masks
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore

from .from_artefacts import RunResult, reconstruct_from_artefacts
from .inputs import (
    check_image_inputs,
    image_metas,
    is_main_rank,
    mask_hashes,
    metas_from_folder,
    run_known_cameras,
    run_masks,
    staged,
    wants_known_cameras,
)
from .manifest import RunManifest, load_run_artefacts
from .pairwise_run import record_scene_graph, run_pairwise
from .run_config import Aligner, RunConfig, check_config


def reconstruct(images: str | os.PathLike, out: str | os.PathLike, config: RunConfig | None = None,
                progress: bool = True, aligner: Aligner | None = None) -> RunResult | None:
    """Reconstruct the images of a folder into ``out`` (see :class:`RunConfig`).

    Under ``torchrun`` every rank computes its share of the pairs; rank 0 then filters, aligns and
    exports alone and returns the result, the other ranks return ``None``. ``aligner``: see :data:`Aligner`.
    The previous results of ``out`` are replaced only when the run succeeds (module docstring).
    """
    check_type("images", images, (str, os.PathLike), "a folder (or video) path")
    cfg = check_config(config or RunConfig())
    layout = OutputLayout(Path(out))
    if not is_main_rank():
        return run_pairwise(images, out, cfg, progress)
    known = check_image_inputs(images, cfg)  # before the output folder is locked (created)
    with staged(layout, "run"):
        timings: dict[str, float] = {}
        with stage_timer("pairwise", timings):
            pw = run_pairwise(images, out, cfg, progress, known=known)
        metas = image_metas(pw, run_masks(cfg, pw.images), pw.known_cameras)
        extra = {"changes": pw.changes, **({"video": pw.video} if pw.video else {})}
        return reconstruct_from_artefacts(pw.artefacts, metas, out, cfg, names=[f.name for f in pw.images],
                                          skipped=pw.skipped, timings=timings, aligner=aligner,
                                          image_folder=layout.frames if pw.video else images, report_extra=extra,
                                          progress=progress)


def align_output(out: str | os.PathLike, config: RunConfig | None = None) -> RunResult:
    """Filter, align and export again from the artefacts of an earlier ``pairwise``/``run`` folder (no network).

    ``config`` replaces the saved one (its filter, alignment and export fields are used; the pairwise
    fields must describe the saved artefacts). Image colours and original sizes are read from the input
    folder when it is still there, else derived from the artefacts. The folder's previous results are
    replaced only when this succeeds.
    """
    if config is not None:
        check_config(config)
    layout = OutputLayout(Path(out))
    if not layout.config.is_file():
        RunManifest.read(layout.config)  # the clear error, before the folder is locked (or created)
    with staged(layout, "align") as stage:
        manifest = RunManifest.read(layout.config)
        if not manifest.producer_id:
            raise UserError(f"{layout.config}: the pairwise stage of this folder did not finish; rerun it first")
        cfg = config or manifest.config
        folder = Path(manifest.images) if manifest.images else None
        if cfg.masks is not None and (folder is None or not folder.is_dir()):
            raise UserError(f"{layout.config}: masks need the input images (to bring them to network resolution), "
                            f"but the input folder {folder} is gone")
        inputs = [ImageFile(folder, name) for name, _ in manifest.inputs] if folder is not None else []
        if wants_known_cameras(cfg) and (folder is None or not folder.is_dir()):
            raise UserError(f"{layout.config}: known cameras need the input images (to bring them to network "
                            f"resolution), but the input folder {folder} is gone")
        masks = run_masks(cfg, inputs)  # before anything is written
        known = run_known_cameras(cfg, inputs, manifest.known_cameras)
        artefacts = load_run_artefacts(manifest, ArtefactStore(layout.artefacts))
        metas = metas_from_folder(manifest, cfg.preprocess)
        if (masks or known) and metas is None:
            raise UserError(f"{folder}: the input images cannot be re-read, so the masks or known cameras cannot "
                            "be applied")
        metas = with_known_cameras(with_masks(metas, masks), known) if metas is not None else None
        RunManifest(cfg, manifest.images, manifest.inputs, manifest.pairs, manifest.producer_id,
                    manifest.skipped, mask_hashes(masks, inputs), manifest.video,
                    known.files).write(stage.path(CONFIG))
        record_scene_graph(artefacts, [name for name, _ in manifest.inputs], stage.root, cfg)
        return reconstruct_from_artefacts(artefacts, metas, layout.root, cfg,
                                          names=[name for name, _ in manifest.inputs], skipped=manifest.skipped,
                                          image_folder=manifest.images,
                                          report_extra={"video": manifest.video} if manifest.video else None)
