"""Bottom layer of the pipeline: errors, atomic file writes, content hashes, result types and conventions.

Nothing here knows about networks or about a particular stage; every other module may import it.
"""

__version__ = "0.1.0"
"""The package version (also read by setup.cfg)."""
