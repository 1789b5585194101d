"""The literal-only constructor-string parser against the strings of the reference README §2."""
from __future__ import annotations

import argparse
import math

import pytest
import torch

from backbone.config import ConfigError, ModelConfig, parse_constructor_string

FULL = ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
        "head_type='catmlp+dpt', head_type_dg='transformer', output_mode='pts3d+desc24', output_mode_dg='dg_score', "
        "depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), enc_embed_dim=1024, enc_depth=24, "
        "enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12, two_confs=True, "
        "desc_conf_mode=('exp', 0, inf), add_dg_pred_head=True)")
FREEZE = ", freeze=['mask','encoder','decoder','head'])"
FULL_FROZEN = FULL[:-1] + FREEZE
FIXTURE = ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
           "head_type='catmlp+dpt', head_type_dg='transformer', output_mode='pts3d+desc4', output_mode_dg='dg_score', "
           "depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), enc_embed_dim=1024, enc_depth=1, "
           "enc_num_heads=16, dec_embed_dim=64, dec_depth=10, dec_num_heads=4, two_confs=True, "
           "desc_conf_mode=('exp', 0, inf), add_dg_pred_head=True, freeze=['mask','encoder','decoder','head'])")
# First-stage MASt3R style: no DG keywords, no desc_conf_mode.
PLAIN = ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
         "head_type='catmlp+dpt', output_mode='pts3d+desc24', depth_mode=('exp', -inf, inf), "
         "conf_mode=('exp', 1, inf), enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, "
         "dec_depth=12, dec_num_heads=12, two_confs=True)")

EXPECTED_FULL = dict(enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12,
                     dec_num_heads=12, desc_dim=24, rope_base=100.0, two_confs=True, add_dg_pred_head=True,
                     depth_mode=("exp", -math.inf, math.inf), conf_mode=("exp", 1, math.inf),
                     desc_conf_mode=("exp", 0, math.inf), img_size=(512, 512), patch_size=16)
EXPECTED_FIXTURE = {**EXPECTED_FULL, "enc_depth": 1, "dec_embed_dim": 64, "dec_depth": 10, "dec_num_heads": 4,
                    "desc_dim": 4}
EXPECTED_PLAIN = {**EXPECTED_FULL, "add_dg_pred_head": False, "desc_conf_mode": None}


def _assert_fields(config: ModelConfig, expected: dict) -> None:
    got = {k: getattr(config, k) for k in expected}
    assert got == expected


@pytest.mark.parametrize("text, expected", [
    (FULL, EXPECTED_FULL), (FULL_FROZEN, EXPECTED_FULL), (FIXTURE, EXPECTED_FIXTURE), (PLAIN, EXPECTED_PLAIN),
    (FULL[:-1] + ", freeze='encoder')", EXPECTED_FULL),
])
def test_reference_strings_parse_to_expected_fields(text, expected):
    _assert_fields(ModelConfig.from_constructor_string(text), expected)


def test_plain_string_falls_back_to_conf_mode_for_descriptor_confidence():
    config = ModelConfig.from_constructor_string(PLAIN)
    assert config.desc_conf_mode is None
    assert config.effective_desc_conf_mode == ("exp", 1, math.inf)


def test_double_quotes_and_odd_whitespace():
    text = ("\n  AsymmetricMASt3R (\n\tpos_embed = \"RoPE100\" ,patch_embed_cls=\"ManyAR_PatchEmbed\","
            "img_size=( 512,512 ),"
            "head_type=\"catmlp+dpt\",  head_type_dg=\"transformer\",\toutput_mode=\"pts3d+desc24\",\n"
            "output_mode_dg='dg_score', depth_mode=( 'exp' , - inf , inf ), conf_mode=(\"exp\",1,inf),"
            "enc_embed_dim=1024,enc_depth=24,enc_num_heads=16,dec_embed_dim=768,dec_depth=12,dec_num_heads=12,"
            "two_confs=True,desc_conf_mode=('exp',0,inf),add_dg_pred_head=True,"
            "freeze=[ \"mask\" , 'encoder','decoder','head' ] )  \n")
    _assert_fields(ModelConfig.from_constructor_string(text), EXPECTED_FULL)


def test_generic_literals_are_returned_as_written():
    name, kwargs = parse_constructor_string(
        "AsymmetricMASt3R(a=None, b=-2.5, c=+3, d=[1, (2, 'x')], e=False, f=-inf)")
    assert name == "AsymmetricMASt3R"
    assert kwargs == {"a": None, "b": -2.5, "c": 3, "d": [1, (2, "x")], "e": False, "f": -math.inf}


