"""How every command talks to the user: lines, notes shown once, warnings, errors, progress
bars, timings.

A `Console` is an object passed explicitly (commands make one and hand it down; a Python caller
that passes none gets a fresh one), so what has been shown lives in it, not in a module global:
`hafmat ablate` trains many runs through one console and their shared notes appear once.

Everything goes to stderr (the commands' results, tables and "wrote ..." lines, go to stdout).
On a terminal a progress bar is a tqdm bar and lines printed meanwhile go above it; into a log
file (stderr not a terminal) a bar is a plain line every so often, never `\\r` frames.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator
from typing import Any, TextIO


class Console:
    """Where a command's messages go, and what it has said already.

    Args:
        stream: where lines go (default: `sys.stderr` at the time of writing, so a redirected or
            captured stderr is followed).
        muted: say nothing at all (the processes of a multi-host run other than process 0).
    """

    def __init__(self, stream: TextIO | None = None, *, muted: bool = False):
        self._stream = stream
        self.muted = muted
        self._shown: set[str] = set()
        self._bars: list[Any] = []  # live tqdm bars: a line is written above them

    @property
    def stream(self) -> TextIO:
        return self._stream if self._stream is not None else sys.stderr

    def is_terminal(self) -> bool:
        return bool(getattr(self.stream, "isatty", lambda: False)())

    def say(self, line: str) -> None:
        """One line for the user (above a live progress bar, if any)."""
        if self.muted:
            return
        if self._bars:
            from tqdm import tqdm

            tqdm.write(line, file=self.stream)
        else:
            print(line, file=self.stream, flush=True)

    def once(self, line: str) -> None:
        """`say(line)` unless this console has said it already."""
        if line not in self._shown:
            self._shown.add(line)
            self.say(line)

    def note(self, message: str, *, once: bool = False) -> None:
        """A `note:` line (something the user may want to know; nothing is wrong)."""
        (self.once if once else self.say)(f"note: {message}")

    def warn(self, message: str, *, once: bool = False) -> None:
        """A `warning:` line (the command goes on, but the result may not be what was meant)."""
        (self.once if once else self.say)(f"warning: {message}")

    def error(self, message: str) -> None:
        """An `error:` line (the command stops; its exit code says how)."""
        self.say(f"error: {message}")

    def progress(
        self, total: int, desc: str, unit: str, enabled: bool = True, every=None, initial: int = 0
    ) -> Progress:
        """A progress bar of this console (see `Progress`)."""
        return Progress(self, total, desc, unit, enabled, every, initial)

    @contextlib.contextmanager
    def timed(self, label: str, tag: str) -> Iterator[None]:
        """`[tag] label ...` now and `[tag] label: done in N s` when the block finishes."""
        start = time.perf_counter()
        self.say(f"[{tag}] {label} ...")
        yield
        self.say(f"[{tag}] {label}: done in {time.perf_counter() - start:.1f} s")


class Progress:
    """Progress of a loop: a tqdm bar on a terminal, else a plain line every `every` units.

    A log file (stderr not a terminal) thus gets whole lines, never `\\r` frames. Disabled
    (`--no-progress`), it prints nothing; the commands print their own final line.

    Args:
        console: the Console it reports to.
        total: units expected.
        desc: what is counted (printed first on each line).
        unit: the unit's name ("step", "sample").
        enabled: report at all.
        every: units between plain lines (default: a 20th of `total`).
        initial: units already done (a resumed run).
    """

    def __init__(
        self,
        console: Console,
        total: int,
        desc: str,
        unit: str,
        enabled: bool = True,
        every=None,
        initial: int = 0,
    ):
        self.console = console
        self.total, self.desc, self.unit, self.enabled = total, desc, unit, enabled
        self.every = max(1, every or -(-total // 20))
        self.done, self.postfix, self._printed = initial, "", initial
        self._bar = None
        if enabled and not console.muted and console.is_terminal():
            from tqdm import tqdm

            self._bar = tqdm(
                total=total,
                initial=initial,
                desc=desc,
                unit=unit,
                dynamic_ncols=True,
                file=console.stream,
            )
            console._bars.append(self._bar)

    def update(self, count: int = 1, **postfix) -> None:
        """Count `count` more units; `postfix` values are shown beside the count."""
        self.done += count
        if postfix:
            self.postfix = "  ".join(f"{k} {v}" for k, v in postfix.items())
        if self._bar is not None:
            self._bar.update(count)
            if postfix:
                self._bar.set_postfix(postfix)
        elif self.enabled and (self.done - self._printed >= self.every or self.done >= self.total):
            self._line()

    def advance(self, item, count: int = 1):
        """`update(count)`, returning `item` (to count inside a generator expression)."""
        self.update(count)
        return item

    def _line(self) -> None:
        self._printed = self.done
        tail = f"  {self.postfix}" if self.postfix else ""
        self.console.say(f"{self.desc}: {self.done}/{self.total} {self.unit}s{tail}")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self.console._bars.remove(self._bar)
            self._bar = None
        elif self.enabled and self._printed != self.done:
            self._line()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
