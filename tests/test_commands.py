"""The user-facing commands: eval, predict, relight through the CLI, and their bad-input errors."""

import json

import jax
import numpy as np
import pytest
from skimage.transform import resize

from hafmat_jax import config, io, model
from hafmat_jax.relight import lights_from_meta
from hafmat_jax.schema import MAP_CHANNELS
from train import cli, data
from train.experiments import evaluate
from train.training.checkpoint import load_model

PHOTO_SIZE = (96, 80)


@pytest.fixture(scope="module")
def checkpoint(untrained_run):
    return untrained_run


@pytest.fixture(scope="module")
def photo(tmp_path_factory):
    from skimage import data as skimage_data

    path = tmp_path_factory.mktemp("photo") / "astronaut.png"
    io.write_png(path, resize(skimage_data.astronaut() / 255.0, PHOTO_SIZE, anti_aliasing=True))
    return path


def one_error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.mark.slow
def test_checkpoint_round_trip(checkpoint):
    params, cfg, meta = load_model(checkpoint)
    assert cfg == config.ablation(config.preset("tiny"), "wo_pguid")
    assert meta["ablation"] == "wo_pguid"
    expected = model.init_params(jax.random.key(0), cfg)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(expected)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_ground_truth_as_prediction_scores_the_maximum(synth_dataset):
    dataset = data.Dataset(synth_dataset, "test", with_relit=True)
    lights = lights_from_meta(synth_dataset, dataset.meta)
    maps = tuple(evaluate.MATERIAL_COLUMNS.values())
    batches = dataset.batches(2, seed=0, drop_last=False, prefetch=0, shard=(0, 1))
    summary, per_image = evaluate.evaluate(lambda b: {k: b[k] for k in maps}, batches, lights)
    for column in evaluate.MATERIAL_COLUMNS:
        assert summary[column] == evaluate.PSNR_CAP
    # The stored relit images have cast shadows that the shadowless shader cannot reproduce (the
    # renderer gap, docs/data.md): high, but short of the cap.
    for column in evaluate.RELIT_COLUMNS:
        assert 25.0 < summary[column] < evaluate.PSNR_CAP, (column, summary[column])
    assert len(per_image) == len(dataset)


def test_constant_prediction_matches_a_hand_computation(synth_dataset):
    dataset = data.Dataset(synth_dataset, "test", with_relit=True)
    lights = lights_from_meta(synth_dataset, dataset.meta)
    names = tuple(evaluate.MATERIAL_COLUMNS.values())

    def constant(batch):
        return {k: np.full_like(batch[k], 0.5) for k in names}

    batches = list(dataset.batches(1, seed=0, drop_last=False, prefetch=0, shard=(0, 1)))
    summary, _ = evaluate.evaluate(constant, batches, lights)
    for column, name in evaluate.MATERIAL_COLUMNS.items():
        by_hand = []
        for batch in batches:
            inside = batch["mask"][0, ..., 0] > 0.5
            mse = np.mean((batch[name][0][inside] - 0.5) ** 2)
            by_hand.append(10 * np.log10(1.0 / mse))
        # float32 sums differ in the last bits between CPU models: a relative tolerance.
        assert summary[column] == pytest.approx(np.mean(by_hand), rel=1e-5)


@pytest.mark.slow
def test_eval_command_prints_table_1_and_writes_json(synth_dataset, checkpoint, tmp_path, capsys):
    out = tmp_path / "t1.json"
    code = cli.main(
        ["eval", "--data", str(synth_dataset), "--checkpoint", str(checkpoint),
         "--json", str(out), "--no-progress"]
    )  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "Mean Relit" in printed and "Real_4" in printed
    rows = json.loads(out.read_text())["rows"]
    (row,) = rows.values()
    assert set(evaluate.COLUMNS) <= set(row) and all(np.isfinite(list(row.values())))
    assert out.with_suffix(".csv").is_file()


#: The model-side size of PHOTO_SIZE for the tiny preset (its longer side scaled to 128).
MODEL_SIZE = (128, 107)