def test_tiny_checkpoint_string(tiny_checkpoint):
    # Read the file directly (independently of backbone.checkpoint) to get the stored string.
    with torch.serialization.safe_globals([argparse.Namespace]):
        text = torch.load(tiny_checkpoint, map_location="cpu", weights_only=True)["args"].model
    assert text == FIXTURE
    _assert_fields(ModelConfig.from_constructor_string(text), EXPECTED_FIXTURE)


def test_to_constructor_string_writes_the_reference_form():
    assert ModelConfig(**EXPECTED_FULL).to_constructor_string() == FULL


@pytest.mark.parametrize("text", [FULL, FULL_FROZEN, FIXTURE, PLAIN])
def test_to_constructor_string_round_trips(text):
    config = ModelConfig.from_constructor_string(text)
    assert ModelConfig.from_constructor_string(config.to_constructor_string()) == config


@pytest.mark.parametrize("config", [
    ModelConfig(rope_base=12.5, patch_size=8, mlp_ratio=2.0, img_size=(224, 224), two_confs=False,
                conf_mode=("exp", 0.5, math.inf), desc_conf_mode=None, desc_dim=16),
    ModelConfig(add_dg_pred_head=True, dec_depth=10, dec_embed_dim=64, dec_num_heads=4, enc_depth=2),
])
def test_unusual_configs_round_trip(config):
    assert ModelConfig.from_constructor_string(config.to_constructor_string()) == config


def _with(value: str) -> str:
    return f"AsymmetricMASt3R(enc_depth=1, pos_embed={value}, dec_depth=10)"


@pytest.mark.parametrize("text", [
    _with("__import__('os').system('x')"),  # call
    _with("open('f')"),  # call as a value
    _with("os.path"),  # attribute access
    _with("'RoPE100'.upper"),  # attribute access on a literal
    _with("[1, 2][0]"),  # subscript
    _with("x[0]"),
    _with("nan"), _with("True_"), _with("os"), _with("Inf"),  # names other than inf
    _with("1 + 2"), _with("'RoPE' + '100'"), _with("2 ** 10"),  # binary operators
    _with("not True"), _with("~1"), _with("-'x'"), _with("-True"), _with("-(1, 2)"),  # other unary uses
    _with("lambda: 0"),
    _with("f'RoPE{100}'"),  # f-string
    _with("{'a': 1}"), _with("{1, 2}"),  # dict / set displays
    _with("[i for i in range(3)]"), _with("(i for i in ())"),  # comprehension / generator
    _with("(x := 1)"),  # assignment expression
    _with("1 if True else 2"),
    "AsymmetricMASt3R(**{'enc_depth': 1})",  # ** expansion
    "AsymmetricMASt3R(1, enc_depth=1)",  # positional
    "AsymmetricMASt3R(*[1])",  # starred
    "AsymmetricMASt3R(enc_depth=1, enc_depth=2)",  # repeated keyword
    "Evil(enc_depth=1)",  # another class
    "os.system('x')",  # attribute call
    "AsymmetricMASt3R(enc_depth=1)(dec_depth=10)",  # call of a call
    "AsymmetricMASt3R",  # not a call
    "'AsymmetricMASt3R(enc_depth=1)'",
    "[AsymmetricMASt3R(enc_depth=1)]",
    "AsymmetricMASt3R(enc_depth=1); import os",  # statements
    "AsymmetricMASt3R(enc_depth=1",  # syntax error
    "",
    _with("(" * 300 + "1" + ")" * 300),  # deep nesting
])
def test_hostile_strings_are_rejected(text):
    with pytest.raises(ConfigError):
        parse_constructor_string(text)


@pytest.mark.parametrize("text", [
    "AsymmetricCroCo3DStereo(enc_depth=1)",  # a DUSt3R model
    FULL[:-1] + ", pos_embed2='x')",  # unknown keyword
    FULL.replace("'RoPE100'", "'cosine'"),
    FULL.replace("'pts3d+desc24'", "'pts3d'"),
    FULL.replace("dec_depth=12", "dec_depth=9"),  # DPT hooks need > 9 blocks
])
def test_unsupported_models_are_rejected(text):
    with pytest.raises(ConfigError):
        ModelConfig.from_constructor_string(text)


def test_non_string_is_rejected():
    with pytest.raises(ConfigError):
        parse_constructor_string(b"AsymmetricMASt3R()")
