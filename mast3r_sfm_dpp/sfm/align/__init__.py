"""Coarse-to-fine sparse global alignment, one connected component at a time.

Entry points: :func:`mast3r_sfm_dpp.sfm.align.component.align_scene` (align every component with >= 2 images
of an already filtered :class:`~mast3r_sfm_dpp.sfm.filter.FilteredGraph`; it never filters, optionally
caches each result) and :func:`~mast3r_sfm_dpp.sfm.align.component.align_component`; configuration in
:class:`mast3r_sfm_dpp.sfm.align.config.AlignConfig`. The alignment reads only pair artefacts
(:mod:`mast3r_sfm_dpp.sfm.pairwise.artefact`) plus optional :class:`~mast3r_sfm_dpp.sfm.align.inputs.ImageMeta`.

Modules, in pipeline order: ``source`` (sequences of pairs read lazily, e.g. from a store), ``inputs``
(per-image metadata), ``canonical`` (canonical point maps of the kept pairs, relative depths in anchor cells,
built pair by pair), ``init`` (Weiszfeld focal, maximum spanning tree, pairwise Procrustes poses),
``averaging`` (global initialisation: rotation, scale and centre averaging over all edges), ``problem``
(the streaming setup of one component), ``matches`` (flat match tensors, each unordered pair once), ``model``
(parametrisation and forward model), ``losses`` (robust kernels, coarse 3D and fine 2D residuals, priors), ``optimize``
(Adam + cosine, progress, peak memory), ``cache`` (on-disk results keyed by content), ``component``
(orchestration), ``metrics`` (evaluation against ground truth). Dense depths and sparse points of the
optimised model: :mod:`mast3r_sfm_dpp.sfm.dense.outputs`; geometry helpers: :mod:`mast3r_sfm_dpp.core.geometry`.

Differences from the official sparse GA (docs/method.md §10), all measured on the §8.2 synthetic scenes:
poses start from the pairwise Procrustes similarities of every real edge, averaged globally; the scene is normalised to
median depth 1 (scale-equivariant); residuals are relative to depth and discount the error component that a
depth error explains (along the viewing ray in 3D, along the epipolar line in 2D); the coarse kernel is
robust (Cauchy); the fine stage has focal / principal-point (and depth) priors, keeps its best iterate and
is dropped if it does not lower its objective (``stats['stage']`` says which stage the result is); gross outliers of
the coarse stage are left out of the fine one.
"""