@pytest.mark.slow
def test_predict_and_relight_the_astronaut(checkpoint, photo, tmp_path, capsys):
    out = tmp_path / "pred"
    argv = ["predict", str(photo), "--checkpoint", str(checkpoint), "--out", str(out),
            "--guidance", "none", "--no-viewer"]  # fmt: skip
    assert cli.main([*argv, "--estimate-light", "--refine", "2"]) == 0
    captured = capsys.readouterr()
    assert "whole frame" in captured.err  # no mask given: the warning says so
    assert "self-consistency PSNR" in captured.out and "refinement steps" in captured.out
    assert "maps at 128x107, the model's resolution for this 96x80 photo" in captured.out
    light = io.read_exr(out / "light.exr")
    assert light.shape[1] == 2 * light.shape[0] and np.isfinite(light).all()
    assert json.loads((out / "light.json").read_text())
    assert (out / "refined" / "diffuse.png").is_file() and (out / "rerender.png").is_file()
    record = json.loads((out / "prediction.json").read_text())
    assert record["sizes"] == {"photo": [96, 80], "model": [128, 107], "maps": [128, 107]}
    assert record["size_note"] in captured.out
    # By default everything is at the model's resolution for the photo, the mask too.
    for name, channels in MAP_CHANNELS.items():
        assert io.read_image(out / f"{name}.png").shape == (*MODEL_SIZE, channels)
    assert io.read_image(out / "mask.png").shape == (*MODEL_SIZE, 1)
    assert io.read_image(out / "refined" / "sss.png").shape == (*MODEL_SIZE, 1)
    sheet = io.read_image(out / "sheet.png")
    assert sheet.shape[1] > 7 * MODEL_SIZE[1] and sheet.shape[0] > MODEL_SIZE[0]

    # --output-size original: the maps (and the refined ones) resampled to the photo's size.
    assert cli.main([*argv, "--estimate-light", "--refine", "2", "--output-size", "original",
                     "--overwrite"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "maps downsampled from the model's 128x107 to the photo's 96x80" in printed
    for name, channels in MAP_CHANNELS.items():
        png = io.read_image(out / f"{name}.png")
        assert png.shape == (*PHOTO_SIZE, channels)
        assert io.read_exr(out / f"{name}.exr").shape == (*PHOTO_SIZE, channels)
        assert io.read_image(out / "refined" / f"{name}.png").shape == (*PHOTO_SIZE, channels)
    assert json.loads((out / "prediction.json").read_text())["sizes"]["maps"] == [96, 80]
    normal = io.read_exr(out / "normal.exr") * 2 - 1
    np.testing.assert_allclose(np.linalg.norm(normal, axis=-1), 1.0, atol=1e-3)
    assert io.read_image(out / "sheet.png").shape[1] > 7 * PHOTO_SIZE[1]

    env = io.read_exr("assets/hdri/blender/studio.exr")[..., :3]
    small_env = tmp_path / "env.exr"
    io.write_exr(small_env, resize(env, (16, 32), anti_aliasing=True))
    relit = tmp_path / "relit.png"
    assert cli.main(["relight", str(out), "--out", str(relit), "--point"]) == 0
    assert io.read_image(relit).shape == (*PHOTO_SIZE, 3)
    assert io.read_exr(relit.with_suffix(".exr")).min() >= 0
    turn = tmp_path / "turn.png"
    args = ["relight", str(out), "--out", str(turn), "--envmap", str(small_env), "--turntable", "2"]
    assert cli.main([*args, "--samples", "64"]) == 0
    first, second = (io.read_image(tmp_path / f"turn_{i:03d}.png") for i in range(2))
    assert first.shape == (*PHOTO_SIZE, 3) and not np.array_equal(first, second)


def _bad_inputs(tmp_path, checkpoint, photo):
    not_image = tmp_path / "notes.png"
    not_image.write_text("this is not a PNG")
    tiny = tmp_path / "one.png"
    io.write_png(tiny, np.zeros((1, 1, 3)))
    small_mask = tmp_path / "mask.png"
    io.write_png(small_mask, np.ones((10, 10)))
    corrupt = tmp_path / "corrupt.exr"
    corrupt.write_bytes(b"v/1\x01" + b"\x00" * 64)
    empty = tmp_path / "empty"
    empty.mkdir()
    materials = tmp_path / "materials"
    materials.mkdir()
    run = ["--checkpoint", str(checkpoint), "--out", str(tmp_path / "o")]
    return {
        "missing file": (["predict", str(tmp_path / "nope.png"), *run], "nope.png"),
        "not an image": (["predict", str(not_image), *run], "notes.png"),
        "1x1 image": (["predict", str(tiny), *run], "1x1"),
        "mask of the wrong size": (
            ["predict", str(photo), "--mask", str(small_mask), *run],
            "mask",
        ),
        "corrupt EXR": (
            ["relight", str(materials), "--out", str(tmp_path / "r.png"), "--envmap", str(corrupt)],
            "materials",  # the material folder is checked first: it is empty
        ),
        "empty dataset folder": (
            ["eval", "--data", str(empty), "--checkpoint", str(checkpoint)],
            "empty",
        ),
        "unknown preset": (
            ["train", "--data", str(empty), "--out", str(tmp_path / "t"), "--preset", "huge"],
            "huge",
        ),
        "impossible resolution": (
            ["demo", "--out", str(tmp_path / "d"), "--resolution", "100"],
            "100",
        ),
        "missing checkpoint": (
            ["predict", str(photo), "--checkpoint", str(empty), "--out", "x"],
            "empty",
        ),
    }


def test_every_bad_input_is_exit_2_and_one_error_line(tmp_path, checkpoint, photo, capsys):
    for label, (argv, needle) in _bad_inputs(tmp_path, checkpoint, photo).items():
        code = cli.main(argv)
        line = one_error_line(capsys)
        assert code == 2, (label, line)
        assert needle in line, (label, line)


@pytest.mark.slow
def test_corrupt_envmap_is_named(tmp_path, checkpoint, photo, capsys):
    out = tmp_path / "pred"
    argv = ["predict", str(photo), "--checkpoint", str(checkpoint), "--out", str(out)]
    assert cli.main([*argv, "--guidance", "none", "--no-viewer"]) == 0
    capsys.readouterr()
    corrupt = tmp_path / "corrupt.exr"
    corrupt.write_bytes(b"v/1\x01" + b"\x00" * 64)
    argv = ["relight", str(out), "--out", str(tmp_path / "r.png"), "--envmap", str(corrupt)]
    assert cli.main(argv) == 2
    assert "corrupt.exr" in one_error_line(capsys)
