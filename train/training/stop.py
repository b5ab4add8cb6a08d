"""Stopping a run on SIGINT (Ctrl-C) or SIGTERM (cluster preemption), and what to say then.

Before the first step has finished there is nothing to save: a signal ends the process at once
(`hafmat_jax.interrupts`). After it, the first signal asks the loop to finish the step in
flight, save and stop; a second ends the process at once, the last checkpoint intact.
"""

from __future__ import annotations

import contextlib
import shlex

from hafmat_jax import interrupts
from train.training import checkpoint as ckpt


def resume_hint(run_dir) -> str:
    """How to continue a stopped run, in the terms of the command that started it."""
    argv = interrupts.command()
    if argv and len(argv) > 1 and argv[1] == "train":
        return "continue with: " + shlex.join(argv if "--resume" in argv else [*argv, "--resume"])
    if argv and len(argv) > 1 and argv[1] in ("ablate", "demo"):
        return "continue by running the same command again (it resumes): " + shlex.join(argv)
    return f"continue with train.run(config.replace(resume=True)) (run folder {run_dir})"


def saved_state(run_dir) -> str:
    """The latest checkpoint of a run folder, in words."""
    latest = ckpt.latest_checkpoint(run_dir)
    return f"the latest checkpoint is {latest}" if latest else "no checkpoint was written yet"


def nothing_saved(when: str, run_dir) -> str:
    """What a signal that ends a run with no unsaved step says after `stopped by SIGTERM: `."""
    return f"{when}, nothing to save; {saved_state(run_dir)}; {resume_hint(run_dir)}"


class StopRequest:
    """The run's SIGINT and SIGTERM (`hafmat_jax.interrupts`).

    Until `arm()` (the loop calls it once a step has finished: there is work to save) a signal
    ends the process at once, saying there was nothing to save; this is what stops a run while
    XLA compiles its first step, which does not return to Python for tens of seconds. Once armed,
    the first signal is a flag the loop checks between steps (it saves and stops); a second
    ends the process at once, the last checkpoint intact (checkpoints are written atomically).
    """

    SIGNALS = interrupts.SIGNALS

    def __init__(self, run_dir=None, first_step: int = 1):
        self._run_dir = run_dir
        self._first_step = first_step
        self._deferral = interrupts.Deferral(note=self._abort_note)
        self._stack = contextlib.ExitStack()

    @property
    def signal(self) -> int | None:
        return self._deferral.signal

    @property
    def requested(self) -> bool:
        """Whether a signal asked the loop to stop (after the watcher has seen every signal)."""
        interrupts.settle()
        return self._deferral.requested

    def arm(self) -> None:
        self._deferral.armed = True

    def _start_up_note(self) -> str:
        return nothing_saved(f"before step {self._first_step} finished", self._run_dir)

    def _abort_note(self) -> str:
        return f"the step in flight is lost; {saved_state(self._run_dir)}; " + resume_hint(
            self._run_dir
        )

    def __enter__(self):
        self._stack.enter_context(interrupts.deferring(self._deferral))
        self._stack.enter_context(interrupts.noting(self._start_up_note))
        return self

    def __exit__(self, *exc_info):
        self._stack.close()
