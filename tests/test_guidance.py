"""Guidance components: the table, selection per config, assembly and its errors."""

import numpy as np
import pytest

from hafmat_jax import config, guidance
from hafmat_jax.errors import InputError


def test_component_table_matches_the_paper():
    assert list(guidance.COMPONENTS) == [
        "image",
        "pnor",
        "densepose",
        "hm_normal",
        "hm_diffuse",
        "hm_roughness",
        "hm_specular",
        "hm_sss",
        "afhr_normal",
        "afhr_diffuse",
        "afhr_roughness",
        "afhr_specular",
    ]
    assert sum(guidance.COMPONENTS.values()) == 26
    assert set(guidance.ENCODINGS) == set(guidance.COMPONENTS)
    assert len(guidance.HM_COMPONENTS) == 5 and len(guidance.AFHR_COMPONENTS) == 4


@pytest.mark.parametrize(
    ("ablation", "expected"),
    [
        ("full", tuple(guidance.COMPONENTS)),
        ("wo_guid", ()),
        ("wo_pguid", ("image",)),
        ("wo_hm", ("image", "pnor", "densepose", *guidance.AFHR_COMPONENTS)),
        ("wo_afhr", ("image", "pnor", "densepose", *guidance.HM_COMPONENTS)),
        ("wo_maffm", tuple(guidance.COMPONENTS)),
        ("wo_dino", tuple(guidance.COMPONENTS)),
    ],
)
def test_components_for_each_ablation(ablation, expected):
    cfg = config.ablation(config.preset("tiny"), ablation)
    assert guidance.components_for(cfg) == expected


def test_path_in_view():
    assert guidance.path_in_view("image") == "image.png"
    assert guidance.path_in_view("pnor") == "guidance/pnor.png"
    assert guidance.path_in_view("afhr_specular") == "guidance/afhr_specular.png"
    with pytest.raises(InputError, match="'mask'"):
        guidance.path_in_view("mask")


def _inputs(batch=2, size=(4, 6)):
    rng = np.random.default_rng(0)
    return {
        name: rng.random((batch, *size, channels)).astype(np.float32)
        for name, channels in guidance.COMPONENTS.items()
    }


def test_assemble_concatenates_in_component_order():
    inputs = _inputs()
    # Asked in a scrambled order: assembly still follows COMPONENTS order.
    stacked = np.asarray(guidance.assemble(inputs, ["hm_sss", "image", "densepose"]))
    assert stacked.shape == (2, 4, 6, 7)
    np.testing.assert_array_equal(stacked[..., 0:3], inputs["image"])
    np.testing.assert_array_equal(stacked[..., 3:6], inputs["densepose"])
    np.testing.assert_array_equal(stacked[..., 6:7], inputs["hm_sss"])
    everything = guidance.assemble(inputs, guidance.COMPONENTS)
    assert everything.shape == (2, 4, 6, 26)


def test_assemble_names_a_missing_component():
    inputs = _inputs()
    del inputs["afhr_diffuse"]
    with pytest.raises(InputError, match="missing guidance component 'afhr_diffuse'"):
        guidance.assemble(inputs, guidance.COMPONENTS)


def test_assemble_names_a_component_with_wrong_channels():
    inputs = _inputs()
    inputs["pnor"] = inputs["pnor"][..., :2]
    with pytest.raises(InputError, match=r"inputs\['pnor'\].*\[B, H, W, 3\]"):
        guidance.assemble(inputs, guidance.COMPONENTS)


def test_assemble_names_a_component_with_wrong_size():
    inputs = _inputs()
    inputs["hm_roughness"] = inputs["hm_roughness"][:, :2]
    with pytest.raises(InputError, match=r"inputs\['hm_roughness'\].*differs from 'image'"):
        guidance.assemble(inputs, guidance.COMPONENTS)


def test_unknown_component_is_rejected_with_the_valid_names():
    with pytest.raises(InputError, match=r"unknown guidance component 'depth'.*image, pnor"):
        guidance.assemble(_inputs(), ["image", "depth"])
