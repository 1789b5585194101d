"""Encode once, decode many: batched pair inference with the MASt3R (+ Doppelgangers++) network.

Each image is encoded once and its encoder output kept (keyed by an image id chosen by the
caller). An unordered pair ``(i, j)`` is then decoded in both orders (``i -> j`` and ``j -> i``)
from the cached encodings: when the two images share a shape, both orders are rows of one decoder
call, together with the other pairs of that shape in the batch; otherwise the two orders are two
calls. The classifier heads run for every pair (when the model has them); the 3D/descriptor heads
only when ``geometry=True`` is asked for.

Returned tensors are ordinary (non-inference) tensors on ``output_device`` (CPU by default), so they
can be stored, converted to NumPy or used as inputs of a training step.
"""
from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Hashable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import torch

from .model import MASt3R
from .progress import progress_bar

log = logging.getLogger(__name__)

ImageId = Hashable
AUTOCAST_DTYPES = (torch.bfloat16, torch.float16)


def default_device() -> torch.device:
    """The best available device: CUDA, then Apple MPS, then CPU."""
    if torch.cuda.is_available():
        return torch.device("cuda")
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


@dataclass(frozen=True)
class ImageEncoding:
    """Encoder output of one image, computed once and reused for every pair it is in."""

    tokens: torch.Tensor
    """(N, E) float32 encoder tokens after ``enc_norm`` (row-major token grid)."""
    pos: torch.Tensor
    """(N, 2) int64 token positions ``(row, col)``."""
    shape: tuple[int, int]
    """Network-resolution ``(H, W)`` of the image."""


@dataclass(frozen=True)
class ViewGeometry:
    """3D/descriptor head outputs for one view of one ordered pass."""

    pts3d: torch.Tensor
    """(H, W, 3) float32 points in the camera frame of the pass's first view."""
    conf: torch.Tensor
    """(H, W) float32 point confidence (>= 1 with the released ``conf_mode``)."""
    desc: torch.Tensor
    """(H, W, d) float32 unit-norm local descriptors."""
    desc_conf: torch.Tensor
    """(H, W) float32 descriptor confidence."""


@dataclass(frozen=True)
class PairGeometry:
    """The four views of an unordered pair ``(i, j)``; names read "pixels of ..., frame of ...".

    Same naming as the pair artefacts (:mod:`mast3r_sfm_dpp.sfm.pairwise.artefact`).
    """

    ii: ViewGeometry
    """View i in pass i->j (head 1): i's points in camera i."""
    ji: ViewGeometry
    """View j in pass i->j (head 2): j's points in camera i."""
    jj: ViewGeometry
    """View j in pass j->i (head 1): j's points in camera j."""
    ij: ViewGeometry
    """View i in pass j->i (head 2): i's points in camera j."""


@dataclass(frozen=True)
class PairTokens:
    """Decoder token lists of both orders (the heads' inputs), e.g. for a training feature cache.

    Each list has ``dec_depth + 1`` float32 tensors ``[enc (N, E), block_1 (N, D), ...,
    block_{L-1}, dec_norm(block_L)]`` (see :meth:`backbone.model.MASt3R.decode`).
    """

    forward: tuple[list[torch.Tensor], list[torch.Tensor]]
    """Pass i->j: (branch 1 = view i, branch 2 = view j)."""
    backward: tuple[list[torch.Tensor], list[torch.Tensor]]
    """Pass j->i: (branch 1 = view j, branch 2 = view i)."""


@dataclass(frozen=True)
class PairResult:
    """Network outputs for one unordered pair ``(i, j)`` in both orders."""

    i: ImageId
    """First image id, as given in the pair list."""
    j: ImageId
    """Second image id."""
    logits: torch.Tensor | None
    """(2 orders, 2 heads, 2 classes) float32 DG logits: order 0 = i->j, 1 = j->i; head 0 = head3
    (branch 1), 1 = head4 (branch 2); class 1 = same surface. ``None`` without DG heads."""
    geometry: PairGeometry | None = None
    """The four views' 3D/descriptor outputs, only when asked for (``geometry``)."""
    tokens: PairTokens | None = None
    """Per-order head-input token lists, only when asked for (``tokens=True``)."""


