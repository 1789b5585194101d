"""The viewer page's tooling: ``browser`` (headless Chromium check and screenshots) and ``demo`` (a synthetic
scene with its page). The page itself is an export: :mod:`mast3r_sfm_dpp.sfm.export.viewer`."""
