"""The jitted train step: data parallelism (two processes), frozen DinoV2, a gradient for every
leaf, overfitting.

Every test shares one tiny model, one StepConfig and (through make_train_step's cache) the compiled
1-device step: the reference of the data-parallel test, the DinoV2 test and the overfitting test.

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
    BATCH,
    SEED,
    STEPS,
    float64_params,
    make_batch,
    step_config,
    tiny_config,
)

from hafmat_jax import model, weights
from train import step

OVERFIT_STEPS = 30


@pytest.fixture(scope="module")
def tiny():
    """The tiny model's params in float64 (every test here runs under the x64 fixture)."""
    cfg = tiny_config()
    return cfg, float64_params(model.init_params(jax.random.key(SEED), cfg))


def _host(tree) -> dict:
    return weights.flatten_params(jax.tree_util.tree_map(np.asarray, tree))


def _train(params, batch, devices, steps):
    """`steps` steps on a mesh of `devices`; returns the state after the first and the last step."""
    cfg = step_config(tiny_config())
    mesh = step.make_mesh(devices)
    state = step.replicate(step.init_state(params, cfg, jax.random.key(SEED)), mesh)
    train_step = step.make_train_step(cfg, mesh)
    sharded = step.shard_batch(batch, mesh, cfg.model)
    first = None
    for i in range(steps):
        state, metrics = train_step(state, sharded)
        if i == 0:  # the old state was donated: copy what the checks need to the host now
            first = (_host(state.frozen), _host(state.opt_state[0].mu), metrics)
    return first, state, sharded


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
    worst = max(errors, key=errors.get)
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


@pytest.mark.slow
def test_every_trainable_leaf_gets_a_finite_nonzero_gradient(tiny):
    # Through the training loss, so this is also the model's every-leaf gradient test (the frozen
    # DinoV2's zero gradient is tests/test_model.py's).
    # At 256² the deep fusion attends over 2x2 tokens. At 128² it has a single key, so eq. 8's
    # softmax is 1 whatever the query and the bottleneck path (feature block 8, DinoV2 projection)
    # gets no gradient at all: a property of eq. 8 at that size, not of the step.
    cfg, params = tiny
    batch = make_batch(1, resolution=256, seed=3, dtype=np.float32)
    trainable, frozen = step.split_params(params)
    trainable = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), trainable)
    frozen = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), frozen)
    grad_fn = jax.jit(jax.grad(step.loss_and_metrics, has_aux=True), static_argnums=4)
    gradients, _ = grad_fn(trainable, frozen, batch, jax.random.key(0), step_config(cfg))
    gradients = _host(gradients)
    assert gradients.keys() == _host(trainable).keys()
    for name, gradient in gradients.items():
        assert np.isfinite(gradient).all(), name
        assert np.abs(gradient).max() > 0, f"{name} gets no gradient"


@pytest.mark.slow
def test_tiny_model_overfits_one_sample(tiny, x64):
    _, params = tiny
    one = make_batch(1, seed=7)
    # One sample repeated to the shared batch size: reuses the compiled 1-device step.
    batch = {k: np.repeat(v, BATCH, axis=0) for k, v in one.items()}
    cfg = step_config(tiny_config())
    mesh = step.make_mesh(jax.devices()[:1])
    state = step.replicate(step.init_state(params, cfg, jax.random.key(SEED)), mesh)
    train_step = step.make_train_step(cfg, mesh)
    sharded = step.shard_batch(batch, mesh, cfg.model)
    losses = []
    for _ in range(OVERFIT_STEPS):
        state, metrics = train_step(state, sharded)
        losses.append(float(metrics["loss"]))
        if losses[-1] <= 0.1 * losses[0]:
            break
    assert losses[-1] <= 0.1 * losses[0], losses
