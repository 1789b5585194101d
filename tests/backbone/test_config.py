"""ModelConfig validation: wrongly typed or unsupported constructor values are rejected."""
import pytest

from backbone.config import DGPP_VITL_512, ConfigError, ModelConfig


@pytest.mark.parametrize("bad", ["enc_depth='1'", "enc_depth=1.5", "conf_mode=5", "two_confs=1",
                                 "dec_depth=9", "enc_num_heads=5", "depth_mode=('exp', 0, inf)",
                                 "pos_embed='cosine'", "output_mode='pts3d'"])
def test_bad_values_rejected(bad):
    with pytest.raises(ConfigError):
        ModelConfig.from_constructor_string(f"AsymmetricMASt3R({bad})")


def test_hooks_follow_dec_depth():
    assert DGPP_VITL_512.hooks == (0, 6, 9, 12)
    assert ModelConfig(dec_depth=10).hooks == (0, 5, 7, 10)
    assert ModelConfig(dec_depth=11).hooks == (0, 5, 8, 11)
