"""Several `hafmat ablate` processes sharing one study: worker processes and row claims.

`start_workers` starts one copy of the command per CPU core, each pinned to its core;
`claim_row` makes sure each row is trained by one process at a time.
"""

from __future__ import annotations

import contextlib
import functools
import os
import pathlib
import socket
import sys
from collections.abc import Sequence

import jax

from train.console import Console

WORKER_ENV = "HAFMAT_ABLATE_WORKER"
"""Set in the environment of the worker processes `start_workers` starts (their index)."""


def start_workers(count: int | None, argv: Sequence[str], out_dir, console: Console) -> list:
    """Start the extra `ablate` processes of a study, one per CPU core, each pinned to its core.

    Two training processes pinned one per core train more images per second than one process
    using both (XLA:CPU's threads scale poorly on a few cores). This process pins itself to the
    first core and starts `count - 1` copies of the same command (with `--workers 1`) on the
    others; they share the rows through `claim_row`. Their output goes to OUT/worker_K.log.

    Args:
        count: processes in all; None: one per core when JAX runs on the CPU, else 1.
        argv: the `hafmat ablate` arguments (without the program name).
        out_dir: the study folder.
        console: where the workers' logs are named.

    Returns:
        The started subprocess.Popen objects (`join_workers` waits for them).
    """
    import subprocess

    if os.environ.get(WORKER_ENV) is not None or not hasattr(os, "sched_setaffinity"):
        return []
    cores = sorted(os.sched_getaffinity(0))
    if count is None:
        count = len(cores) if jax.default_backend() == "cpu" else 1
    count = min(count, len(cores))
    if count <= 1:
        return []
    os.sched_setaffinity(0, {cores[0]})
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    workers = []
    for index, core in enumerate(cores[1:count], start=1):
        log_path = out_dir / f"worker_{index}.log"
        command = [sys.executable, "-m", "train", *argv, "--workers", "1"]
        env = {**os.environ, WORKER_ENV: str(index)}
        with open(log_path, "a") as log_file:
            workers.append(
                subprocess.Popen(
                    command,
                    stdout=log_file,
                    stderr=subprocess.STDOUT,
                    env=env,
                    preexec_fn=functools.partial(os.sched_setaffinity, 0, {core}),
                )
            )
        console.say(f"[ablate] worker {index} on core {core}: {log_path}")
    console.say(f"[ablate] this process on core {cores[0]}")
    return workers


def join_workers(workers: Sequence, console: Console) -> None:
    """Wait for the processes `start_workers` started (a failed one is reported, not raised)."""
    for index, worker in enumerate(workers, start=1):
        code = worker.wait()
        if code:
            console.warn(f"ablate worker {index} exited with status {code} (see its log)")


LOCK_FILE = "ablate.lock"
"""Inside a run folder while an `ablate` process trains it: "HOST PID"."""


@contextlib.contextmanager
def claim_row(run_dir, console: Console | None = None):
    """Hold a study row for this process; yields False when another live process holds it.

    The claim is a file created exclusively (`LOCK_FILE`). A claim left by a process that no
    longer runs on this host (killed, machine restarted) is taken over; one from another host
    is respected until its file is deleted.
    """
    run_dir = pathlib.Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = run_dir / LOCK_FILE
    me = f"{socket.gethostname()} {os.getpid()}"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if not _stale(lock):
                yield False
                return
            (console or Console()).say(f"[ablate] taking over {lock} (its process no longer runs)")
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(me)
        try:
            yield True
        finally:
            lock.unlink(missing_ok=True)
        return
    yield False


def _stale(lock: pathlib.Path) -> bool:
    """Whether a claim file names a process of this host that no longer runs."""
    try:
        host, pid_text = lock.read_text().split()
        pid = int(pid_text)
    except (OSError, ValueError):
        return True  # unreadable or half-written: its writer died before finishing the line
    if host != socket.gethostname():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False
