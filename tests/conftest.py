"""Shared test set-up.

Four simulated CPU devices are requested before JAX starts so that device selection can be tested
on a CPU-only machine; everything else runs on device 0 as usual. The request is an environment
variable (`JAX_NUM_CPU_DEVICES`), so the `hafmat` subprocesses the tests start see the same four
devices: XLA keys a compiled program on the devices of the process, so only then can a subprocess
reuse a program this process compiled (and the other way round).

Many tests train the same tiny step (in this process and in `hafmat` subprocesses), so one
persistent XLA compilation cache is shared by the whole test run: both xdist workers and their
subprocesses (through the environment). Every program goes in, however quickly it compiled: XLA:CPU
takes about 50 ms even for one elementwise op, and every new process would compile the same few
hundred small ones again (initialising a model alone is about 60). A cached executable is the same
program XLA would compile again, so results do not change; only compile time is saved.

What the two xdist workers would otherwise both compute at once (the session dataset, `TINY_RUN`'s
step) is made once per test run under a file lock (`once_per_test_run`), and the slowest files are
collected first (`SLOWEST_FILES`) so that `--dist loadfile` starts them first.
"""

import contextlib
import fcntl
import os
import tempfile

_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"hafmat-jax-cache-{_RUN}")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# JAX would also point XLA's GPU autotune cache into that folder (a compile option, so part of the
# cache key). No GPU here: leave XLA's own caches off.
os.environ.setdefault("JAX_PERSISTENT_CACHE_ENABLE_XLA_CACHES", "none")
# XLA's backend (LLVM) optimisation level 1 instead of the default 2: the same HLO programs (XLA's
# own passes are unchanged, floating-point semantics too: no fast-math either way), compiled about
# 15% faster, and the test run is mostly compiling (a tiny training step takes 5% longer to run).
# Through the environment, so `hafmat` subprocesses compile (and cache) the same executables.
_XLA_FLAGS = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _XLA_FLAGS:
    os.environ["XLA_FLAGS"] = f"{_XLA_FLAGS} --xla_backend_optimization_level=1".strip()
SIMULATED_DEVICES = 4
os.environ["JAX_NUM_CPU_DEVICES"] = str(SIMULATED_DEVICES)

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", SIMULATED_DEVICES)  # in case jax was imported earlier

import pathlib  # noqa: E402

import pytest  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures"

TINY_RUN = {"preset": "tiny", "devices": 1, "batch_per_device": 1, "relit_lights": 4}
"""The training set-up of every test that runs `hafmat train` / `train.run` on `synth_dataset` (the
README's API example spells the same one, test_readme checks). Together with the default learning
rate and VGG term off it is one XLA program, compiled once per test run and reused from the
persistent cache by every such test, in this process and in subprocesses. Compiling it takes about
20 s on an idle 2-core box (30-45 s under the test run's load), so a test that needs another set-up
should say why."""


def tiny_run_flags() -> list[str]:
    """`TINY_RUN` as `hafmat train` flags."""
    flags = []
    for name, value in TINY_RUN.items():
        flags += [f"--{name.replace('_', '-')}", str(value)]
    return flags


