"""ModelConfig: presets, ablations, validation, JSON round trip, static under jit."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import pytest

from hafmat_jax import config, dinov2, guidance
from hafmat_jax.errors import InputError


def test_paper_preset_matches_the_paper():
    cfg = config.preset("paper")
    assert cfg.widths == (64, 128, 128, 128, 512, 512, 1024, 1024)
    assert cfg.resolution == 512 and cfg.gn_groups == 32 and cfg.heads == 8
    assert cfg.use_guidance and cfg.use_maffm and cfg.use_dino
    assert cfg.dino == dinov2.VITB14 and cfg.dino_resolution == 518
    assert cfg.components == tuple(guidance.COMPONENTS)


def test_small_and_tiny_presets():
    small = config.preset("small")
    assert small.widths == (8, 16, 16, 16, 64, 64, 128, 128) and small.resolution == 256
    assert not small.use_dino and small.dino is None
    with_dino = config.preset("small", with_dino=True)
    assert with_dino.use_dino and with_dino.dino == dinov2.VITB14
    assert with_dino.dino_resolution % 14 == 0
    tiny = config.preset("tiny")
    assert tiny.resolution == 128 and tiny.dino.depth == 2
    assert not config.preset("tiny", with_dino=False).use_dino
    assert not config.preset("paper", with_dino=False).use_dino


@pytest.mark.parametrize("preset", config.PRESETS)
def test_ablations_edit_only_what_they_name(preset):
    base = config.preset(preset)
    assert config.ablation(base, "full") == base
    wo_guid = config.ablation(base, "wo_guid")
    assert not wo_guid.use_guidance and wo_guid.components == ()
    assert config.ablation(base, "wo_pguid").components == ("image",)
    assert not config.ablation(base, "wo_maffm").use_maffm
    wo_dino = config.ablation(base, "wo_dino")
    assert not wo_dino.use_dino and wo_dino.widths == base.widths
    assert not any(c.startswith("hm_") for c in config.ablation(base, "wo_hm").components)
    assert not any(c.startswith("afhr_") for c in config.ablation(base, "wo_afhr").components)
    for name in config.ABLATIONS[1:]:
        ablated = config.ablation(base, name)
        assert ablated.name == f"{preset}+{name}"
        assert ablated.widths == base.widths and ablated.resolution == base.resolution


@pytest.mark.parametrize("preset", config.PRESETS)
@pytest.mark.parametrize("ablation", config.VARIANTS)
def test_dict_round_trip_is_exact_through_json(preset, ablation):
    cfg = config.ablation(config.preset(preset), ablation)
    cfg = dataclasses.replace(cfg, remat=ablation == "wo_hm")
    data = json.loads(json.dumps(config.to_dict(cfg)))
    back = config.from_dict(data)
    assert back == cfg and hash(back) == hash(cfg)
    assert isinstance(back.widths, tuple) and isinstance(back.components, tuple)


def test_unknown_names_are_rejected_with_the_valid_ones():
    with pytest.raises(InputError, match=r"unknown preset 'huge'.*paper, small, tiny"):
        config.preset("huge")
    with pytest.raises(InputError, match=r"unknown ablation 'wo_vgg'.*full, wo_guid"):
        config.ablation(config.preset("tiny"), "wo_vgg")
    with pytest.raises(InputError, match="unknown field"):
        config.from_dict({**config.to_dict(config.preset("tiny")), "colour": "red"})


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"resolution": 200}, "resolution: 200 is not a positive multiple of 128"),
        ({"widths": (8, 8, 8)}, "widths"),
        ({"heads": 3}, "heads: 3 does not divide the deep width 16"),
        ({"widths": (8, 8, 8, 8, 48, 16, 16, 16)}, "not divisible by its 32 GroupNorm groups"),
        ({"dino_resolution": 50}, "dino_resolution"),
        ({"components": ("image", "depth")}, "unknown guidance component 'depth'"),
        ({"components": ()}, "at least one component"),
        ({"dino": None}, "use_dino needs a DinoConfig"),
    ],
)
def test_validation(change, message):
    with pytest.raises(InputError, match=message):
        dataclasses.replace(config.preset("tiny"), **change)


def test_config_is_hashable_and_static_under_jit():
    cfg = config.preset("tiny")
    assert hash(cfg) == hash(config.preset("tiny"))
    traces = []

    def width_times(x, cfg):
        traces.append(cfg.name)
        return x * cfg.widths[-1]

    width_times = jax.jit(width_times, static_argnames="cfg")
    assert float(width_times(jnp.float32(2), cfg=cfg)) == 32.0
    width_times(jnp.float32(3), cfg=config.preset("tiny"))  # equal config: no retrace
    assert traces == ["tiny"]


def test_eq8_residual_variant():
    base = config.preset("tiny")
    assert not base.deep_residual  # eq. 8 as printed is the default
    variant = config.ablation(base, "eq8_residual")
    assert variant.deep_residual and variant.name == "tiny+eq8_residual"
    assert dataclasses.replace(variant, name=base.name, deep_residual=False) == base
    assert "eq8_residual" in config.VARIANTS and "eq8_residual" not in config.ABLATIONS
    assert set(config.ABLATION_LABELS) == set(config.VARIANTS)
    assert config.ABLATION_LABELS["eq8_residual"] == "eq. 8 + residual"
    assert config.from_dict(config.to_dict(variant)) == variant
    old = {k: v for k, v in config.to_dict(base).items() if k != "deep_residual"}
    assert config.from_dict(old) == base  # configs saved before the field existed still load
