"""Table 1 metrics (docs/training.md#metrics): masked PSNR, per-image means, the summary columns,
the table."""

import json
import math

import numpy as np
import pytest

import bsdf
from hafmat_jax import schema
from hafmat_jax.errors import InputError
from train.experiments import evaluate


def test_masked_psnr_matches_the_definition():
    rng = np.random.default_rng(0)
    ref = rng.uniform(size=(16, 12, 3))
    est = np.clip(ref + rng.normal(scale=0.05, size=ref.shape), 0, 1)
    mask = np.zeros((16, 12, 1))
    mask[4:12, 2:9] = 1
    inside = mask[..., 0] > 0.5
    mse = np.mean((ref[inside] - est[inside]) ** 2)
    assert evaluate.masked_psnr(ref, est, mask) == pytest.approx(10 * math.log10(1 / mse), abs=1e-9)


def test_masked_psnr_ignores_pixels_outside_the_mask():
    ref = np.full((8, 8, 1), 0.5)
    est = ref.copy()
    est[0, 0] = 0.0  # outside the mask
    est[4, 4] = 0.6  # inside: the only error
    mask = np.zeros((8, 8, 1))
    mask[2:, 2:] = 1
    expected = 10 * math.log10(1 / (0.01 / 36))
    assert evaluate.masked_psnr(ref, est, mask) == pytest.approx(expected, abs=1e-9)


def test_identical_images_score_the_cap_and_empty_masks_are_errors():
    ref = np.random.default_rng(1).uniform(size=(4, 4, 3))
    assert evaluate.masked_psnr(ref, ref, np.ones((4, 4, 1))) == evaluate.PSNR_CAP
    with pytest.raises(InputError):
        evaluate.masked_psnr(ref, ref, np.zeros((4, 4, 1)))


def test_constant_prediction_by_hand():
    # GT half 0.2 and half 0.6, prediction 0.4 everywhere: error 0.2 at every pixel.
    ref = np.concatenate([np.full((4, 2, 1), 0.2), np.full((4, 2, 1), 0.6)], axis=1)
    est = np.full_like(ref, 0.4)
    expected = 10 * math.log10(1 / 0.04)  # 13.979 dB
    assert evaluate.masked_psnr(ref, est, np.ones((4, 4, 1))) == pytest.approx(expected, abs=1e-9)


def test_summary_columns_are_means_of_means():
    columns = [*evaluate.MATERIAL_COLUMNS, *evaluate.RELIT_COLUMNS]
    rows = [{c: float(i + k) for k, c in enumerate(columns)} for i in range(3)]
    summary = evaluate.summarise(rows)
    for k, c in enumerate(columns):
        assert summary[c] == pytest.approx(1.0 + k)
    assert summary["Mean Material"] == pytest.approx(np.mean([1.0 + k for k in range(5)]))
    assert summary["Mean Relit"] == pytest.approx(np.mean([1.0 + k for k in range(5, 11)]))
    assert summary["Total"] == pytest.approx((summary["Mean Material"] + summary["Mean Relit"]) / 2)
    with pytest.raises(InputError):
        evaluate.summarise([])


def test_table_is_aligned_and_files_are_written(tmp_path):
    row = {c: 20.0 + i for i, c in enumerate(evaluate.COLUMNS)}
    table = evaluate.format_table({"HAFMat (ours)": row, "w/o MAFFM": row}, "Table 2")
    lines = table.splitlines()
    assert lines[0] == "Table 2"
    assert len({len(line) for line in lines[2:]}) == 1  # header, rule and rows line up
    assert "20.00" in lines[4] and "Total" in lines[2]
    json_path, csv_path = evaluate.write_results(tmp_path / "t.json", {"ours": row})
    data = json.loads(open(json_path).read())
    assert data["rows"]["ours"]["Total"] == row["Total"]
    assert open(csv_path).read().splitlines()[0].startswith("method,N,D,R,S,SSS,Point")


def test_columns_are_table_1_and_score_the_schema_files():
    assert evaluate.COLUMNS[:11] == (
        "N",
        "D",
        "R",
        "S",
        "SSS",
        "Point",
        "Real_1",
        "Real_2",
        "Real_3",
        "Real_4",
        "Syn",
    )
    assert tuple(evaluate.MATERIAL_COLUMNS.values()) == schema.MAP_NAMES
    assert set(evaluate.RELIT_COLUMNS.values()) == {
        schema.relit_name(n) for n in schema.RELIT_NAMES
    }
    # The ground truth scored against itself (relit images rendered from it) hits the cap.
    rng = np.random.default_rng(2)
    maps = {name: rng.uniform(0.2, 0.8, (1, 8, 8, c)) for name, c in schema.MAP_CHANNELS.items()}
    mask = np.ones((1, 8, 8, 1))
    lights = dict.fromkeys(schema.RELIT_NAMES, bsdf.eval_point_light())
    batch = {**maps, schema.MASK: mask, **evaluate.relit_predictions(maps, mask, lights)}
    (row,) = evaluate.score_batch(maps, batch, lights)
    scored = [*evaluate.MATERIAL_COLUMNS, *evaluate.RELIT_COLUMNS]
    assert row == dict.fromkeys(scored, evaluate.PSNR_CAP)