@pytest.fixture
def x64():
    """Run the test body with float64 enabled (gradient checks and numerical references)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="session")
def fixtures_dir():
    return FIXTURES


@contextlib.contextmanager
def once_per_test_run(name: str):
    """Hold the test run's lock `name` (both xdist workers take turns).

    For work that the first worker does and the second then reuses (a dataset on disk, a program
    in the compilation cache): run concurrently on 2 cores, each copy would take twice as long.
    """
    path = pathlib.Path(tempfile.gettempdir()) / f"hafmat-{_RUN}-{name}.lock"
    with open(path, "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def synth_dataset():
    """A tiny synthetic dataset (128², 3 subjects x 2 views, seed 3), read-only, for all tests.

    Written once per test run (by whichever xdist worker asks first) next to the compile cache.
    """
    from train import synth

    root = pathlib.Path(tempfile.gettempdir()) / f"hafmat-synth-{_RUN}"
    with once_per_test_run("synth"):
        if not (root / "meta.json").is_file():  # generate() writes meta.json last, atomically
            synth.generate(
                root, subjects=3, views=2, resolution=128, seed=3, overwrite=True, progress=False
            )
    return root


@pytest.fixture(scope="session")
def tiny_run_data(synth_dataset, tmp_path_factory):
    """`synth_dataset`, once `TINY_RUN`'s training step on it is compiled into the test run's
    cache (the first worker compiles it, the other then loads it). Tests that train `TINY_RUN`
    ask for this instead of `synth_dataset`: their first step is then a cache hit."""
    from train.training import loop
    from train.training.config import TrainConfig

    out = tmp_path_factory.mktemp("tiny_run") / "run"
    with once_per_test_run("tiny-run-step"):
        config = TrainConfig(
            data=synth_dataset, out=out, **TINY_RUN, steps=1, eval_every=0, progress=False
        )
        loop.run(config)
    return synth_dataset


def save_untrained_run(run: pathlib.Path, ablation: str, prior_head: str = "paper"):
    """Write into `run` one checkpoint of the tiny preset with `ablation` and `prior_head`
    (untrained weights, seed 0), as a run folder `load_model` reads; returns `run`."""
    import dataclasses

    import numpy as np

    from hafmat_jax import config, model
    from train.training import checkpoint

    cfg = config.ablation(config.preset("tiny"), ablation)
    cfg = dataclasses.replace(cfg, prior_head=prior_head)
    params = model.init_params(jax.random.key(0), cfg)
    meta = {
        "format": checkpoint.CHECKPOINT_FORMAT,
        "step": 0,
        "preset": "tiny",
        "ablation": ablation,
        "config": config.to_dict(cfg),
    }
    checkpoint.save_checkpoint(run, params, {"count": np.zeros((), np.int32)}, meta)
    return run


@pytest.fixture(scope="session")
def untrained_run(tmp_path_factory):
    """A run folder with one checkpoint of the tiny image-guided model (untrained weights)."""
    return save_untrained_run(tmp_path_factory.mktemp("run"), "wo_pguid")


SLOWEST_FILES = (
    "test_step.py",
    "test_faults.py",
    "test_render_grads.py",
    "test_body_fit.py",
    "test_render_vjp.py",
    "test_nn.py",
    "test_model.py",
    "test_render.py",
    "test_synth.py",
    "test_lighting.py",
    "test_losses.py",
    "test_bsdf_grads.py",
    "test_readme.py",
    "test_commands.py",
    "test_envmap.py",
    "test_benchmark.py",
    "test_photo_guidance.py",
)
"""Test files taking 35 s or more of a 2-core run (measured 2026-12-15, the body fit's, the
render rule's and the photo guidance's added 2026-12-18), slowest first."""


def pytest_configure(config):
    # pytest-xdist >= 3.8 hands out the files of `--dist loadfile` by number of tests unless told
    # to keep the collection order (which puts the slowest first, below).
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(items):
    """Collect the slowest files first. `--dist loadfile` then hands them to the xdist workers
    first: a long file started last would leave one worker running it alone at the end."""
    rank = {name: index for index, name in enumerate(SLOWEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def pytest_sessionfinish(session, exitstatus):
    """Free JAX's compiled programs and collect the heap before an xdist worker says it has
    finished. The controller then closes the worker, and execnet sends a worker still busy 5 s
    later a SIGINT; pytest's last garbage collection (at unconfigure, after `workerfinished`),
    in which JAX's gc callback frees this run's programs, could take that long on a loaded box,
    and the SIGINT landed inside the callback as a `PytestUnraisableExceptionWarning ...
    KeyboardInterrupt` at the end of a passing run. Here, before xdist's own hook sends
    `workerfinished` (it wraps this one), the same work is done while no clock runs."""
    import gc

    jax.clear_caches()
    gc.collect()
