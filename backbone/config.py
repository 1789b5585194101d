"""Typed configuration of the MASt3R network, the released configurations by name, and a
literal-only parser for the constructor strings stored in official checkpoints.

Official checkpoints keep their model as a string such as
``AsymmetricMASt3R(pos_embed='RoPE100', ..., dec_depth=12)`` in ``args.model``. The authors'
code passes that string to ``eval``; here it is parsed with :mod:`ast` and only literals are
accepted (strings, numbers, booleans, ``None``, tuples/lists of those, ``inf`` and ``-inf``).
"""
from __future__ import annotations

import ast
import math
import re
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

CONSTRUCTOR_NAMES = ("AsymmetricMASt3R", "AsymmetricCroCo3DStereo")


class ConfigError(ValueError):
    """A constructor string or keyword set that does not describe a supported model."""


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of MASt3R (+ optional Doppelgangers++ heads).

    Defaults are the released ViT-L/512 configuration.
    """

    enc_embed_dim: int = 1024
    """Encoder width. The Doppelgangers++ heads hard-code 1024."""
    enc_depth: int = 24
    """Number of encoder blocks."""
    enc_num_heads: int = 16
    """Encoder attention heads."""
    dec_embed_dim: int = 768
    """Decoder width (both decoders)."""
    dec_depth: int = 12
    """Number of blocks per decoder; must be > 9 (DPT hooks)."""
    dec_num_heads: int = 12
    """Decoder attention heads."""
    patch_size: int = 16
    """Patch size in pixels."""
    mlp_ratio: float = 4.0
    """Hidden width factor of the transformer MLPs."""
    rope_base: float = 100.0
    """Base frequency of the 2D rotary embedding (``pos_embed='RoPE100'``)."""
    desc_dim: int = 24
    """Local descriptor dimension (``output_mode='pts3d+desc24'``)."""
    two_confs: bool = True
    """Separate descriptor confidence channel in the local-feature head."""
    depth_mode: tuple = ("exp", -math.inf, math.inf)
    """Activation of the point maps (only unbounded 'exp' is supported)."""
    conf_mode: tuple = ("exp", 1, math.inf)
    """Activation of the 3D confidence: ``vmin + exp(x)``."""
    desc_conf_mode: tuple | None = ("exp", 0, math.inf)
    """Activation of the descriptor confidence; ``None`` falls back to ``conf_mode``."""
    add_dg_pred_head: bool = False
    """Whether the Doppelgangers++ classifier heads ``head3``/``head4`` exist."""
    norm_im2_in_dec: bool = True
    """LayerNorm on the other branch's tokens in cross-attention."""
    img_size: tuple = (512, 512)
    """Training image size (informational; any multiple of 16 works)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            kind = _FIELD_TYPES[f.name]
            ok = (isinstance(value, kind) and not (kind is int and isinstance(value, bool))) or (
                f.name == "desc_conf_mode" and value is None) or (kind is float and isinstance(value, int)
                                                                  and not isinstance(value, bool))
            if not ok:
                raise ConfigError(f"{f.name}={value!r} must be of type {kind.__name__}")
        if self.dec_depth <= 9:
            raise ConfigError(f"dec_depth must be > 9 for the DPT head, got {self.dec_depth}")
        for name in ("enc", "dec"):
            dim, heads = getattr(self, f"{name}_embed_dim"), getattr(self, f"{name}_num_heads")
            if dim % heads or (dim // heads) % 4:
                raise ConfigError(f"{name}_embed_dim={dim} / {name}_num_heads={heads} "
                                  "must give a head size divisible by 4 (2D RoPE)")
        if self.add_dg_pred_head and self.enc_embed_dim != 1024:
            raise ConfigError("the Doppelgangers++ heads require enc_embed_dim=1024")
        for mode in (self.depth_mode, self.conf_mode) + ((self.desc_conf_mode,) if self.desc_conf_mode else ()):
            if mode[0] != "exp":
                raise ConfigError(f"only 'exp' activations are supported, got {mode!r}")
        if self.depth_mode[1:] != (-math.inf, math.inf):
            raise ConfigError(f"only unbounded depth_mode is supported, got {self.depth_mode!r}")

    @property
    def hooks(self) -> tuple[int, int, int, int]:
        """Indices into the per-branch token list used by the DPT and DG heads."""
        L = self.dec_depth
        return (0, L * 2 // 4, L * 3 // 4, L)

    @property
    def effective_desc_conf_mode(self) -> tuple:
        return self.desc_conf_mode if self.desc_conf_mode is not None else self.conf_mode

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def with_(self, **changes: Any) -> ModelConfig:
        return replace(self, **changes)

    # ------------------------------------------------------------------ constructor strings
    @classmethod
    def from_constructor_kwargs(cls, kwargs: dict[str, Any]) -> ModelConfig:
        """Map the keyword arguments of the official constructor to a config.

        Keywords that only matter to training or to the official landscape machinery
        (``freeze``, ``landscape_only``, ``patch_embed_cls``, ``mask_ratio``, ...) are accepted
        and ignored: they do not change the weights or the inference numbers.
        """
        own = {f.name for f in fields(cls)}
        out: dict[str, Any] = {}
        for key, value in kwargs.items():
            if key in own:
                out[key] = tuple(value) if isinstance(value, list) else value
            elif key == "pos_embed":
                m = re.fullmatch(r"RoPE(\d+(?:\.\d*)?)", str(value))
                if not m:
                    raise ConfigError(f"unsupported pos_embed={value!r} (only 'RoPE<base>' is implemented)")
                out["rope_base"] = float(m.group(1))
            elif key == "output_mode":
                m = re.fullmatch(r"pts3d\+desc(\d+)", str(value))
                if not m:
                    raise ConfigError(f"unsupported output_mode={value!r} (expected 'pts3d+desc<D>')")
                out["desc_dim"] = int(m.group(1))
            elif key == "head_type":
                if value != "catmlp+dpt":
                    raise ConfigError(f"unsupported head_type={value!r} (only 'catmlp+dpt')")
            elif key == "head_type_dg":
                if value != "transformer":
                    raise ConfigError(f"unsupported head_type_dg={value!r} (only 'transformer')")
            elif key == "output_mode_dg":
                if value != "dg_score":
                    raise ConfigError(f"unsupported output_mode_dg={value!r}")
            elif key == "desc_mode":
                if value != "norm":
                    raise ConfigError(f"unsupported desc_mode={value!r} (only 'norm')")
            elif key in _IGNORED_KWARGS:
                continue
            else:
                raise ConfigError(f"unknown constructor keyword {key!r}")
        if "desc_conf_mode" not in kwargs:
            out["desc_conf_mode"] = None
        return cls(**out)

    @classmethod
    def from_constructor_string(cls, text: str) -> ModelConfig:
        """Parse an official ``AsymmetricMASt3R(...)`` string (never evaluated)."""
        name, kwargs = parse_constructor_string(text)
        if name != "AsymmetricMASt3R":
            raise ConfigError(f"checkpoint describes a {name} model, not AsymmetricMASt3R (a DUSt3R/CroCo checkpoint?)")
        return cls.from_constructor_kwargs(kwargs)

    def to_constructor_string(self) -> str:
        """The official constructor string for this config (what checkpoints we write store)."""
        parts = [
            f"pos_embed='RoPE{_num(self.rope_base)}'",
            "patch_embed_cls='ManyAR_PatchEmbed'",
            f"img_size={tuple(self.img_size)!r}",
            "head_type='catmlp+dpt'",
        ]
        if self.add_dg_pred_head:
            parts.append("head_type_dg='transformer'")
        parts.append(f"output_mode='pts3d+desc{self.desc_dim}'")
        if self.add_dg_pred_head:
            parts.append("output_mode_dg='dg_score'")
        parts += [f"depth_mode={_mode(self.depth_mode)}", f"conf_mode={_mode(self.conf_mode)}"]
        for key in ("enc_embed_dim", "enc_depth", "enc_num_heads", "dec_embed_dim", "dec_depth", "dec_num_heads"):
            parts.append(f"{key}={getattr(self, key)}")
        if self.patch_size != 16:
            parts.append(f"patch_size={self.patch_size}")
        if self.mlp_ratio != 4.0:
            parts.append(f"mlp_ratio={self.mlp_ratio!r}")
        parts.append(f"two_confs={self.two_confs}")
        if self.desc_conf_mode is not None:
            parts.append(f"desc_conf_mode={_mode(self.desc_conf_mode)}")
        if self.add_dg_pred_head:
            parts.append("add_dg_pred_head=True")
        return "AsymmetricMASt3R(" + ", ".join(parts) + ")"


_FIELD_TYPES = {
    "enc_embed_dim": int, "enc_depth": int, "enc_num_heads": int, "dec_embed_dim": int, "dec_depth": int,
    "dec_num_heads": int, "patch_size": int, "mlp_ratio": float, "rope_base": float, "desc_dim": int,
    "two_confs": bool, "depth_mode": tuple, "conf_mode": tuple, "desc_conf_mode": tuple, "add_dg_pred_head": bool,
    "norm_im2_in_dec": bool, "img_size": tuple,
}

_IGNORED_KWARGS = {"freeze", "landscape_only", "patch_embed_cls", "mask_ratio", "img_size_dg"}


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(x)


def _mode(mode: tuple) -> str:
    def lit(v: Any) -> str:
        if isinstance(v, float) and math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)

    return "(" + ", ".join(lit(v) for v in mode) + ")"


# ---------------------------------------------------------------------- literal-only parser
def _literal(node: ast.AST, source: str) -> Any:
    if isinstance(node, ast.Constant) and isinstance(node.value, (str, int, float, bool, type(None))):
        return node.value
    if isinstance(node, ast.Name):
        if node.id == "inf":
            return math.inf
        raise ConfigError(f"name {node.id!r} is not allowed in a constructor string (only the literal 'inf')")
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        value = _literal(node.operand, source)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"unary sign applied to a non-number: {ast.get_source_segment(source, node)!r}")
        return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, (ast.Tuple, ast.List)):
        items = [_literal(elt, source) for elt in node.elts]
        return tuple(items) if isinstance(node, ast.Tuple) else items
    raise ConfigError(
        f"only literals are allowed in a constructor string; refused {type(node).__name__}: "
        f"{ast.get_source_segment(source, node)!r}"
    )


def parse_constructor_string(text: str) -> tuple[str, dict[str, Any]]:
    """Parse ``Name(key=literal, ...)`` without evaluating anything.

    Returns the constructor name and its keyword arguments. Positional arguments, ``**kw``,
    attribute access, calls inside arguments, names other than ``inf`` and operators other than
    a unary sign are rejected with :class:`ConfigError`.
    """
    if not isinstance(text, str):
        raise ConfigError(f"constructor must be a string, got {type(text).__name__}")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ConfigError(f"constructor string is not valid syntax: {exc.msg}") from None
    call = tree.body
    if not isinstance(call, ast.Call) or not isinstance(call.func, ast.Name):
        raise ConfigError("constructor string must be a single call Name(...) of a plain name")
    if call.func.id not in CONSTRUCTOR_NAMES:
        raise ConfigError(f"unknown model class {call.func.id!r}; expected one of {CONSTRUCTOR_NAMES}")
    if call.args:
        raise ConfigError("positional arguments are not allowed in a constructor string")
    kwargs: dict[str, Any] = {}
    for kw in call.keywords:
        if kw.arg is None:
            raise ConfigError("'**' expansion is not allowed in a constructor string")
        if kw.arg in kwargs:
            raise ConfigError(f"keyword {kw.arg!r} given twice")
        kwargs[kw.arg] = _literal(kw.value, text.strip())
    return call.func.id, kwargs


# ---------------------------------------------------------------------- released configurations
MAST3R_VITL_512 = ModelConfig()
"""MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric (no classifier heads)."""

DGPP_VITL_512 = ModelConfig(add_dg_pred_head=True)
"""Doppelgangers++ checkpoint-dg+visym / checkpoint-dg: MASt3R ViT-L/512 + head3/head4."""

NAMED_CONFIGS: dict[str, ModelConfig] = {
    "mast3r_vitl_512": MAST3R_VITL_512,
    "dgpp_vitl_512": DGPP_VITL_512,
}


def named_config(name: str) -> ModelConfig:
    """A released configuration by name (see :data:`NAMED_CONFIGS`)."""
    try:
        return NAMED_CONFIGS[name]
    except KeyError:
        raise ConfigError(f"unknown configuration {name!r}; known: {sorted(NAMED_CONFIGS)}") from None
