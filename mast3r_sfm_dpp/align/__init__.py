"""Coarse-to-fine sparse global alignment, one connected component at a time."""
