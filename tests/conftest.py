"""Shared test set-up.

Four simulated CPU devices are requested before JAX starts so the data-parallel tests can run on a
CPU-only machine; everything else runs on device 0 as usual.

Many tests train the same tiny step (in this process and in `hafmat` subprocesses), so one
persistent XLA compilation cache is shared by the whole test run: both xdist workers and their
subprocesses (through the environment). A cached executable is the same program XLA would
compile again, so results do not change; only compile time is saved.
"""

import os
import tempfile

_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"hafmat-jax-cache-{_RUN}")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", 4)

import pathlib  # noqa: E402

import pytest  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures"


@pytest.fixture
def x64():
    """Run the test body with float64 enabled (gradient checks and numerical references)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="session")
def fixtures_dir():
    return FIXTURES


@pytest.fixture(scope="session")
def synth_dataset(tmp_path_factory):
    """A tiny synthetic dataset (128², 3 subjects x 2 views, seed 3), read-only, for all tests."""
    from train import synth

    root = tmp_path_factory.mktemp("synth") / "data"
    synth.generate(root, subjects=3, views=2, resolution=128, seed=3, progress=False)
    return root


@pytest.fixture(scope="session")
def untrained_run(tmp_path_factory):
    """A run folder with one checkpoint of the tiny image-guided model (untrained weights)."""
    import numpy as np

    from hafmat_jax import config, model
    from train import checkpoint

    run = tmp_path_factory.mktemp("run")
    cfg = config.ablation(config.preset("tiny"), "wo_pguid")
    params = model.init_params(jax.random.key(0), cfg)
    meta = {
        "format": checkpoint.CHECKPOINT_FORMAT, "step": 0, "preset": "tiny",
        "ablation": "wo_pguid", "config": config.to_dict(cfg),
    }  # fmt: skip
    checkpoint.save_checkpoint(run, params, {"count": np.zeros((), np.int32)}, meta)
    return run
