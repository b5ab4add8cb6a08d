"""Two processes joined by jax.distributed on loopback train exactly like one process.

Each worker (tests/_distributed_worker.py) has 2 CPU devices, so the global mesh has 4 devices in 2
processes, each feeding half of the global batch. The reference is this process on its 4 simulated
CPU devices with the whole batch (same params, same batch, same steps).
"""

import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
from _distributed_worker import SEED, float64_params, make_batch, run_steps, tiny_config

from hafmat_jax import model, weights
from train import step

WORKER = pathlib.Path(__file__).with_name("_distributed_worker.py")
TIMEOUT_S = 420


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_run_matches_single_process(tmp_path, x64):
    try:
        socket.create_server(("127.0.0.1", 0)).close()
    except OSError as e:
        pytest.skip(f"cannot listen on loopback 127.0.0.1: {e}")
    cfg = tiny_config()
    params = float64_params(model.init_params(jax.random.key(SEED), cfg))
    weights.save_params(tmp_path / "init.safetensors", params)
    port = _free_port()
    out = tmp_path / "result.safetensors"
    env_args = ["--num-processes", "2", "--port", str(port)]
    files = ["--params", str(tmp_path / "init.safetensors"), "--out", str(out)]
    workers = [
        subprocess.Popen(
            [sys.executable, str(WORKER), "--process-id", str(i), *env_args, *files],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    # The reference runs while the workers start up and compile.
    reference = run_steps(params, make_batch(), step.make_mesh(jax.devices()[:4]))
    logs = []
    try:
        for worker in workers:
            output, _ = worker.communicate(timeout=TIMEOUT_S)
            logs.append(output)
    finally:
        for worker in workers:
            if worker.poll() is None:
                worker.kill()
    for i, worker in enumerate(workers):
        assert worker.returncode == 0, f"worker {i} failed:\n{logs[i][-3000:]}"
    result = weights.flatten_params(weights.load_params(out))
    assert result.keys() == reference.keys()
    for name in reference:
        scale = max(float(np.abs(reference[name]).max()), 1e-12)
        error = float(np.abs(result[name] - reference[name]).max()) / scale
        assert error <= 1e-5, (name, error)
