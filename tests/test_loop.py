"""The training loop: checkpoints, bit-exact resume, crash-safe saves, NaN stop, Ctrl-C, the API.

The runs use the test run's one training set-up (`conftest.TINY_RUN` on `synth_dataset`: 4 training
samples, so 4 steps an epoch at batch 1), so they reuse the step other files compile.
"""

import dataclasses
import json
import os
import shlex
import signal

import jax
import numpy as np
import pytest
from conftest import TINY_RUN, tiny_run_flags

import train
from hafmat_jax import config, model, weights
from hafmat_jax.errors import InputError
from train import cli
from train.training import checkpoint, devices, loop
from train.training import session as session_lib
from train.training import step as step_lib
from train.training.config import TrainConfig

SEED = 0


@pytest.fixture(scope="module")
def init_file(tmp_path_factory):
    """The tiny preset's initial weights (seed SEED) as a file, for --init."""
    path = tmp_path_factory.mktemp("init") / "params.safetensors"
    weights.save_params(path, model.init_params(jax.random.key(SEED), config.preset("tiny")))
    return path


def _args(dataset, out, init_file, *extra):
    return [
        "train", "--data", str(dataset), "--out", str(out), *tiny_run_flags(),
        "--init", str(init_file), "--no-progress", "--log-every", "1", "--eval-every", "0", *extra,
    ]  # fmt: skip


def _arrays(path):
    return weights.flatten_params(weights.load_params(path))


def _assert_same_checkpoint(a, b):
    for name in ("params.safetensors", "opt_state.safetensors"):
        left, right = _arrays(a / name), _arrays(b / name)
        assert left.keys() == right.keys()
        for key in left:
            np.testing.assert_array_equal(left[key], right[key], err_msg=f"{name}:{key}")


def _config(dataset, out, init_file, **changes):
    """The TrainConfig that `_args` spells as flags."""
    values = dict(
        data=dataset,
        out=out,
        **TINY_RUN,
        init=init_file,
        progress=False,
        log_every=1,
        eval_every=0,
    )
    return TrainConfig(**{**values, **changes})


@pytest.mark.slow
def test_resume_is_bit_identical_to_an_uninterrupted_run(tiny_run_data, init_file, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    # The uninterrupted run goes through the Python API, the resumed one through the CLI.
    result = train.run(
        _config(tiny_run_data, straight, init_file, steps=5, eval_every=5, eval_samples=2)
    )
    assert (result.run_dir, result.step, result.exit_code) == (straight, 5, 0)
    assert result.checkpoint == straight / "checkpoints" / "step_00000005"
    assert np.isfinite(result.metrics["loss"]) and set(result.evaluation) >= {"psnr_material"}
    assert cli.main(_args(tiny_run_data, resumed, init_file, "--steps", "3")) == 0
    # Step 3 is the middle of epoch 0: the data order position must be restored too (and the
    # resumed run then crosses into epoch 1).
    meta = checkpoint.read_meta(checkpoint.latest_checkpoint(resumed))
    assert (meta["step"], meta["data"]["epoch"], meta["data"]["position"]) == (3, 0, 3)
    assert cli.main(_args(tiny_run_data, resumed, init_file, "--steps", "5", "--resume")) == 0

    final = checkpoint.latest_checkpoint(straight)
    assert final.name == "step_00000005"
    assert (straight / "checkpoints" / "latest").read_text().strip() == "step_00000005"
    _assert_same_checkpoint(final, checkpoint.latest_checkpoint(resumed))
    meta = checkpoint.read_meta(final)
    assert meta["seed"] == 0 and meta["config"] == config.to_dict(config.preset("tiny"))
    assert meta["data"] == {
        "epoch": 1,
        "position": 1,
        "steps_per_epoch": 4,
        "global_batch": 1,
        "samples_seen": 5,
    }
    # The checkpoint's params are the full model params, DinoV2 included, and load as such.
    template = jax.eval_shape(
        lambda key: model.init_params(key, config.preset("tiny")), jax.random.key(0)
    )
    params = weights.load_params(final / "params.safetensors", like=template)
    dino_init = weights.load_params(init_file, like=template)["dino"]
    jax.tree_util.tree_map(np.testing.assert_array_equal, params["dino"], dino_init)

    records = [json.loads(line) for line in (straight / loop.METRICS_FILE).read_text().splitlines()]
    train_records = [r for r in records if "loss" in r]
    assert {k: train_records[-1][k] for k in result.metrics} == result.metrics
    assert [r["step"] for r in train_records] == [1, 2, 3, 4, 5]
    assert all(np.isfinite(r["loss"]) and r["images_per_s"] > 0 for r in train_records)
    evals = [r["eval"] for r in records if "eval" in r]
    assert len(evals) == 1 and set(evals[0]) >= {"psnr_normal", "psnr_sss", "psnr_material"}
    assert all(np.isfinite(v) for v in evals[0].values())


@pytest.mark.slow
def test_existing_run_needs_resume_and_bad_flags_exit_2(tiny_run_data, init_file, tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints" / "step_00000001").mkdir(parents=True)
    for name in ("params.safetensors", "opt_state.safetensors", "meta.json"):
        (out / "checkpoints" / "step_00000001" / name).write_text("x")
    (out / "checkpoints" / "latest").write_text("step_00000001\n")
    assert cli.main(_args(tiny_run_data, out, init_file, "--steps", "1")) == 2
    assert "--resume" in capsys.readouterr().err
    assert cli.main(_args(tiny_run_data, tmp_path / "b", init_file, "--devices", "64")) == 2
    assert "--devices 64" in capsys.readouterr().err
    assert cli.main(_args(tiny_run_data, tmp_path / "c", init_file, "--steps", "0")) == 2
    assert "--steps" in capsys.readouterr().err


def _small_state():
    params = {"a": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}, "b": np.ones(2, np.float32)}
    return params, {"mu": params, "count": np.asarray(3, np.int32)}


def test_a_crash_mid_save_leaves_the_previous_checkpoint_loadable(tmp_path, monkeypatch):
    params, opt_state = _small_state()
    meta = {"format": checkpoint.CHECKPOINT_FORMAT, "step": 1}
    good = checkpoint.save_checkpoint(tmp_path, params, opt_state, meta)
    real_save = weights.save_params
    calls = []

    def crash_on_second_file(path, tree, config=None):
        calls.append(path)
        if len(calls) == 2:  # params.safetensors is written, then the writer dies
            raise KeyboardInterrupt("killed mid-save")
        real_save(path, tree, config)

    monkeypatch.setattr(weights, "save_params", crash_on_second_file)
    broken = {k: v * 0 for k, v in params.items() if k == "b"}
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save_checkpoint(tmp_path, {**params, **broken}, opt_state, {**meta, "step": 2})
    monkeypatch.setattr(weights, "save_params", real_save)

    assert checkpoint.latest_checkpoint(tmp_path) == good
    assert not (tmp_path / "checkpoints" / "step_00000002").exists()
    restored = weights.load_params(good / "params.safetensors", like=params)
    np.testing.assert_array_equal(restored["b"], params["b"])
    assert checkpoint.read_meta(good)["step"] == 1
    # The next complete save supersedes it and clears the debris.
    newer = checkpoint.save_checkpoint(tmp_path, params, opt_state, {**meta, "step": 3})
    checkpoint.prune_checkpoints(tmp_path, keep=1)
    assert checkpoint.latest_checkpoint(tmp_path) == newer
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "latest",
        "step_00000003",
    ]


