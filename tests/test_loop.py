"""The training loop: checkpoints, bit-exact resume, crash-safe saves, NaN stop, Ctrl-C, the CLI.

The runs use the tiny preset on a small synthetic dataset at 128², 4 rig lights and the step tests'
StepConfig, so the step compiled for test_step.py is reused when both files run together.
"""

import json
import os
import signal

import jax
import numpy as np
import pytest
from _distributed_worker import BATCH, SEED, step_config

from hafmat_jax import config, model, weights
from hafmat_jax.errors import InputError
from train import cli, loop, synth
from train import step as step_lib

LR = step_config(config.preset("tiny")).learning_rate


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "synthetic"
    # 5 subjects x 2 views, 1 subject held out: 8 training samples = 2 steps per epoch at batch 4.
    synth.generate(
        root, subjects=5, views=2, resolution=128, seed=0, test_fraction=0.2, progress=False
    )
    return root


@pytest.fixture(scope="module")
def init_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("init") / "params.safetensors"
    weights.save_params(path, model.init_params(jax.random.key(SEED), config.preset("tiny")))
    return path


def _args(dataset, out, init_file, *extra):
    return [
        "train", "--data", str(dataset), "--out", str(out), "--preset", "tiny",
        "--devices", "1", "--batch-per-device", str(BATCH), "--relit-lights", "4",
        "--lr", str(LR), "--init", str(init_file), "--no-progress", "--log-every", "1",
        "--eval-every", "0", *extra,
    ]  # fmt: skip


def _arrays(path):
    return weights.flatten_params(weights.load_params(path))


def _assert_same_checkpoint(a, b):
    for name in ("params.safetensors", "opt_state.safetensors"):
        left, right = _arrays(a / name), _arrays(b / name)
        assert left.keys() == right.keys()
        for key in left:
            np.testing.assert_array_equal(left[key], right[key], err_msg=f"{name}:{key}")


