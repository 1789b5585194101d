"""Exporters: PLY point clouds, COLMAP sparse models, GLB scenes and meshes, reports (dense work: ``sfm.dense``)."""
