"""mast3r_sfm_dpp: doppelganger-robust 3D reconstruction (Doppelgangers++ in a MASt3R-SfM pipeline).

The pipeline stages, one module or sub-package each:
images -> scene graph -> pairwise (encode once, decode pairs, classify, match; artefacts on disk)
-> graph filtering (keep iff score >= tau) -> alignment per component -> export.
"""
__version__ = "0.1.0"
