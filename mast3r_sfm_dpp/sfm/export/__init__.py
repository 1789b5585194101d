"""Exporters: PLY point clouds, COLMAP sparse models, GLB scenes, reports."""