def test_resume_is_bit_identical_to_an_uninterrupted_run(dataset, init_file, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert cli.main(_args(dataset, straight, init_file, "--steps", "5", "--eval-every", "5",
                          "--eval-samples", "2")) == 0  # fmt: skip
    assert cli.main(_args(dataset, resumed, init_file, "--steps", "3")) == 0
    # Step 3 is the middle of epoch 1: the data order position must be restored too.
    meta = loop.read_meta(loop.latest_checkpoint(resumed))
    assert (meta["step"], meta["data"]["epoch"], meta["data"]["position"]) == (3, 1, 1)
    assert cli.main(_args(dataset, resumed, init_file, "--steps", "5", "--resume")) == 0

    final = loop.latest_checkpoint(straight)
    assert final.name == "step_00000005"
    assert (straight / "checkpoints" / "latest").read_text().strip() == "step_00000005"
    _assert_same_checkpoint(final, loop.latest_checkpoint(resumed))
    meta = loop.read_meta(final)
    assert meta["seed"] == 0 and meta["config"] == config.to_dict(config.preset("tiny"))
    assert meta["data"] == {"epoch": 2, "position": 1, "steps_per_epoch": 2, "global_batch": 4,
                            "samples_seen": 20}  # fmt: skip
    # The checkpoint's params are the full model params, DinoV2 included, and load as such.
    template = jax.eval_shape(
        lambda key: model.init_params(key, config.preset("tiny")), jax.random.key(0)
    )
    params = weights.load_params(final / "params.safetensors", like=template)
    dino_init = weights.load_params(init_file, like=template)["dino"]
    jax.tree_util.tree_map(np.testing.assert_array_equal, params["dino"], dino_init)

    records = [json.loads(line) for line in (straight / loop.METRICS_FILE).read_text().splitlines()]
    train_records = [r for r in records if "loss" in r]
    assert [r["step"] for r in train_records] == [1, 2, 3, 4, 5]
    assert all(np.isfinite(r["loss"]) and r["images_per_s"] > 0 for r in train_records)
    evals = [r["eval"] for r in records if "eval" in r]
    assert len(evals) == 1 and set(evals[0]) >= {"psnr_normal", "psnr_sss", "psnr_material"}
    assert all(np.isfinite(v) for v in evals[0].values())


def test_existing_run_needs_resume_and_bad_flags_exit_2(dataset, init_file, tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints" / "step_00000001").mkdir(parents=True)
    for name in ("params.safetensors", "opt_state.safetensors", "meta.json"):
        (out / "checkpoints" / "step_00000001" / name).write_text("x")
    (out / "checkpoints" / "latest").write_text("step_00000001\n")
    assert cli.main(_args(dataset, out, init_file, "--steps", "1")) == 2
    assert "--resume" in capsys.readouterr().err
    assert cli.main(_args(dataset, tmp_path / "b", init_file, "--devices", "64")) == 2
    assert "--devices 64" in capsys.readouterr().err
    assert cli.main(_args(dataset, tmp_path / "c", init_file, "--steps", "0")) == 2
    assert "--steps" in capsys.readouterr().err


def _small_state():
    params = {"a": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}, "b": np.ones(2, np.float32)}
    return params, {"mu": params, "count": np.asarray(3, np.int32)}


def test_a_crash_mid_save_leaves_the_previous_checkpoint_loadable(tmp_path, monkeypatch):
    params, opt_state = _small_state()
    meta = {"format": loop.CHECKPOINT_FORMAT, "step": 1}
    good = loop.save_checkpoint(tmp_path, params, opt_state, meta)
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
        loop.save_checkpoint(tmp_path, {**params, **broken}, opt_state, {**meta, "step": 2})
    monkeypatch.setattr(weights, "save_params", real_save)

    assert loop.latest_checkpoint(tmp_path) == good
    assert not (tmp_path / "checkpoints" / "step_00000002").exists()
    restored = weights.load_params(good / "params.safetensors", like=params)
    np.testing.assert_array_equal(restored["b"], params["b"])
    assert loop.read_meta(good)["step"] == 1
    # The next complete save supersedes it and clears the debris.
    newer = loop.save_checkpoint(tmp_path, params, opt_state, {**meta, "step": 3})
    loop._prune(tmp_path, keep=1)
    assert loop.latest_checkpoint(tmp_path) == newer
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


def test_nan_loss_stops_naming_the_step_and_keeps_the_last_good_checkpoint(
    dataset, init_file, tmp_path, monkeypatch, capsys
):
    def poison(batch):
        batch["image"] = np.full_like(batch["image"], np.nan)
        return batch

    _patch_batches(monkeypatch, 3, poison)
    out = tmp_path / "nan"
    assert cli.main(_args(dataset, out, init_file, "--steps", "5", "--checkpoint-every", "2")) == 1
    err = capsys.readouterr().err
    assert "loss is nan at step 3" in err
    assert loop.latest_checkpoint(out).name == "step_00000002"
    params = _arrays(loop.latest_checkpoint(out) / "params.safetensors")
    assert all(np.isfinite(v).all() for v in params.values())


def test_ctrl_c_saves_and_exits(dataset, init_file, tmp_path, monkeypatch, capsys):
    def interrupt(batch):
        os.kill(os.getpid(), signal.SIGINT)
        return batch

    _patch_batches(monkeypatch, 2, interrupt)
    out = tmp_path / "interrupted"
    assert cli.main(_args(dataset, out, init_file, "--steps", "5")) == 130
    assert "interrupted" in capsys.readouterr().err
    meta = loop.read_meta(loop.latest_checkpoint(out))
    assert meta["step"] == 2


def test_start_jax_refuses_more_devices_than_exist():
    with pytest.raises(InputError, match="--devices 99"):
        loop.select_devices(99)
    assert len(loop.select_devices(2)) == 2


def test_devices_flag_asks_xla_for_host_devices_before_jax_starts():
    import subprocess
    import sys

    code = "from train import loop; loop.start_jax(3); import jax; print(len(jax.devices()))"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "3"
