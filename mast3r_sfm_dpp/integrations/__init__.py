"""Bridges to other tools: ``colmap`` (pycolmap SIFT pipeline with the doppelganger filter, database
filtering) and ``viewer`` (the browser driver and the synthetic demo of the viewer page)."""
