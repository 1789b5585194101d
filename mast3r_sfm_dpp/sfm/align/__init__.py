"""Coarse-to-fine sparse global alignment, one connected component at a time.

Entry points: :func:`mast3r_sfm_dpp.sfm.align.component.align_scene` (filter the graph at tau, align every
component with >= 2 images) and :func:`~mast3r_sfm_dpp.sfm.align.component.align_component`; configuration in
:class:`mast3r_sfm_dpp.sfm.align.config.AlignConfig`. The alignment reads only pair artefacts
(:mod:`mast3r_sfm_dpp.sfm.pairwise.artefact`) plus optional :class:`~mast3r_sfm_dpp.sfm.align.inputs.ImageMeta`.

Modules, in pipeline order: ``inputs`` (per-image metadata), ``canonical`` (canonical point maps of the
kept pairs, relative depths in anchor cells), ``init`` (Weiszfeld focal, maximum spanning tree, pairwise
Procrustes poses), ``matches`` (flat match tensors, each unordered pair once), ``model`` (parametrisation
and forward model), ``losses`` (robust kernels, coarse 3D and fine 2D residuals, priors), ``optimize``
(Adam + cosine), ``dense`` (dense depths, sparse points), ``component`` (orchestration), ``metrics``
(evaluation against ground truth), ``geometry`` (small numpy helpers).

Differences from the official sparse GA (method notes §10), all measured on the §8.2 synthetic scenes:
poses start from Procrustes along a maximum spanning tree of real edges; the scene is normalised to median
depth 1 (scale-equivariant); residuals are relative to depth and discount the error component that a
depth error explains (along the viewing ray in 3D, along the epipolar line in 2D); the coarse kernel is
robust (Cauchy); the fine stage has focal / principal-point (and depth) priors and is dropped if it does
not lower its objective; gross outliers of the coarse stage are left out of the fine one.
"""
