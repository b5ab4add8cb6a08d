"""JAX start-up for training: host devices on CPU, the multi-host runtime, the mesh's devices."""

from __future__ import annotations

import contextlib
import os

from hafmat_jax.errors import InputError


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
