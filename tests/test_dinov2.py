"""hafmat_jax.dinov2 and its converters (hafmat_jax.convert) against transformers' Dinov2Model.

The small fixture model (dim 32, 2 blocks, 4 heads, a 4x4 base grid) is run at 56x56 (no
interpolation), 70x42 and 84x84 (bicubic position-embedding interpolation); its weights are
converted from HF names and, renamed by tools/make_fixtures.py, from torch hub names. The full
ViT-B/14 name sets (223 HF, 175 hub) are checked against the tree ``init_params(VITB14)`` makes,
without allocating the weights.
"""

import dataclasses
import importlib.util
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import safetensors.numpy

from hafmat_jax import convert, dinov2
from hafmat_jax.errors import InputError

SMALL = dinov2.DinoConfig(32, 2, 4, base_grid=4)
SIZES = ("s56x56", "s70x42", "s84x84")
TOL = {"rtol": 1e-5, "atol": 1e-5}


@pytest.fixture(scope="module")
def small(fixtures_dir):
    """The small model's HF state, hub state and {size: (images, tokens)}."""
    with np.load(fixtures_dir / "dinov2_small.npz") as data:
        arrays = {key: data[key] for key in data.files}
    hf = {k[len("hf.") :]: v for k, v in arrays.items() if k.startswith("hf.")}
    hub = {k[len("hub.") :]: v for k, v in arrays.items() if k.startswith("hub.")}
    cases = {size: (arrays[f"{size}.images"], arrays[f"{size}.tokens"]) for size in SIZES}
    return hf, hub, cases


@pytest.fixture(scope="module")
def vitb_keys(fixtures_dir):
    return json.loads((fixtures_dir / "dinov2_vitb14_keys.json").read_text())


_apply = jax.jit(dinov2.apply, static_argnums=2)


def _check_tokens(params, cases, cfg=SMALL):
    for size, (images, tokens) in cases.items():
        got = _apply(params, jnp.asarray(images), cfg)
        assert got.shape == tokens.shape, size
        np.testing.assert_allclose(got, tokens, err_msg=size, **TOL)


def test_hf_weights_match_transformers_fixture(small):
    hf, _, cases = small
    assert len(hf) == 5 + 18 * SMALL.depth + 2
    _check_tokens(convert.from_hf_state_dict(hf, SMALL), cases)


def test_hub_weights_give_the_same_tokens(small):
    hf, hub, cases = small
    assert len(hub) == 5 + 14 * SMALL.depth + 2
    _check_tokens(convert.from_torch_hub_state_dict(hub, SMALL), cases)
    # and "dinov2."-prefixed HF names (Dinov2ForImageClassification's backbone) are accepted
    prefixed = {f"dinov2.{name}": value for name, value in hf.items()}
    from_hf = convert.from_hf_state_dict(prefixed, SMALL)
    from_hub = convert.from_torch_hub_state_dict(hub, SMALL)
    jax.tree_util.tree_map(np.testing.assert_array_equal, from_hf, from_hub)


def test_patch_grid_is_the_token_grid(small):
    hf, _, cases = small
    params = convert.from_hf_state_dict(hf, SMALL)
    images, tokens = cases["s70x42"]
    grid = dinov2.patch_grid(params, jnp.asarray(images), SMALL)
    assert grid.shape == (1, 5, 3, SMALL.dim)
    # row-major patches: grid[i, j] is token 1 + 3 i + j
    np.testing.assert_allclose(grid[0, 4, 1], tokens[0, 1 + 3 * 4 + 1], **TOL)
    np.testing.assert_allclose(grid[0, 1, 2], tokens[0, 1 + 3 * 1 + 2], **TOL)


def test_live_transformers_parity():
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    path = pathlib.Path(__file__).resolve().parents[1] / "tools" / "make_fixtures.py"
    spec = importlib.util.spec_from_file_location("make_fixtures", path)
    tools = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tools)
    arrays = tools.dinov2_case(seed=1234)
    hf = {k[len("hf.") :]: v for k, v in arrays.items() if k.startswith("hf.")}
    cases = {size: (arrays[f"{size}.images"], arrays[f"{size}.tokens"]) for size in SIZES}
    _check_tokens(convert.from_hf_state_dict(hf, SMALL), cases)
    # the installed transformers still has exactly the recorded ViT-B/14 names and shapes
    keys = tools.vitb14_key_sets()
    recorded = json.loads((path.parents[1] / "tests/fixtures/dinov2_vitb14_keys.json").read_text())
    assert keys["hf"] == recorded["hf"] and keys["hub"] == recorded["hub"]


# --------------------------------------------------------------------------------------------------
# The full ViT-B/14 name sets, without weights.


def _dummy_state(shapes: dict):
    """Zero-memory arrays of the given shapes, each filled with its own index (to trace the map)."""
    return {
        name: np.broadcast_to(np.float32(index), tuple(shapes[name]))
        for index, name in enumerate(sorted(shapes))
    }


def _leaf_ids(params):
    """{"/"-joined path: the single value its broadcast dummy holds}."""
    flat, _ = jax.tree_util.tree_flatten_with_path(params)
    ids = {}
    for path, leaf in flat:
        name = "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)
        assert leaf.flat[0] == leaf.flat[-1], name
        ids[name] = float(leaf.flat[0])
    return ids


