"""The reconstruction pipeline, one module or sub-package per stage, in this order:

``images`` (discover and validate inputs) -> ``scene_graph`` (which pairs: graph strings, retrieval) ->
``pairwise`` (encode once, decode pairs, classify, match; pair artefacts on disk) -> ``filter`` (keep iff
score >= tau by ``heads.vote.keep``, the rule of every keep decision; connected components) -> ``align``
(coarse-to-fine alignment per component) -> ``export`` (PLY, COLMAP model, cameras, report, viewer page) ->
``pipeline`` (the stage calls and the run manifest, one module per concern).

``layout`` names the files of an output folder (every stage writes through it). A stage imports only the
stages before it; each reads the previous stage's artefacts and nothing else.
"""
