"""The training loop behind `train.run`: set up or resume a run, then step, log and checkpoint.

``run(TrainConfig) -> RunResult`` is the one entry point: `hafmat train`, `hafmat ablate`,
`hafmat demo` and the tests all call it. It is `session.init_or_resume(config)` (data, model,
mesh, the jitted step and the state, fresh or from the run folder's latest checkpoint) followed
by `train_steps(session)`.

A run folder RUN holds ``metrics.jsonl`` (one JSON object per logged step, and one per held-out
evaluation) and ``checkpoints/`` (see `train.training.checkpoint`). With ``resume=True`` the params,
optimiser state, PRNG key and the position in the data order are restored, so the resumed run is
bit-identical to one that never stopped. A NaN/inf loss stops the run (exit code 1) with a message
naming the step, leaving the last good checkpoint in place; SIGINT (Ctrl-C) or SIGTERM (cluster
preemption) finishes the step in flight, saves and stops (exit code 130 or 143), naming the
command that continues the run; before the first step has finished (start-up, XLA compiling the
step) there is nothing to save and it ends the process at once (`train.training.stop`); a file
that fails to decode stops the run after saving the last finished step (exit code 2); a checkpoint
that cannot be written (a full disk) stops it with exit code 3, the previous checkpoint intact.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import pathlib
import signal
import time
from typing import NamedTuple

from hafmat_jax import interrupts
from hafmat_jax.errors import InputError
from train.console import Console
from train.training import checkpoint as ckpt
from train.training import stop as stop_lib
from train.training.config import TrainConfig
from train.training.session import Session, init_or_resume

METRICS_FILE = "metrics.jsonl"

EXIT_DONE = 0
EXIT_NONFINITE_LOSS = 1
EXIT_BAD_DATA = 2
EXIT_WRITE_FAILED = 3
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
_EXIT_FOR_SIGNAL: dict[int, int] = {
    signal.SIGINT: EXIT_INTERRUPTED,
    signal.SIGTERM: EXIT_TERMINATED,
}


class RunResult(NamedTuple):
    """What `run` did.

    Attributes:
        run_dir: the run folder.
        step: the step the run stopped at.
        checkpoint: the latest checkpoint folder (None only if none was ever written).
        metrics: the last logged training metrics ({"loss", "material", ...}; empty if no step
            ran).
        evaluation: the last held-out PSNR ({"psnr_normal", ..., "psnr_material"}; empty if none).
        exit_code: 0 finished (or nothing to do), 1 stopped at a non-finite loss, 2 stopped at a
            file that failed to decode (after saving), 3 a checkpoint could not be written (disk
            full), 130 stopped by SIGINT (Ctrl-C) and 143 by SIGTERM after saving.
    """

    run_dir: pathlib.Path
    step: int
    checkpoint: pathlib.Path | None
    metrics: dict[str, float]
    evaluation: dict[str, float]
    exit_code: int


def run(config: TrainConfig, console: Console | None = None) -> RunResult:
    """Train as `config` says: set up (or resume), step, log, checkpoint.

    Args:
        config: the TrainConfig.
        console: where the run reports (default: a new one on stderr); runs that share one show
            their shared notes once.

    Returns:
        The RunResult (its exit_code says whether the run finished).

    Raises:
        InputError: bad data, files or flags (before anything is written).
    """
    from train.training import devices

    # A signal during set-up (data, model, state) ends the process at once, saying so.
    with interrupts.noting(lambda: stop_lib.nothing_saved("during set-up", config.out)):
        devices.start_jax(
            config.devices, config.coordinator, config.num_processes, config.process_id
        )
        session = init_or_resume(config, console)
    return train_steps(session)


def train_or_raise(config: TrainConfig, console: Console | None = None) -> RunResult:
    """`run(config)`, raising unless the run finished (for the commands built on training).

    Raises:
        InputError: the run stopped early (a non-finite loss, Ctrl-C); its message says so.
    """
    result = run(config, console)
    if result.exit_code != 0:
        raise InputError(f"training in {config.out} stopped with exit code {result.exit_code}")
    return result


def save(session: Session, step: int) -> pathlib.Path | None:
    """Checkpoint the current state (process 0 writes and prunes; every process waits for it)."""
    import jax
    from jax.experimental import multihost_utils

    from train.training import step as step_lib

    path = None
    if session.is_main:
        state = session.state
        params = step_lib.model_params(state.params, state.frozen)
        meta = ckpt.checkpoint_meta(session, step)
        path = ckpt.save_checkpoint(session.run_dir, params, state.opt_state, meta)
        ckpt.prune_checkpoints(session.run_dir, session.config.keep)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(f"checkpoint {step}")
    return path


def _log(session: Session, record: dict) -> None:
    """Append one JSON line to RUN/metrics.jsonl (process 0)."""
    if session.is_main:
        path = session.run_dir / METRICS_FILE
        try:
            with open(path, "a") as file:
                file.write(json.dumps(record, sort_keys=True) + "\n")
        except OSError as e:
            what = "disk full" if e.errno == errno.ENOSPC else (e.strerror or str(e))
            failure = ckpt.CheckpointWriteError(f"{what} while writing {path}")
            failure.errno = e.errno
            raise failure from e


@dataclasses.dataclass
class _Stepping:
    """Where `train_steps` is: the step reached, the last one saved, what was last logged."""

    session: Session
    current: int
    last_saved: int | None
    metrics: dict[str, float] = dataclasses.field(default_factory=dict)
    evaluation: dict[str, float] = dataclasses.field(default_factory=dict)
    window_start: float = dataclasses.field(default_factory=time.perf_counter)
    window_steps: int = 0

    def result(self, code: int) -> RunResult:
        latest = ckpt.latest_checkpoint(self.session.run_dir)
        return RunResult(
            self.session.run_dir, self.current, latest, self.metrics, self.evaluation, code
        )

    def save_unsaved(self) -> str:
        """Save the current step unless it is saved already; where it is, for a message."""
        if self.last_saved != self.current:
            save(self.session, self.current)
        return str(ckpt.latest_checkpoint(self.session.run_dir))


def train_steps(session: Session) -> RunResult:
    """Step a session to its `total_steps`, logging and checkpointing on the way.

    Returns:
        The RunResult: exit_code 0 (finished or nothing to do), 1 (non-finite loss), 2 (a file
        failed to decode; the last finished step was saved), 3 (a checkpoint or log could not be
        written, e.g. disk full; the previous checkpoint is intact), 130 (SIGINT) or 143 (SIGTERM;
        the step in flight was finished and saved).
    """
    import jax

    from train import data
    from train.training import step

    config, console = session.config, session.console
    run_dir = session.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    start = int(ckpt.to_host(session.state.step))
    saved = start if ckpt.latest_checkpoint(run_dir) is not None else None
    stepping = _Stepping(session, start, saved)
    if start >= session.total_steps:
        if session.is_main:
            print(f"nothing to do: already at step {start} of {session.total_steps}")
        return stepping.result(EXIT_DONE)
    batches = data.iterate(
        session.train_set,
        session.local_batch,
        config.seed,
        start // session.steps_per_epoch,
        start % session.steps_per_epoch,
        shard=session.shard,
    )
    bar = console.progress(
        session.total_steps,
        "train",
        "step",
        config.progress and session.is_main,
        every=max(config.log_every, -(-session.total_steps // 100)),
        initial=start,
    )
    try:
        with stop_lib.StopRequest(run_dir, start + 1) as stop:
            while stepping.current < session.total_steps:
                try:
                    epoch, position, batch = next(batches)
                except data.BadSampleError as e:
                    return _stop_at_bad_data(stepping, e)
                sharded = step.shard_batch(batch, session.mesh, session.model_config)
                session.state, metrics = session.train_step(session.state, sharded)
                loss = float(ckpt.to_host(metrics["loss"]))
                stepping.current += 1
                stepping.window_steps += 1
                stop.arm()  # from here on there is a step to save
                if not math.isfinite(loss):
                    return _stop_at_non_finite_loss(stepping, loss, epoch, position)
                _after_step(stepping, metrics, loss, epoch, bar)
                if stop.requested:
                    return _stop_on_signal(stepping, stop.signal)
    except ckpt.CheckpointWriteError as e:
        console.error(f"{e}; stopping at step {stepping.current}")
        return stepping.result(EXIT_WRITE_FAILED)
    finally:
        bar.close()
        batches.close()
    jax.block_until_ready(session.state)
    if session.is_main:
        print(f"done: step {stepping.current}, checkpoint {ckpt.latest_checkpoint(run_dir)}")
    return stepping.result(EXIT_DONE)


def _stop_at_bad_data(stepping: _Stepping, error: Exception) -> RunResult:
    """Save the last finished step and stop: a file of the next batch failed to decode."""
    session, current = stepping.session, stepping.current
    where = (
        f"step {current + 1} (epoch {current // session.steps_per_epoch}, batch "
        f"{current % session.steps_per_epoch})"
    )
    kept = f"saved step {current} to {stepping.save_unsaved()}" if current else "no step ran"
    session.console.error(f"bad data at {where}: {error}; {kept}")
    return stepping.result(EXIT_BAD_DATA)


def _stop_at_non_finite_loss(stepping: _Stepping, loss: float, epoch: int, position: int):
    """Stop without saving: the last good checkpoint stays the latest."""
    kept = ckpt.latest_checkpoint(stepping.session.run_dir)
    stepping.session.console.error(
        f"loss is {loss} at step {stepping.current} (epoch {epoch}, batch {position}); stopping. "
        f"Last good checkpoint: {kept or 'none'}"
    )
    return stepping.result(EXIT_NONFINITE_LOSS)


def _stop_on_signal(stepping: _Stepping, signum: int) -> RunResult:
    """Save the step just finished and stop: SIGINT or SIGTERM asked for it."""
    name = signal.Signals(signum).name
    stepping.session.console.say(
        f"stopped by {name}: saved step {stepping.current} to {stepping.save_unsaved()}; "
        + stop_lib.resume_hint(stepping.session.run_dir)
    )
    return stepping.result(_EXIT_FOR_SIGNAL[signum])


def _after_step(stepping: _Stepping, metrics: dict, loss: float, epoch: int, bar) -> None:
    """What follows a finished step: the progress bar, and when they are due the metrics line,
    the checkpoint and the held-out evaluation."""
    import numpy as np

    from train.training import held_out

    session, current = stepping.session, stepping.current
    config, last = session.config, stepping.current == session.total_steps
    elapsed = time.perf_counter() - stepping.window_start
    images_per_s = stepping.window_steps * session.global_batch / max(elapsed, 1e-9)
    bar.update(1, loss=f"{loss:.4f}", img_s=f"{images_per_s:.2f}")
    if current % config.log_every == 0 or last:
        stepping.metrics = {k: float(np.asarray(ckpt.to_host(v))) for k, v in metrics.items()}
        record = dict(stepping.metrics)
        record.update(step=current, epoch=epoch, images_per_s=images_per_s, time=time.time())
        _log(session, record)
        stepping.window_start, stepping.window_steps = time.perf_counter(), 0
    if current % config.checkpoint_every == 0 or last:
        save(session, current)
        stepping.last_saved = current
    if session.test_set is not None and (current % config.eval_every == 0 or last):
        stepping.evaluation = held_out.evaluate_held_out(session)
        _log(session, {"step": current, "eval": stepping.evaluation})
