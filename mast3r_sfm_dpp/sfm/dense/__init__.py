"""Dense processing of an aligned component, one home for it (stage 6e and the dense half of stage 7).

Modules: ``outputs`` (dense depth per image and sparse points from the optimised alignment model, called by
:mod:`mast3r_sfm_dpp.sfm.align.component`), ``clean`` (dense points that another view sees through get
confidence 0), ``depth_maps`` (the per-image ``depth/NAME.npz`` / ``.png`` files), ``tsdf`` (TSDF fusion
of the depth maps) and ``marching`` (its iso-surface). The exporter
(:mod:`mast3r_sfm_dpp.sfm.export.writer`) calls into them. Same layer as ``sfm.align``: ``outputs``
reads the alignment model, and the alignment calls ``outputs``.
"""