def _patch_batches(monkeypatch, at_call, action):
    real = step_lib.shard_batch
    count = [0]

    def patched(batch, mesh, model_config):
        count[0] += 1
        if count[0] == at_call:
            batch = action(dict(batch))
        return real(batch, mesh, model_config)

    monkeypatch.setattr(step_lib, "shard_batch", patched)


@pytest.mark.slow
def test_nan_loss_stops_naming_the_step_and_keeps_the_last_good_checkpoint(
    tiny_run_data, init_file, tmp_path, monkeypatch, capsys
):
    def poison(batch):
        batch["image"] = np.full_like(batch["image"], np.nan)
        return batch

    _patch_batches(monkeypatch, 3, poison)
    out = tmp_path / "nan"
    assert (
        cli.main(_args(tiny_run_data, out, init_file, "--steps", "5", "--checkpoint-every", "2"))
        == 1
    )
    err = capsys.readouterr().err
    assert "loss is nan at step 3" in err
    assert checkpoint.latest_checkpoint(out).name == "step_00000002"
    params = _arrays(checkpoint.latest_checkpoint(out) / "params.safetensors")
    assert all(np.isfinite(v).all() for v in params.values())


@pytest.mark.slow
def test_ctrl_c_saves_and_exits(tiny_run_data, init_file, tmp_path, monkeypatch, capsys):
    def interrupt(batch):
        os.kill(os.getpid(), signal.SIGINT)
        return batch

    _patch_batches(monkeypatch, 2, interrupt)
    out = tmp_path / "interrupted"
    argv = _args(tiny_run_data, out, init_file, "--steps", "5")
    assert cli.main(argv) == 130
    err = capsys.readouterr().err
    assert "SIGINT: finishing the step in flight, saving and stopping" in err
    resume = shlex.join(["hafmat", *argv, "--resume"])
    assert f"stopped by SIGINT: saved step 2 to {out}" in err and f"continue with: {resume}" in err
    meta = checkpoint.read_meta(checkpoint.latest_checkpoint(out))
    assert meta["step"] == 2


def test_start_jax_refuses_more_devices_than_exist():
    with pytest.raises(InputError, match="--devices 99"):
        devices.select_devices(99)
    assert len(devices.select_devices(2)) == 2


