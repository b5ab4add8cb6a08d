"""The jitted train step: data parallelism (two processes), frozen DinoV2, a gradient for every
leaf, overfitting.

Every test shares one tiny model and one StepConfig, and one of two compiled 1-device steps: float64
with 4 samples at 128² (the reference of the data-parallel test, the DinoV2 test) or float32 with
one 256x128 sample (one run of it serves the every-leaf gradient and the overfitting tests).

Two processes joined by jax.distributed on loopback must train exactly like one device: each worker
(tests/_distributed_worker.py) has 2 CPU devices, so the global mesh has 4 devices in 2 processes,
each feeding half of the global batch and each device one quarter (the worker checks its shards);
the reference is this process on one device with the whole batch (same params, same batch, same
steps). One test thus covers data parallelism over the devices of a process and over processes.
"""

import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
from _distributed_worker import (
    SEED,
    STEPS,
    float64_params,
    make_batch,
    step_config,
    tiny_config,
)

from hafmat_jax import model, weights
from train.training import step

OVERFIT_STEPS = 30


@pytest.fixture(scope="module")
def tiny():
    """The tiny model's params in float64 (every test here runs under the x64 fixture)."""
    cfg = tiny_config()
    return cfg, float64_params(model.init_params(jax.random.key(SEED), cfg))


def _host(tree) -> dict:
    return weights.flatten_params(jax.tree_util.tree_map(np.asarray, tree))


def _train(params, batch, devices, steps, stop_below=0.0):
    """Up to `steps` steps on a mesh of `devices`, stopping once the loss is at most `stop_below`
    times the first one. Returns (the frozen params, AdamW's first moment and the metrics after
    the first step, on the host), the final state and every step's loss."""
    cfg = step_config(tiny_config())
    mesh = step.make_mesh(devices)
    state = step.replicate(step.init_state(params, cfg, jax.random.key(SEED)), mesh)
    train_step = step.make_train_step(cfg, mesh)
    sharded = step.shard_batch(batch, mesh, cfg.model)
    first, losses = None, []
    for i in range(steps):
        state, metrics = train_step(state, sharded)
        losses.append(float(metrics["loss"]))
        if i == 0:  # the old state was donated: copy what the checks need to the host now
            first = (_host(state.frozen), _host(state.opt_state[0].mu), metrics)
        if losses[-1] <= stop_below * losses[0]:
            break
    return first, state, losses


@pytest.fixture(scope="module")
def one_device(tiny):
    """STEPS steps of the whole batch on one device, float64: the trainable params on the host.
    The reference of the data-parallel test."""
    _, params = tiny
    with jax.enable_x64(True):
        _, state, _ = _train(params, make_batch(), jax.devices()[:1], STEPS)
        return _host(state.params)


def _assert_params_close(result: dict, reference: dict) -> None:
    """Every trainable leaf within 1e-5 of the reference, relative to the leaf's largest value."""
    assert result.keys() == reference.keys()
    errors = {}
    for name in reference:
        scale = max(float(np.abs(reference[name]).max()), 1e-12)
        errors[name] = float(np.abs(result[name] - reference[name]).max()) / scale
    worst = max(errors, key=errors.__getitem__)
    assert errors[worst] <= 1e-5, (worst, errors[worst])


WORKER = pathlib.Path(__file__).with_name("_distributed_worker.py")
WORKER_TIMEOUT_S = 420


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_of_two_devices_train_like_one_device(tiny, one_device, tmp_path):
    try:
        socket.create_server(("127.0.0.1", 0)).close()
    except OSError as e:
        pytest.skip(f"cannot listen on loopback 127.0.0.1: {e}")
    _, params = tiny
    weights.save_params(tmp_path / "init.safetensors", params)
    out = tmp_path / "result.safetensors"
    flags = ["--num-processes", "2", "--port", str(_free_port()),
             "--params", str(tmp_path / "init.safetensors"), "--out", str(out)]  # fmt: skip
    workers = [
        subprocess.Popen(
            [sys.executable, str(WORKER), "--process-id", str(i), *flags],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    logs = []
    try:
        for worker in workers:
            output, _ = worker.communicate(timeout=WORKER_TIMEOUT_S)
            logs.append(output)
    finally:
        for worker in workers:
            if worker.poll() is None:
                worker.kill()
    for i, worker in enumerate(workers):
        assert worker.returncode == 0, f"worker {i} failed:\n{logs[i][-3000:]}"
    _assert_params_close(weights.flatten_params(weights.load_params(out)), one_device)


@pytest.mark.slow
def test_dino_is_frozen_and_not_in_the_optimiser_state(tiny, x64):
    cfg, params = tiny
    assert "dino" in params
    state = step.init_state(params, step_config(cfg), jax.random.key(SEED))
    assert "dino" not in state.params and "dino" in state.frozen
    # No AdamW state for DinoV2 ("bottleneck/dino_proj" is a trainable projection, not DinoV2).
    assert not any("dino" in name.split("/") for name in _host(state.opt_state))
    (frozen, _, metrics), after, _ = _train(params, make_batch(), jax.devices()[:1], 1)
    assert int(after.step) == 1
    assert all(np.isfinite(float(v)) for v in metrics.values())
    for name, value in _host({"dino": params["dino"]}).items():
        np.testing.assert_array_equal(frozen[name], value, err_msg=name)


@pytest.fixture(scope="module")
def one_sample_run(tiny):
    """Up to OVERFIT_STEPS float32 steps on one 256x128 sample (one device, batch 1), stopping
    once the loss is down to a tenth: the first step's gradient and every step's loss.

    At 128² the deep fusion would attend over a single token: eq. 8's softmax is then 1 whatever
    the query, and the bottleneck path (feature block 8, the DinoV2 projection) gets no gradient
    at all, a property of eq. 8 at that size, not of the step. At 256x128 it has two keys.
    """
    _, params = tiny
    params = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params)
    batch = make_batch(1, resolution=256, width=128, seed=7, dtype=np.float32)
    (_, first_mu, _), state, losses = _train(
        params, batch, jax.devices()[:1], OVERFIT_STEPS, stop_below=0.1
    )
    return {"trainable": _host(state.params), "first_mu": first_mu, "losses": losses}


@pytest.mark.slow
def test_every_trainable_leaf_gets_a_finite_nonzero_gradient(one_sample_run):
    # Through the training loss, so this is also the model's every-leaf gradient test (the frozen
    # DinoV2's zero gradient is tests/test_model.py's). AdamW's first moment after one step from
    # zero is (1 - b1) times the gradient, so it is zero or non-finite exactly where that is.
    gradients = one_sample_run["first_mu"]
    assert gradients.keys() == one_sample_run["trainable"].keys()
    for name, gradient in gradients.items():
        assert np.isfinite(gradient).all(), name
        assert np.abs(gradient).max() > 0, f"{name} gets no gradient"


@pytest.mark.slow
def test_tiny_model_overfits_one_sample(one_sample_run):
    losses = one_sample_run["losses"]
    assert all(np.isfinite(losses)), losses
    assert losses[-1] <= 0.1 * losses[0], losses
