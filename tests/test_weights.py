"""Parameter files: exact round trips, structure, first-mismatch errors, atomic writes."""

import json
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import safetensors.numpy

from hafmat_jax import weights
from hafmat_jax.errors import InputError


def _tree():
    rng = np.random.default_rng(0)
    return {
        "encoder": {
            "block1": {"w": rng.standard_normal((3, 3, 4, 8)).astype(np.float32), "b": np.zeros(8)},
            "block2": {"w": jnp.asarray(rng.standard_normal((3, 3, 8, 8)), jnp.float32)},
        },
        "layers": [
            {"scale": rng.standard_normal(5).astype(np.float32)},
            {"scale": rng.standard_normal(5).astype(np.float32)},
        ],
        "step": np.array(7, np.int32),
    }


def test_flatten_names_are_slash_joined_paths():
    flat = weights.flatten_params(_tree())
    assert sorted(flat) == [
        "encoder/block1/b",
        "encoder/block1/w",
        "encoder/block2/w",
        "layers/0/scale",
        "layers/1/scale",
        "step",
    ]
    assert all(isinstance(value, np.ndarray) for value in flat.values())


def test_unflatten_rebuilds_dicts_and_lists():
    tree = _tree()
    rebuilt = weights.unflatten_params(weights.flatten_params(tree))
    assert isinstance(rebuilt["layers"], list) and len(rebuilt["layers"]) == 2
    assert jax.tree_util.tree_structure(rebuilt) == jax.tree_util.tree_structure(
        jax.tree_util.tree_map(np.asarray, tree)
    )


def test_round_trip_is_bit_exact(tmp_path):
    tree = _tree()
    # Values whose bits matter: negative zero, subnormals, NaN payload, infinities.
    tree["special"] = np.array([-0.0, 1e-45, np.inf, -np.inf, np.nan, 3.4e38], np.float32)
    path = tmp_path / "params.safetensors"
    weights.save_params(path, tree, config={"name": "tiny", "widths": [8, 16]})
    loaded = weights.load_params(path)
    original = weights.flatten_params(tree)
    reloaded = weights.flatten_params(loaded)
    assert sorted(original) == sorted(reloaded)
    for name, value in original.items():
        assert reloaded[name].dtype == value.dtype, name
        assert reloaded[name].shape == value.shape, name
        assert reloaded[name].tobytes() == value.tobytes(), name
    assert weights.load_config(path) == {"name": "tiny", "widths": [8, 16]}


def test_file_is_plain_safetensors_with_config_metadata(tmp_path):
    path = tmp_path / "p.safetensors"
    weights.save_params(path, {"a": {"b": np.arange(6, dtype=np.float32).reshape(2, 3)}}, {"k": 1})
    raw = safetensors.numpy.load_file(str(path))
    np.testing.assert_array_equal(raw["a/b"], np.arange(6, dtype=np.float32).reshape(2, 3))
    with safetensors.safe_open(str(path), framework="np") as file:
        assert json.loads(file.metadata()["config"]) == {"k": 1}


def test_no_config_gives_none(tmp_path):
    path = tmp_path / "p.safetensors"
    weights.save_params(path, {"a": np.ones(2, np.float32)})
    assert weights.load_config(path) is None


class _State(NamedTuple):
    # Named like optax's ScaleByAdamState field, the structure this test stands in for; the field
    # shadowing tuple.count is what mypy reports.
    count: np.ndarray  # type: ignore[assignment]
    mu: dict


def test_like_restores_exact_structure_and_dtype(tmp_path):
    state = _State(np.array(3, np.int32), {"w": np.full((2, 2), 0.5, np.float32)})
    path = tmp_path / "opt.safetensors"
    weights.save_params(path, state)
    like = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    loaded = weights.load_params(path, like=like)
    assert isinstance(loaded, _State)
    assert loaded.count.dtype == np.int32 and int(loaded.count) == 3
    np.testing.assert_array_equal(loaded.mu["w"], state.mu["w"])


def test_like_reports_missing_key_by_name(tmp_path):
    path = tmp_path / "p.safetensors"
    weights.save_params(path, {"a": np.ones(2, np.float32)})
    like = {"a": np.ones(2, np.float32), "b": {"c": np.ones(1, np.float32)}}
    with pytest.raises(InputError, match=r"missing parameter 'b/c'"):
        weights.load_params(path, like=like)


def test_like_reports_unexpected_key_by_name(tmp_path):
    path = tmp_path / "p.safetensors"
    weights.save_params(path, {"a": np.ones(2, np.float32), "extra": {"x": np.ones(1)}})
    with pytest.raises(InputError, match=r"unexpected parameter 'extra/x'"):
        weights.load_params(path, like={"a": np.ones(2, np.float32)})


def test_like_reports_first_shape_mismatch_by_name(tmp_path):
    path = tmp_path / "p.safetensors"
    weights.save_params(path, {"a": np.ones(2, np.float32), "b": np.ones(3), "c": np.ones(4)})
    like = {"a": np.ones(2, np.float32), "b": np.ones(5), "c": np.ones(6)}
    with pytest.raises(InputError, match=r"'b' has shape \(3,\), expected \(5,\)") as info:
        weights.load_params(path, like=like)
    assert "'c'" not in str(info.value)
    assert str(path) in str(info.value)


def test_atomic_write_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "p.safetensors"
    weights.save_params(path, {"a": np.ones(2, np.float32)})
    weights.save_params(path, {"a": np.zeros(2, np.float32)})  # overwrite in place
    assert sorted(os.listdir(tmp_path)) == ["p.safetensors"]
    np.testing.assert_array_equal(weights.load_params(path)["a"], np.zeros(2, np.float32))


def test_atomic_write_gives_the_mode_of_a_plain_open(tmp_path):
    """Not mkstemp's 0600: result files are as readable as any other the user writes."""
    plain, atomic = tmp_path / "plain.txt", tmp_path / "atomic.txt"
    plain.write_text("x")
    weights.atomic_write(atomic, "x")
    assert (atomic.stat().st_mode & 0o777) == (plain.stat().st_mode & 0o777)


def test_failed_write_keeps_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "p.safetensors"
    weights.save_params(path, {"a": np.ones(2, np.float32)})
    with pytest.raises(InputError, match="JSON"):
        weights.save_params(path, {"a": np.zeros(2, np.float32)}, config={"bad": object()})
    assert sorted(os.listdir(tmp_path)) == ["p.safetensors"]
    np.testing.assert_array_equal(weights.load_params(path)["a"], np.ones(2, np.float32))


def test_missing_and_corrupt_files_raise_input_error(tmp_path):
    with pytest.raises(InputError, match="no such parameter file"):
        weights.load_params(tmp_path / "absent.safetensors")
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"not a safetensors file at all")
    with pytest.raises(InputError, match=r"corrupt\.safetensors"):
        weights.load_params(corrupt)


def test_interrupted_write_removes_its_temporary_file(tmp_path, monkeypatch):
    path = tmp_path / "p.safetensors"
    weights.save_params(path, {"a": np.ones(2, np.float32)})

    def failing_replace(source, target):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(weights.os, "replace", failing_replace)
    with pytest.raises(OSError, match="simulated"):
        weights.save_params(path, {"a": np.zeros(2, np.float32)})
    assert sorted(os.listdir(tmp_path)) == ["p.safetensors"]
    np.testing.assert_array_equal(weights.load_params(path)["a"], np.ones(2, np.float32))
