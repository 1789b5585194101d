"""Compatibility path: the pairwise stage lives in :mod:`mast3r_sfm_dpp.sfm.pairwise`."""
