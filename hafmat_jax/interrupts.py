"""Ctrl-C and SIGTERM: one clear line and a prompt exit, even while XLA compiles.

Python runs a signal handler only when the main thread next executes Python code, and a command's
main thread often sits in one native call for half a minute (XLA compiling a program: 20-40 s on
a small CPU), so a SIGINT or SIGTERM would wait for the compile to end. `install()` (called by the
`hafmat` command line and by the training loop) makes both signals reach a watcher thread through
`signal.set_wakeup_fd`; the thread runs as soon as a signal arrives (the compiler does not hold
the GIL) and then:

- while a `Deferral` is armed (the training loop once a step has run, so there is work to save),
  records the signal in it: the loop finishes the step in flight, saves and stops. A second signal
  stops at once.
- otherwise prints `stopped by SIGINT` (with the innermost `noting` note: what was or was not
  saved), runs the `cleanup` callbacks (e.g. removing a half-written temporary folder), flushes
  stdout and stderr and ends the process with `os._exit`: exit code 130 for SIGINT, 143 for
  SIGTERM.

`os._exit` skips Python's shutdown (atexit, `finally`), which is what makes the exit prompt; it
is safe because every writer here writes to a temporary file or folder and renames it into place
(a kill mid-write leaves the previous result), and temporary folders register their removal with
`cleanup`.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence

# Keyed by int: the watcher reads signal numbers back from the wake-up fd as plain bytes.
EXIT_CODES: dict[int, int] = {signal.SIGINT: 130, signal.SIGTERM: 143}
"""The exit code of a process ended by each signal (128 + the signal's number, as a shell says)."""
SIGNALS = tuple(EXIT_CODES)


class Deferral:
    """A loop's request to be told of the first signal instead of the process ending.

    Attributes:
        signal: the first signal received while armed (None: none yet).
        armed: while False (nothing to save yet), a signal ends the process at once.
        note: what a second signal (which ends the process at once) leaves behind, as text
            (a callable, evaluated then).
    """

    def __init__(self, note: Callable[[], str] | None = None):
        self.signal: int | None = None
        self.armed = False
        self.note = note

    @property
    def requested(self) -> bool:
        return self.signal is not None


class _Watcher:
    """The installed state: the wake-up pipe, the thread, what to say and to clean up."""

    def __init__(self) -> None:
        self.read_fd, self.write_fd = os.pipe()
        os.set_blocking(self.write_fd, False)
        self.previous_handlers = {signum: signal.getsignal(signum) for signum in SIGNALS}
        for signum in SIGNALS:
            signal.signal(signum, _count)  # Python's C handler writes to the wake-up fd
        self.previous_fd = signal.set_wakeup_fd(self.write_fd, warn_on_full_buffer=False)
        self.notes: list[Callable[[], str]] = []
        self.cleanups: list[Callable[[], object]] = []
        self.deferrals: list[Deferral] = []
        self.delivered = 0  # signals the Python-level handler saw (main thread)
        self.handled = 0  # signals the watcher thread has dealt with
        self.critical = threading.RLock()  # held by the main thread where an exit must wait
        self.thread = threading.Thread(target=self._watch, name="hafmat-signals", daemon=True)
        self.thread.start()

    def _watch(self) -> None:
        while True:
            try:
                data = os.read(self.read_fd, 64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum == 0:  # uninstall's sentinel
                    return
                if signum in EXIT_CODES:
                    self._on_signal(signum)
                self.handled += 1

    def _on_signal(self, signum: int) -> None:
        name = signal.Signals(signum).name
        deferral = self.deferrals[-1] if self.deferrals else None
        if deferral is not None and deferral.armed:
            if deferral.signal is None:
                deferral.signal = signum
                _say(
                    f"{name}: finishing the step in flight, saving and stopping ({name} again "
                    "stops at once)"
                )
                return
            self._end(signum, f"stopped by {name} again, at once", deferral.note)
        self._end(signum, f"stopped by {name}", self.notes[-1] if self.notes else None)

    def _end(self, signum: int, what: str, note) -> None:
        with self.critical:  # e.g. between the two renames that swap a result folder in
            _end(signum, what, note, self.cleanups)

    def close(self) -> None:
        signal.set_wakeup_fd(self.previous_fd)
        for signum, handler in self.previous_handlers.items():
            signal.signal(signum, handler)
        try:
            os.write(self.write_fd, b"\0")
        except OSError:
            pass
        self.thread.join(timeout=5)
        os.close(self.read_fd)
        os.close(self.write_fd)


_watcher: _Watcher | None = None
_command: list[str] | None = None


def _count(signum, frame) -> None:
    """The Python-level handler (main thread): the watcher does the work; this counts the
    signal so that `settle` can wait for the watcher to have dealt with it."""
    if _watcher is not None:
        _watcher.delivered += 1


def _say(line: str) -> None:
    # Off a progress bar's line first, on a terminal.
    prefix = "\n" if getattr(sys.stderr, "isatty", lambda: False)() else ""
    try:
        print(prefix + line, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def _end(signum: int, what: str, note, cleanups) -> None:
    text = None
    if note is not None:
        try:
            text = note()
        except Exception as error:  # a note must never keep the process alive
            text = f"({type(error).__name__} while describing the state: {error})"
    _say(f"{what}: {text}" if text else what)
    for callback in reversed(cleanups):
        try:
            callback()
        except Exception:
            pass
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(EXIT_CODES[signum])


def install() -> bool:
    """Route SIGINT and SIGTERM to the watcher (see the module docstring).

    Returns:
        True if this call installed it (then `uninstall` undoes it); False when it was installed
        already or this is not the main thread (signals stay as they are).
    """
    global _watcher
    if _watcher is not None or threading.current_thread() is not threading.main_thread():
        return False
    _watcher = _Watcher()
    return True


def uninstall() -> None:
    """Restore the signal handlers and wake-up fd that `install` replaced; stop the thread."""
    global _watcher
    if _watcher is not None:
        watcher, _watcher = _watcher, None
        watcher.close()


def installed() -> bool:
    return _watcher is not None


def settle(timeout: float = 5.0) -> None:
    """Wait (up to `timeout` s) until the watcher has dealt with every signal the main thread has
    seen, so that a `Deferral` checked next reflects a signal that arrived before the check."""
    import time

    watcher = _watcher
    if watcher is None:
        return
    deadline = time.monotonic() + timeout
    while watcher.handled < watcher.delivered and time.monotonic() < deadline:
        time.sleep(0.001)


@contextlib.contextmanager
def critical() -> Iterator[None]:
    """While inside, a signal that ends the process waits (keep it to a few renames)."""
    if _watcher is None:
        yield
        return
    with _watcher.critical:
        yield


@contextlib.contextmanager
def _registered(kind: str, item) -> Iterator[None]:
    """`item` on the installed watcher's list `kind` while inside (nothing when not installed)."""
    if _watcher is None:
        yield
        return
    entries = getattr(_watcher, kind)
    entries.append(item)
    try:
        yield
    finally:
        entries.remove(item)


def noting(note: Callable[[], str]):
    """While inside, a signal's `stopped by SIGINT` line ends with `note()` (what is saved)."""
    return _registered("notes", note)


def cleanup(callback: Callable[[], object]):
    """While inside, a signal that ends the process calls `callback()` first (e.g. to remove a
    temporary folder)."""
    return _registered("cleanups", callback)


@contextlib.contextmanager
def deferring(deferral: Deferral) -> Iterator[Deferral]:
    """While inside (and `deferral.armed`), the first signal is recorded in `deferral` instead of
    ending the process; installs the watcher for the duration when it is not installed yet (a
    library user's `train.run`)."""
    installed_here = install()
    try:
        with _registered("deferrals", deferral):
            yield deferral
    finally:
        if installed_here:
            uninstall()


def set_command(argv: Sequence[str] | None) -> None:
    """Record the command line being run (`["hafmat", "train", ...]`), for messages that tell
    the user what to run next (`command`)."""
    global _command
    _command = None if argv is None else list(argv)


def command() -> list[str] | None:
    """The command line `set_command` recorded, or None (not run from the command line)."""
    return None if _command is None else list(_command)
