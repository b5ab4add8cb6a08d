"""Ctrl-C and SIGTERM (hafmat_jax.interrupts): a prompt exit with one clear line, also while XLA
compiles, and a training loop's save-then-stop once it has a step to save.

Every signal here goes to a subprocess: a signal that ends a process would end pytest's. Nothing
is timed: a broken watcher would wait for a compile that takes minutes, which the `communicate`
timeouts turn into failures.
"""

import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import textwrap
import time

import pytest
from conftest import tiny_run_flags

from train.training import checkpoint

ROOT = pathlib.Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")


def _start(script: str, env=ENV, cwd=None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(script)],
        cwd=cwd,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )


def _read_until(process: subprocess.Popen, marker: str, timeout: float = 600) -> list[str]:
    """The output lines up to the first one starting with `marker` (the process still runs)."""
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    assert process.stdout is not None  # started with stdout=subprocess.PIPE
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            pytest.fail(f"the process ended before printing {marker!r}: {lines}")
        lines.append(line.rstrip("\n"))
        if line.startswith(marker):
            return lines
    process.kill()
    pytest.fail(f"no {marker!r} within {timeout} s: {lines}")


def _finish(process: subprocess.Popen, timeout: float) -> str:
    try:
        out, _ = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        out, _ = process.communicate()
        pytest.fail(f"still running {timeout} s after the signal:\n{out}")
    return out


#: A program whose XLA compile takes minutes (a scan unrolled 20000 times; lowering it, in Python,
#: takes about a second), run under the command line's signal handling.
SLOW_COMPILE = """
    from hafmat_jax import interrupts
    interrupts.install()
    import jax, jax.numpy as jnp
    from jax import lax

    def f(x):
        def body(c, _):
            return jnp.sin(c) * 1.0001 + jnp.cos(c * 0.5) - jnp.tanh(c) * jnp.exp(-c * c), None
        return lax.scan(body, x, None, length=20000, unroll=20000)[0]

    lowered = jax.jit(f).lower(jnp.ones(8))
    with interrupts.noting(lambda: "nothing to save"):
        print("compiling", flush=True)
        lowered.compile()
        print("compiled", flush=True)
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_an_xla_compile_ends_the_process_at_once(signum):
    process = _start(SLOW_COMPILE)
    _read_until(process, "compiling")
    time.sleep(0.5)  # well inside the compile
    process.send_signal(signum)
    out = _finish(process, timeout=30)
    name = signal.Signals(signum).name
    assert process.returncode == {signal.SIGINT: 130, signal.SIGTERM: 143}[signum], out
    assert out.strip().splitlines()[-1] == f"stopped by {name}: nothing to save"
    assert "compiled" not in out and "Traceback" not in out


def test_an_armed_deferral_records_the_first_signal_and_the_second_ends_the_process():
    process = _start("""
        import os, signal, time
        from hafmat_jax import interrupts
        interrupts.install()
        deferral = interrupts.Deferral(note=lambda: "the last checkpoint is kept")
        with interrupts.deferring(deferral):
            deferral.armed = True
            os.kill(os.getpid(), signal.SIGTERM)
            interrupts.settle()
            print("recorded", signal.Signals(deferral.signal).name, flush=True)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(60)
            print("still running", flush=True)
    """)
    out = _finish(process, timeout=30)
    assert process.returncode == 130, out
    lines = out.strip().splitlines()
    assert "recorded SIGTERM" in lines
    assert any(line.startswith("SIGTERM: finishing the step in flight") for line in lines)
    assert lines[-1] == "stopped by SIGINT again, at once: the last checkpoint is kept"
    assert "still running" not in out and "Traceback" not in out


def test_uninstall_restores_the_handlers_and_a_library_loop_installs_its_own():
    process = _start("""
        import signal
        from hafmat_jax import interrupts
        before = {s: signal.getsignal(s) for s in interrupts.SIGNALS}
        assert interrupts.install() and not interrupts.install()
        interrupts.uninstall()
        assert {s: signal.getsignal(s) for s in interrupts.SIGNALS} == before
        assert signal.set_wakeup_fd(-1) == -1
        with interrupts.deferring(interrupts.Deferral()):  # train.run from Python
            assert interrupts.installed()
        assert not interrupts.installed()
        assert {s: signal.getsignal(s) for s in interrupts.SIGNALS} == before
        print("ok")
    """)
    out = _finish(process, timeout=60)
    assert process.returncode == 0 and out.strip() == "ok", out


@pytest.mark.slow
def test_sigterm_while_train_compiles_its_first_step_ends_it_at_once(synth_dataset, tmp_path):
    """The step is compiled afresh (an empty compile cache): the signal lands in the compile."""
    out = tmp_path / "run"
    cache = tempfile.mkdtemp(dir=tmp_path)
    env = dict(ENV, JAX_COMPILATION_CACHE_DIR=cache)
    flags = ["train", "--data", str(synth_dataset), "--out", str(out), *tiny_run_flags(),
             "--steps", "3", "--eval-every", "0", "--no-progress"]  # fmt: skip
    process = subprocess.Popen(
        [sys.executable, "-m", "train.cli", *flags],
        cwd=tmp_path,
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    _read_until(process, "off:")  # the last line of the start summary: the first step is next
    time.sleep(3)  # its notes are printed, the step compiles (20-40 s on a 2-core CPU)
    process.send_signal(signal.SIGTERM)
    printed = _finish(process, timeout=60)
    assert process.returncode == 143, printed
    last = printed.strip().splitlines()[-1]
    # Into the compile, or (on a machine slowed to a crawl) still setting up: nothing to save.
    when = ("stopped by SIGTERM: before step 1 finished", "stopped by SIGTERM: during set-up")
    assert last.startswith(when) and ", nothing to save; no checkpoint was written yet" in last
    assert last.endswith(f"continue with: hafmat {' '.join(flags)} --resume"), last
    assert "Traceback" not in printed
    assert checkpoint.latest_checkpoint(out) is None
