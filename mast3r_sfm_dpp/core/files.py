"""Atomic file writes and content hashes for every stage (implemented in :mod:`backbone.files`)."""
from backbone.files import atomic_write_bytes, file_sha256

__all__ = ["atomic_write_bytes", "file_sha256"]