def test_devices_flag_asks_xla_for_host_devices_before_jax_starts():
    import subprocess
    import sys

    code = (
        "from train.training import devices; devices.start_jax(3); import jax; "
        "print(len(jax.devices()))"
    )
    # A bare process: without the test run's request for simulated devices (tests/conftest.py).
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "3"


# Each row: field changes -> the flag the one-line error must name. Every count refuses 0.
BAD_CONFIGS = [
    ({"steps": 0}, "--steps: must be a positive integer, got 0"),
    ({"epochs": -1}, "--epochs: must be a positive integer, got -1"),
    ({"devices": 0}, "--devices"),
    ({"batch_per_device": 0}, "--batch-per-device"),
    ({"relit_lights": 0}, "--relit-lights"),
    ({"vgg_lights": 0}, "--vgg-lights"),
    ({"log_every": 0}, "--log-every"),
    ({"checkpoint_every": 0}, "--checkpoint-every"),
    ({"keep": 0}, "--keep"),
    ({"eval_samples": 0}, "--eval-samples"),
    ({"eval_every": -1}, "--eval-every: must be a non-negative integer"),
    ({"seed": -1}, "--seed"),
    ({"steps": 2.5}, "--steps"),
    ({"steps": True}, "--steps"),
    ({"lr": 0.0}, "--lr: must be a positive number"),
    ({"lr": float("nan")}, "--lr"),
    ({"weight_decay": -0.1}, "--weight-decay"),
    ({"vgg_weight": float("inf")}, "--vgg-weight"),
    ({"steps": 3, "epochs": 2}, "--steps and --epochs"),
    ({"preset": "huge"}, "--preset: unknown preset 'huge'"),
    ({"ablation": "wo_everything"}, "--ablation"),
    ({"vgg_lights": 8, "relit_lights": 4}, "--vgg-lights: 8 exceeds --relit-lights 4"),
    ({"coordinator": "host:1234"}, "--coordinator, --num-processes and --process-id"),
    ({"coordinator": "h:1", "num_processes": 2, "process_id": 2}, "--process-id"),
    ({"num_processes": 0, "coordinator": "h:1", "process_id": 0}, "--num-processes"),
    ({"resume": "yes"}, "--resume"),
    ({"data": ""}, "--data"),
]


@pytest.mark.parametrize(("changes", "message"), BAD_CONFIGS)
def test_train_config_refuses_bad_values_naming_the_flag(changes, message, tmp_path):
    with pytest.raises(InputError, match="^" + message.replace("(", r"\(")) as error:
        TrainConfig(**{"data": tmp_path, "out": tmp_path / "run", **changes})
    assert "\n" not in str(error.value)


def test_train_config_defaults_and_paths():
    config = TrainConfig(data="d", out="o", dino="w.safetensors")
    assert config.data.name == "d" and config.dino.name == "w.safetensors" and config.vgg is None
    assert (config.preset, config.steps, config.lr, config.keep, config.eval_every) == (
        "small",
        None,
        1e-4,
        3,
        1000,
    )
    assert config.replace(steps=7).steps == 7 and config.steps is None
    with pytest.raises(InputError, match="--keep"):
        config.replace(keep=0)


def test_a_missing_weights_file_is_named_before_anything_is_written(synth_dataset, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(InputError, match=r"--vgg .*nope\.safetensors: no such file"):
        train.run(TrainConfig(data=synth_dataset, out=out, vgg=tmp_path / "nope.safetensors"))
    assert not out.exists()


def test_the_trained_resolution_is_recorded_and_the_difference_noted(
    synth_dataset, init_file, tmp_path, monkeypatch, capsys
):
    # As `small` (meant for 256²) on a 128² synth_dataset, but with the cheap tiny network: the tiny
    # preset is made to claim 256². No step runs: set up, then save.
    real_preset = config.preset
    monkeypatch.setattr(
        config, "preset", lambda *a, **k: dataclasses.replace(real_preset(*a, **k), resolution=256)
    )
    config_ = TrainConfig(
        data=synth_dataset,
        out=tmp_path / "run",
        preset="tiny",
        init=init_file,
        devices=1,
        eval_every=0,
    )
    session = session_lib.init_or_resume(config_)
    err = capsys.readouterr().err
    notes = [line for line in err.splitlines() if "resolution" in line]
    assert notes == [
        "note: training at the data's resolution 128x128 (the tiny preset is meant for 256x256)"
    ]
    saved = loop.save(session, 0)
    assert checkpoint.read_meta(saved)["config"]["resolution"] == 128
    # A checkpoint from before the fix (the preset's 256 recorded) still resumes; others do not.
    meta = checkpoint.read_meta(saved)
    meta["config"]["resolution"] = 256
    session_lib._check_resumable(session, meta, saved)
    meta["config"]["widths"] = [8] * 8
    with pytest.raises(InputError, match="different config"):
        session_lib._check_resumable(session, meta, saved)