@dataclass(frozen=True)
class _Call:
    """Outputs of one decoder call over ``rows`` (row indices of a chunk), on the compute device."""

    rows: list[int]
    logits: torch.Tensor | None  # (R, 2 heads, 2)
    lists: tuple[list[torch.Tensor], list[torch.Tensor]]  # branch lists, entries (R, N, C)
    shapes: tuple[tuple[int, int], tuple[int, int]]  # (H, W) of view 1 and view 2


class PairInference:
    """Batched "encode once, decode many" inference over image pairs.

    Args:
        model: the network; moved to ``device`` and put in evaluation mode (``model.eval()``) (in place).
        device: compute device; ``None`` picks :func:`default_device`.
        batch_size: images per encoder call and unordered pairs per decoder call (each pair gives
            two rows, one per order). Default 4.
        autocast_dtype: ``torch.bfloat16`` / ``torch.float16`` runs the encoder and decoders under
            autocast (the heads always run in float32); ``None`` (default) = float32 everywhere. Meant
            for CUDA; CPU bf16 autocast also works but is only faster on CPUs with bf16 units.
        output_device: where returned tensors live (default CPU); encodings stay on ``device``.
        progress: show tqdm progress bars (default True).
    """

    def __init__(self, model: MASt3R, device: str | torch.device | None = None, batch_size: int = 4,
                 autocast_dtype: torch.dtype | None = None, output_device: str | torch.device = "cpu",
                 progress: bool = True):
        self.device = torch.device(device) if device is not None else default_device()
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if autocast_dtype is not None and autocast_dtype not in AUTOCAST_DTYPES:
            raise ValueError(f"autocast_dtype must be one of {AUTOCAST_DTYPES} or None, got {autocast_dtype}")
        self.model = model.to(self.device).eval()
        self.batch_size = batch_size
        self.autocast_dtype = autocast_dtype
        self.output_device = torch.device(output_device)
        self.progress = progress
        self._encodings: dict[ImageId, ImageEncoding] = {}

    # ------------------------------------------------------------------ encodings
    @property
    def encodings(self) -> Mapping[ImageId, ImageEncoding]:
        """Read-only view of the cached encodings by image id (raw encoder tokens, e.g. for retrieval)."""
        return MappingProxyType(self._encodings)

    def forget(self, ids: Iterable[ImageId]) -> None:
        """Drop cached encodings (to free memory once an image's pairs are done)."""
        for key in ids:
            self._encodings.pop(key, None)

    def encode_images(self, images: Mapping[ImageId, Any]) -> None:
        """Encode images not encoded yet, batching equal shapes.

        ``images`` maps an id to a (1, 3, H, W) or (3, H, W) tensor in [-1, 1], or to an object with
        such an ``img`` attribute (e.g. :class:`backbone.preprocess.PreprocessedImage`).
        """
        todo = {key: _as_batch(value, key) for key, value in images.items() if key not in self._encodings}
        by_shape: dict[tuple[int, int], list[ImageId]] = {}
        for key, img in todo.items():
            by_shape.setdefault(tuple(img.shape[-2:]), []).append(key)
        with progress_bar(total=len(todo), enabled=self.progress, desc="encode", unit="img", leave=False) as bar:
            for shape, keys in by_shape.items():
                for start in range(0, len(keys), self.batch_size):
                    chunk = keys[start : start + self.batch_size]
                    tokens, pos = self._encode(torch.cat([todo[k] for k in chunk]))
                    for r, key in enumerate(chunk):  # copies made outside inference mode: ordinary tensors
                        self._encodings[key] = ImageEncoding(tokens[r].clone(), pos[r].clone(), shape)
                    bar.update(len(chunk))
        log.debug("encoded %d images (%d cached)", len(todo), len(self._encodings))

    @torch.inference_mode()
    def _encode(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        img = img.to(self.device, torch.float32)
        shape = torch.tensor([img.shape[-2:]] * img.shape[0])
        with self._autocast():
            tokens, pos = self.model.encode(img, shape)
        return tokens.float(), pos

    # ------------------------------------------------------------------ pairs
    def run_pairs(self, pairs: Sequence[tuple[ImageId, ImageId]],
                  geometry: bool | Callable[[torch.Tensor | None], bool] = False,
                  tokens: bool = False) -> list[PairResult]:
        """Results for ``pairs`` (unordered ``(i, j)``, both images encoded), in the given order.

        ``geometry=True`` also runs the 3D/descriptor heads on the four views (a callable decides per
        pair from its logits, see :meth:`iter_pairs`); ``tokens=True`` returns the head-input token
        lists. See :meth:`iter_pairs` to stream results instead.
        """
        results = {}
        for res in self.iter_pairs(pairs, geometry=geometry, tokens=tokens):
            results.setdefault((res.i, res.j), []).append(res)
        return [results[(i, j)].pop() for i, j in pairs]

    def iter_pairs(self, pairs: Iterable[tuple[ImageId, ImageId]],
                   geometry: bool | Callable[[torch.Tensor | None], bool] = False,
                   tokens: bool = False) -> Iterator[PairResult]:
        """Yield a :class:`PairResult` per pair as its batch completes (grouped by image shapes, so not
        necessarily in input order). Arguments as in :meth:`run_pairs`; ``geometry`` may also be a
        per-pair decision taking the pair's (2, 2, 2) logits (``None`` without DG heads), so that the
        3D/descriptor heads run only for, e.g., the pairs the classifier keeps."""
        pairs = list(pairs)
        groups: dict[tuple, list[tuple[ImageId, ImageId, bool]]] = {}
        for i, j in pairs:
            a, b = self._encoding(i), self._encoding(j)
            if i == j:
                raise ValueError(f"pair ({i!r}, {j!r}) pairs an image with itself")
            flip = a.shape > b.shape  # orient so that every pair of a group has the same (shape 1, shape 2)
            groups.setdefault((min(a.shape, b.shape), max(a.shape, b.shape)), []).append((i, j, flip))
        with progress_bar(total=len(pairs), enabled=self.progress, desc="pairs", unit="pair", leave=False) as bar:
            for members in groups.values():
                for start in range(0, len(members), self.batch_size):
                    chunk = members[start : start + self.batch_size]
                    yield from self._run_chunk(chunk, geometry, tokens)
                    bar.update(len(chunk))

    def _encoding(self, key: ImageId) -> ImageEncoding:
        try:
            return self._encodings[key]
        except KeyError:
            raise KeyError(f"image {key!r} has not been encoded; call encode_images first") from None

    def _run_chunk(self, chunk: list[tuple[ImageId, ImageId, bool]],
                   geometry: bool | Callable[[torch.Tensor | None], bool], tokens: bool) -> Iterator[PairResult]:
        """Pairs of one shape group. Row ``k`` is pass a->b of oriented pair ``k``, row ``n + k`` pass b->a."""
        n = len(chunk)
        oriented = [(j, i) if flip else (i, j) for i, j, flip in chunk]
        rows = oriented + [(b, a) for a, b in oriented]
        same_shape = self._encodings[rows[0][0]].shape == self._encodings[rows[0][1]].shape
        row_sets = [list(range(2 * n))] if same_shape else [list(range(n)), list(range(n, 2 * n))]
        calls = [self._decode(rows, r) for r in row_sets]
        at = {r: (call, p) for call in calls for p, r in enumerate(call.rows)}  # row -> (call, position)

        def pass_rows(k: int, flip: bool) -> tuple[int, int]:  # rows of passes i->j and j->i
            return (n + k, k) if flip else (k, n + k)

        logits = []
        for k, (_, _, flip) in enumerate(chunk):
            if calls[0].logits is None:
                logits.append(None)
                continue
            logits.append(self._export(torch.stack([at[r][0].logits[at[r][1]] for r in pass_rows(k, flip)])))
        wanted = [geometry(lg) if callable(geometry) else bool(geometry) for lg in logits]
        views: dict[int, tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]] = {}
        for call in calls:
            selected = [p for p, r in enumerate(call.rows) if wanted[r % n]]
            if selected:
                heads = self._heads_3d(call, selected)
                for q, p in enumerate(selected):
                    views[call.rows[p]] = tuple({name: self._export(t[q]) for name, t in h.items()} for h in heads)

        def lists(r: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
            call, p = at[r]
            return tuple([self._export(t[p]) for t in branch] for branch in call.lists)

        for k, (i, j, flip) in enumerate(chunk):
            ij, ji = pass_rows(k, flip)
            geo = None
            if wanted[k]:
                geo = PairGeometry(ii=ViewGeometry(**views[ij][0]), ji=ViewGeometry(**views[ij][1]),
                                   jj=ViewGeometry(**views[ji][0]), ij=ViewGeometry(**views[ji][1]))
            toks = PairTokens(forward=lists(ij), backward=lists(ji)) if tokens else None
            yield PairResult(i=i, j=j, logits=logits[k], geometry=geo, tokens=toks)

    @torch.inference_mode()
    def _decode(self, rows: list[tuple[ImageId, ImageId]], row_set: list[int]) -> _Call:
        """One decoder call (+ DG heads) over the ordered pairs ``rows[r]``, ``r`` in ``row_set``, which
        share the (view 1, view 2) shapes."""
        enc1 = [self._encodings[rows[r][0]] for r in row_set]
        enc2 = [self._encodings[rows[r][1]] for r in row_set]
        tok1, pos1 = torch.stack([e.tokens for e in enc1]), torch.stack([e.pos for e in enc1])
        tok2, pos2 = torch.stack([e.tokens for e in enc2]), torch.stack([e.pos for e in enc2])
        with self._autocast():
            list1, list2 = self.model.decode(tok1, pos1, tok2, pos2)
        logits = None
        if self.model.has_dg_heads:
            with self._no_autocast():  # heads in float32 (decode already returns float32 lists)
                logits = torch.stack(self.model.classify(list1, list2), dim=1)
        return _Call(row_set, logits, (list1, list2), (enc1[0].shape, enc2[0].shape))

    @torch.inference_mode()
    def _heads_3d(self, call: _Call, positions: list[int]) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """3D/descriptor heads of both branches on the rows ``positions`` of a decoder call."""
        index = torch.tensor(positions, device=self.device)
        every_row = positions == list(range(len(call.rows)))  # e.g. geometry for all pairs: no copy of the lists
        with self._no_autocast():
            return tuple(self.model.head_3d(b, call.lists[b - 1] if every_row else
                                            [t.index_select(0, index) for t in call.lists[b - 1]],
                                            call.shapes[b - 1]) for b in (1, 2))

    def _export(self, t: torch.Tensor) -> torch.Tensor:
        return t.to(self.output_device, copy=True)

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.autocast_dtype)

    def _no_autocast(self) -> contextlib.AbstractContextManager:
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, enabled=False)


def _as_batch(value: Any, key: ImageId) -> torch.Tensor:
    """An image (tensor or object with ``.img``) as a (1, 3, H, W) tensor."""
    img = getattr(value, "img", value)
    img = torch.as_tensor(img)
    if img.ndim == 3:
        img = img[None]
    if img.ndim != 4 or img.shape[:2] != (1, 3):
        raise ValueError(f"image {key!r}: expected a (1, 3, H, W) or (3, H, W) tensor, got {tuple(img.shape)}")
    return img

