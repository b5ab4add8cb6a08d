"""Packaged models (hafmat_jax.packaged): compact params, their record, and checked loading."""

import json

import jax
import numpy as np
import pytest

from hafmat_jax import config, model, packaged
from hafmat_jax.errors import InputError
from train.training import checkpoint


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    cfg = config.ablation(config.preset("tiny", with_dino=False), "wo_mprior")
    params = jax.device_get(model.init_params(jax.random.key(1), cfg))
    folder = packaged.save_model(
        tmp_path_factory.mktemp("model") / "m", params, cfg, {"step": 7, "note": "untrained"}
    )
    return folder, params, cfg


def test_round_trip_is_float16_for_large_tensors_float32_for_the_rest(tiny_model):
    folder, params, cfg = tiny_model
    loaded, loaded_cfg, record = packaged.load_model(folder)
    assert loaded_cfg == cfg and record == {"step": 7, "note": "untrained"}
    stored = packaged.compact(params)
    sizes = set()
    for original, compacted, back in zip(
        jax.tree_util.tree_leaves(params),
        jax.tree_util.tree_leaves(stored),
        jax.tree_util.tree_leaves(loaded),
        strict=True,
    ):
        original = np.asarray(original)
        assert back.dtype == original.dtype and back.shape == original.shape
        if original.size >= packaged.HALF_MIN_SIZE and original.dtype == np.float32:
            assert compacted.dtype == np.float16
            np.testing.assert_array_equal(back, original.astype(np.float16).astype(np.float32))
            sizes.add("half")
        else:
            np.testing.assert_array_equal(back, original)
            sizes.add("full")
    assert sizes == {"half", "full"}


def test_experiments_load_model_takes_a_model_folder(tiny_model):
    folder, _, cfg = tiny_model
    _, loaded_cfg, record = checkpoint.load_model(folder)
    assert loaded_cfg == cfg and record["step"] == 7
    assert packaged.is_model_folder(folder) and not packaged.is_model_folder(folder.parent)


def test_a_damaged_or_foreign_model_is_one_error(tiny_model, tmp_path):
    _, params, cfg = tiny_model
    damaged = tmp_path / "damaged"
    packaged.save_model(damaged, params, cfg, {})
    data = bytearray((damaged / packaged.PARAMS_FILE).read_bytes())
    data[-5] ^= 0xFF
    (damaged / packaged.PARAMS_FILE).write_bytes(bytes(data))
    with pytest.raises(InputError, match="SHA-256"):
        packaged.load_model(damaged)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / packaged.MODEL_FILE).write_text(json.dumps({"format": "other/1"}))
    with pytest.raises(InputError, match="not a hafmat-model/1 file"):
        packaged.load_model(foreign)
    with pytest.raises(InputError, match="no checkpoint found"):
        checkpoint.load_model(tmp_path)


def test_the_shipped_model_is_complete_and_needs_only_photo_guidance():
    from hafmat_jax import guidance, photo_guidance

    record = packaged.read_record(packaged.DEFAULT_MODEL)
    cfg = config.from_dict(record["config"])
    assert photo_guidance.check_components(guidance.components_for(cfg)) == ["pnor", "densepose"]
    assert cfg.prior_head == "residual"
    size = (packaged.DEFAULT_MODEL / packaged.PARAMS_FILE).stat().st_size
    assert size == record["params"]["bytes"] < 8_000_000  # float16: about 5 MB
    table = record["record"]["table1"]
    shipped = table["packaged (float16)"]
    # float16 storage costs nothing measurable, and (the card's claim) the network beats the
    # learning-free use of its own inputs in every material column.
    assert abs(shipped["Total"] - table["checkpoint (float32)"]["Total"]) < 0.05
    baseline = table["P-Nor + training means"]
    for column in ("N", "D", "R", "S", "SSS", "Total"):
        assert shipped[column] > baseline[column] + 1.0, column
    assert record["record"]["convergence"]["converged"]
