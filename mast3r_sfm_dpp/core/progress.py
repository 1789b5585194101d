"""Progress bars of every stage (implemented in :mod:`backbone.progress`): ``progress=False`` silences them."""
from backbone.progress import progress_bar

__all__ = ["progress_bar"]
