"""What a training run of the classifier heads depends on: :class:`TrainConfig` (``train_config.json``)."""
from __future__ import annotations

import warnings
from dataclasses import InitVar, asdict, dataclass, field, fields
from typing import Literal, get_args

from backbone.preprocess import Frontend, PreprocessConfig
from mast3r_sfm_dpp.classifier.augment import AugmentConfig
from mast3r_sfm_dpp.core.checks import check_batch_size, check_finite, check_int
from mast3r_sfm_dpp.core.device import resolve_device
from mast3r_sfm_dpp.core.errors import UserError

Loss = Literal["ce", "focal"]
LOSSES = get_args(Loss)
CacheDtype = Literal["float32", "float16"]


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (written to ``train_config.json``)."""

    data: list[str]
    """Pair files (``.npy`` / ``.csv``, see :mod:`mast3r_sfm_dpp.classifier.datasets`), pooled for training."""
    out_dir: str
    """Run folder (config, checkpoints, logs)."""
    image_roots: list[str] = field(default_factory=list)
    """Image folders: none (each pair file's folder), one for all, or one per pair file."""
    weights: str = "mast3r"
    """Weights to start from: 'mast3r' (plain MASt3R, fresh heads), 'dgpp' (fine-tune the released heads), the
    other known names or a checkpoint path; known names are downloaded into the cache on first use."""
    reinit_heads: bool = False
    """Start from freshly initialised heads even if the weights have some."""
    epochs: int = 5
    """Number of epochs (the paper's 5)."""
    batch_size: int = 8
    """Pairs per optimiser step (each pair gives 4 predictions)."""
    lr: float = 1e-4
    """Adam learning rate (constant)."""
    loss: Loss = "ce"
    """'ce' (cross-entropy, the paper) or 'focal' (the focal loss of the authors' code)."""
    focal_gamma: float = 2.0
    """Focusing parameter of the focal loss ``-(1 - p_t)^gamma log p_t``."""
    seed: int = 0
    """Seed of head initialisation, shuffling, augmentations and dropout."""
    frontend: Frontend = "loader"
    """Image front-end, see :class:`backbone.preprocess.PreprocessConfig`."""
    size: int = 512
    """Network image size (long side)."""
    random_crop: bool = False
    """Augmentation: random crop among the 512-wide training aspect ratios (:class:`AugmentConfig`)."""
    color_jitter: bool = False
    """Augmentation: colour jitter (:class:`AugmentConfig`)."""
    cache_dir: str | None = None
    """Cache the frozen backbone's features per pair in this folder (later epochs cost only the heads; not with
    augmentations); None = no cache."""
    cache_dtype: CacheDtype = "float32"
    """Precision of the cached features: 'float32' (exact) or 'float16' (half the disk)."""
    device: str | None = None
    """Compute device: 'cuda', 'mps', 'cpu' or None (CUDA, then MPS, then CPU)."""
    amp: InitVar[bool | None] = None
    """Deprecated (earlier releases' switch, kept for one release): ``amp=False`` is ``autocast=None``."""
    autocast: Literal["bf16", "fp16"] | None = "bf16"
    """On CUDA, the autocast dtype of the frozen backbone: 'bf16' (fp16 on a GPU without bf16) or 'fp16'; None
    runs it in float32. The heads always train in float32; ignored off CUDA."""
    num_workers: int = 0
    """DataLoader worker processes (image decoding, cache reads)."""
    resume: bool = False
    """Continue the run in the run folder from its checkpoint-last.pth (without it, an existing one is an
    error)."""

    def __post_init__(self, amp: bool | None) -> None:
        if amp is not None:
            warnings.warn("TrainConfig(amp=...) is deprecated: autocast=None trains in float32", DeprecationWarning,
                          stacklevel=3)
            if not amp:
                object.__setattr__(self, "autocast", None)
        if not self.data:
            raise UserError("no pair files given (--data)")
        if self.loss not in LOSSES:
            raise UserError(f"unknown loss {self.loss!r}; choose from {', '.join(LOSSES)}")
        if self.cache_dtype not in get_args(CacheDtype):
            raise UserError(f"cache_dtype must be 'float32' or 'float16', got {self.cache_dtype!r}")
        if self.autocast not in ("bf16", "fp16", None):
            raise UserError(f"autocast must be 'bf16', 'fp16' or None, got {self.autocast!r}")
        check_int("epochs", "passes over the training pairs", self.epochs, 1, 10**6)
        check_batch_size(self.batch_size)
        check_finite("lr", "Adam learning rate", self.lr, 1e-12, 10.0)
        check_finite("focal_gamma", "focal loss exponent", self.focal_gamma, 0.0, 100.0)
        check_int("num_workers", "data loader worker processes", self.num_workers, 0, 1024)
        resolve_device(self.device)
        if self.cache_dir and self.augment.enabled:
            raise UserError("the feature cache cannot be combined with augmentations (random crop / colour "
                            "jitter change the features every epoch); drop --cache-dir or the augmentations")
        _ = self.preprocess  # validates front-end and size

    @property
    def preprocess(self) -> PreprocessConfig:
        return PreprocessConfig(frontend=self.frontend, size=self.size)

    @property
    def augment(self) -> AugmentConfig:
        return AugmentConfig(random_crop=self.random_crop, color_jitter=self.color_jitter)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        """The configuration of a ``train_config.json`` (also one of an earlier release, see :func:`current`)."""
        values = current(values)
        return cls(**{k: v for k, v in values.items() if k in {f.name for f in fields(cls)}})


def current(values: dict) -> dict:
    """A saved configuration in the current field names: ``amp: false`` of earlier releases is ``autocast: null``."""
    values = dict(values)
    if values.pop("amp", True) is False:
        values["autocast"] = None
    return values
