"""JAX start-up: host devices on CPU, the multi-host runtime, the mesh's devices, and the
persistent compilation cache of the `hafmat` command line."""

from __future__ import annotations

import contextlib
import glob
import os
import pathlib
import re
import warnings
from collections.abc import Callable, Mapping

from hafmat_jax.errors import InputError

CACHE_DIR_ENV = "HAFMAT_CACHE_DIR"
"""The environment variable naming the folder of compiled programs (`off`: no cache)."""
#: Programs that compile faster than this are not kept (JAX's own default is 1 s, which would miss
#: relight's renderer and environment sampler, about 1 s each on a 2-core CPU).
CACHE_MIN_COMPILE_SECONDS = 0.3
# What JAX warns when an entry cannot be read (e.g. a file cut short by a kill while it was being
# written); it then compiles again but never rewrites the entry, so it would warn on every run.
_UNREADABLE_ENTRY = re.compile(r"Error reading persistent compilation cache entry for '([^']+)'")


def start_jax(devices: int | None, coordinator=None, num_processes=None, process_id=None) -> None:
    """Configure JAX before it initialises: host devices on CPU, and the multi-host runtime.

    On a CPU-only machine XLA makes one host device unless asked for more, so ``--devices K`` asks
    for K before the first JAX operation. Must run before anything touches a JAX backend.

    Args:
        devices: devices wanted per process, or None.
        coordinator: "HOST:PORT" of process 0 for jax.distributed, or None (one process).
        num_processes: the number of processes (with coordinator).
        process_id: this process's index (with coordinator).
    """
    import jax

    # jax.config's options are attributes made at run time, absent from its stubs: hence the
    # attr-defined ignores below.
    platforms = os.environ.get("JAX_PLATFORMS", "") or jax.config.jax_platforms or ""  # type: ignore[attr-defined]
    if devices is not None and (platforms in ("", "cpu") or platforms.startswith("cpu")):
        # RuntimeError: the backends are already up. Then the devices that exist are used, and
        # select_devices reports a --devices count larger than that as an InputError.
        with contextlib.suppress(RuntimeError):
            # Only raises the count: a test harness may already have asked for more.
            if devices > jax.config.jax_num_cpu_devices:  # type: ignore[attr-defined]
                jax.config.update("jax_num_cpu_devices", devices)
    if coordinator is not None:
        jax.distributed.initialize(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
        )


def select_devices(devices: int | None) -> list:
    """The mesh's devices: the first `devices` local devices of every process (default: all)."""
    import jax

    local = jax.local_devices()
    if devices is None:
        devices = len(local)
    if devices > len(local):
        raise InputError(
            f"--devices {devices}: only {len(local)} {local[0].platform} device(s) available"
        )
    chosen = []
    for process in range(jax.process_count()):
        mine = [d for d in jax.devices() if d.process_index == process]
        chosen.extend(sorted(mine, key=lambda d: d.id)[:devices])
    return chosen


def compilation_cache_dir(environ: Mapping[str, str] | None = None) -> pathlib.Path | None:
    """Where `hafmat` keeps compiled XLA programs: `$HAFMAT_CACHE_DIR`, else
    `$XDG_CACHE_HOME/hafmat_jax/xla` (`~/.cache/hafmat_jax/xla`); None when HAFMAT_CACHE_DIR is
    `off` or empty."""
    environ = os.environ if environ is None else environ
    chosen = environ.get(CACHE_DIR_ENV)
    if chosen is not None:
        return None if chosen.strip().lower() in ("", "off") else pathlib.Path(chosen).expanduser()
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "hafmat_jax" / "xla"


def use_compilation_cache(note: Callable[[str], object]) -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache for this process (the `hafmat` command line).

    A command's second run loads the programs its first run compiled instead of compiling them
    again (a cached executable is the program XLA would compile: results do not change), e.g. a
    photo's `hafmat predict` 50 -> 20 s on one core (bench/README.md, "commands"). A folder set
    through JAX's own `JAX_COMPILATION_CACHE_DIR` is left as it is. Set through the environment
    when JAX is not imported yet (commands that never use JAX do not pay for importing it, and
    worker processes inherit it). An entry JAX cannot read is removed (`note` says so), so that
    this run's compile replaces it.

    Args:
        note: called with a one-line message (the cache folder cannot be made; an entry removed).

    Returns:
        The cache folder, or None (turned off, or not writable).
    """
    import sys

    jax = sys.modules.get("jax")
    configured = (
        jax.config.jax_compilation_cache_dir  # type: ignore[attr-defined]
        if jax is not None
        else os.environ.get("JAX_COMPILATION_CACHE_DIR")
    )
    if configured:
        return pathlib.Path(configured)
    path = compilation_cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        note(f"compiled programs are not cached: cannot make {path} ({error.strerror})")
        return None
    if not os.access(path, os.W_OK):
        note(f"compiled programs are not cached: {path} is not writable")
        return None
    settings: dict[str, str | float] = {"jax_compilation_cache_dir": str(path)}
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        settings["jax_persistent_cache_min_compile_time_secs"] = CACHE_MIN_COMPILE_SECONDS
    for name, value in settings.items():
        if jax is None:
            os.environ[name.upper()] = str(value)
        else:
            jax.config.update(name, value)
    _remove_unreadable_entries(path, note)
    return path


def _remove_unreadable_entries(path: pathlib.Path, note: Callable[[str], object]) -> None:
    """Answer JAX's unreadable-entry warning by deleting the entries of that program (JAX names
    them `PROGRAM-HASH-cache`), before its compile writes a fresh one; other warnings pass."""
    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        match = _UNREADABLE_ENTRY.search(str(message))
        if match is None:
            return shown(message, category, filename, lineno, file, line)
        for entry in path.glob(f"{glob.escape(match[1])}-*"):
            entry.unlink(missing_ok=True)
        note(f"removed an unreadable compiled program ({match[1]}) from {path}; compiling it again")
        return None

    warnings.showwarning = show