def test_vitb14_name_sets_map_onto_the_init_params_tree(vitb_keys):
    assert len(vitb_keys["hf"]) == 223 and len(vitb_keys["hub"]) == 175
    expected = jax.eval_shape(lambda: dinov2.init_params(jax.random.key(0), dinov2.VITB14))
    expected_shapes = jax.tree_util.tree_map(lambda s: s.shape, expected)
    for names, converter in (
        (vitb_keys["hf"], convert.from_hf_state_dict),
        (vitb_keys["hub"], convert.from_torch_hub_state_dict),
    ):
        state = _dummy_state(names)
        params = converter(state, dinov2.VITB14)
        assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(expected)
        shapes = jax.tree_util.tree_map(lambda leaf: leaf.shape, params)
        assert shapes == expected_shapes
        ids = _leaf_ids(params)
        used = set(ids.values())
        assert used == set(map(float, range(len(names)))), "every source weight is used"
        if converter is convert.from_hf_state_dict:
            assert len(used) == len(ids), "HF names map one to one onto the leaves"
        else:  # only the fused qkv weight and bias fill three leaves each
            assert len(ids) - len(used) == 2 * 2 * dinov2.VITB14.depth
        assert convert.infer_config(state) == dinov2.VITB14

    hf_ids = _leaf_ids(convert.from_hf_state_dict(_dummy_state(vitb_keys["hf"]), dinov2.VITB14))
    hf_sorted = sorted(vitb_keys["hf"])
    assert hf_sorted[int(hf_ids["blocks/3/attn/k/w"])] == "encoder.layer.3.attention.k_proj.weight"
    assert hf_sorted[int(hf_ids["pos_embed"])] == "embeddings.position_embeddings"


def test_converters_reject_missing_unexpected_and_misshaped_weights(vitb_keys):
    hf = _dummy_state(vitb_keys["hf"])
    missing = {k: v for k, v in hf.items() if k != "encoder.layer.7.mlp.fc2.bias"}
    with pytest.raises(InputError, match=r"encoder\.layer\.7\.mlp\.fc2\.bias"):
        convert.from_hf_state_dict(missing, dinov2.VITB14)
    with pytest.raises(InputError, match=r"classifier\.weight"):
        convert.from_hf_state_dict({**hf, "classifier.weight": np.zeros((2, 2))}, dinov2.VITB14)
    bad_shape = {**hf, "layernorm.bias": np.zeros(767, np.float32)}
    with pytest.raises(InputError, match=r"layernorm\.bias.*\(767,\)"):
        convert.from_hf_state_dict(bad_shape, dinov2.VITB14)

    hub = _dummy_state(vitb_keys["hub"])
    with pytest.raises(InputError, match="register_tokens"):
        convert.from_torch_hub_state_dict({**hub, "register_tokens": np.zeros((1, 4, 768))})
    # a ViT-L-shaped file (24 blocks of width 1024) is not accepted as ViT-B
    widths = {768: 1024, 3 * 768: 3 * 1024, 4 * 768: 4 * 1024}
    vitl = {}
    for name, shape in vitb_keys["hub"].items():
        if name.startswith("blocks.") and not name.startswith("blocks.0."):
            continue
        for block in range(24) if name.startswith("blocks.0.") else [None]:
            renamed = name if block is None else name.replace("blocks.0.", f"blocks.{block}.")
            vitl[renamed] = [widths.get(size, size) for size in shape]
    vitl_state = _dummy_state(vitl)
    with pytest.raises(InputError, match=r"unexpected|shape"):
        convert.from_torch_hub_state_dict(vitl_state, dinov2.VITB14)
    assert convert.infer_config(vitl_state) == dinov2.DinoConfig(1024, 24, 16)


def test_convert_file_and_load_converted_round_trip(small, tmp_path):
    hf, hub, cases = small
    for layout, state in (("hf", {f"dinov2.{k}": v for k, v in hf.items()}), ("hub", hub)):
        source = tmp_path / f"{layout}.safetensors"
        safetensors.numpy.save_file({k: np.ascontiguousarray(v) for k, v in state.items()}, source)
        target = tmp_path / f"{layout}_converted.safetensors"
        cfg = convert.convert_file(source, target, heads=SMALL.heads)
        assert cfg == SMALL
        params, loaded_cfg = convert.load_converted(target)
        assert loaded_cfg == SMALL
        _check_tokens(params, {"s70x42": cases["s70x42"]})
    # without heads, a width that is not a multiple of DinoV2's 64-wide heads is refused
    with pytest.raises(InputError, match="64-wide"):
        convert.convert_file(tmp_path / "hub.safetensors", tmp_path / "x.safetensors")
    with pytest.raises(InputError, match="no such file"):
        convert.convert_file(tmp_path / "absent.safetensors", tmp_path / "x.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(InputError, match="junk"):
        convert.convert_file(tmp_path / "junk.safetensors", tmp_path / "x.safetensors")
    with pytest.raises(InputError, match="dinov2"):
        convert.load_converted(tmp_path / "hf.safetensors")  # an unconverted file has no config


def test_init_apply_shapes_and_input_checks():
    cfg = dinov2.TINY
    params = dinov2.init_params(jax.random.key(0), cfg)
    assert len(params["blocks"]) == cfg.depth and params["pos_embed"].shape == (17, cfg.dim)
    images = jnp.zeros((2, 42, 28, 3))
    tokens = _apply(params, images, cfg)
    assert tokens.shape == (2, 1 + 3 * 2, cfg.dim) and tokens.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(tokens)))
    # frozen and hashable: usable as a static jit argument
    assert hash(cfg) == hash(dataclasses.replace(cfg))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.dim = 64
    assert dinov2.VITB14 == dinov2.DinoConfig(768, 12, 12, patch=14, mlp_ratio=4, base_grid=37)
    with pytest.raises(InputError, match="multiple of the patch"):
        dinov2.apply(params, jnp.zeros((1, 30, 28, 3)), cfg)
    with pytest.raises(InputError, match=r"\[B, H, W, 3\]"):
        dinov2.apply(params, jnp.zeros((1, 28, 28, 4)), cfg)
    with pytest.raises(InputError, match="divisible"):
        dinov2.DinoConfig(30, 2, 4)
