"""Checkpoints of a run folder (DESIGN §9): save, find the latest, read, load, prune.

``RUN/checkpoints/step_NNNNNNNN/`` holds ``params.safetensors`` (the full model params, DinoV2
included, paths joined by "/"), ``opt_state.safetensors`` and ``meta.json`` (config, step, data
order position, seed, PRNG key, flags). A checkpoint is written into a temporary folder, every
file fsync'ed, then renamed into place; ``checkpoints/latest`` (a one-line text file) then names
it. A crash mid-write therefore leaves the previous checkpoint as the latest loadable one.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
from typing import Any

from hafmat_jax.errors import InputError

# hafmat_jax.weights (and so jax) is imported where it is used, so `import train` stays fast.

CHECKPOINT_FORMAT = "hafmat-checkpoint/1"
CHECKPOINTS = "checkpoints"
"""The folder of a run that holds its checkpoints."""
LATEST = "latest"
"""The file in CHECKPOINTS naming the newest complete checkpoint."""
PARAMS_FILE = "params.safetensors"
OPT_STATE_FILE = "opt_state.safetensors"
META_FILE = "meta.json"
CHECKPOINT_FILES = (PARAMS_FILE, OPT_STATE_FILE, META_FILE)


def checkpoint_name(step: int) -> str:
    """The folder name of the checkpoint after `step` steps: step_NNNNNNNN."""
    return f"step_{step:08d}"


def to_host(leaf) -> Any:
    """A replicated global array (or PRNG key) as a host numpy array, on any process."""
    import jax
    import numpy as np

    if isinstance(leaf, jax.Array) and jax.numpy.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
        leaf = leaf.addressable_data(0)
    return np.asarray(leaf)


def save_checkpoint(run_dir, model_params, opt_state, meta: dict) -> pathlib.Path:
    """Write RUN/checkpoints/step_NNNNNNNN atomically and point RUN/checkpoints/latest at it.

    Files go to a temporary folder first (each fsync'ed), the folder is renamed into place and only
    then does `latest` change, so an interrupted save leaves the previous checkpoint current.

    Args:
        run_dir: the run folder.
        model_params: the model's full params (host or replicated arrays).
        opt_state: the optimiser state.
        meta: JSON-serialisable; must hold "step" (and "format": CHECKPOINT_FORMAT to be readable
            by `read_meta`).

    Returns:
        The checkpoint folder.
    """
    import jax

    from hafmat_jax import weights

    root = pathlib.Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    name = checkpoint_name(int(meta["step"]))
    final = root / name
    temporary = root / f".tmp-{name}-{os.getpid()}"
    if temporary.exists():
        shutil.rmtree(temporary)
    temporary.mkdir()
    weights.save_params(
        temporary / PARAMS_FILE,
        jax.tree_util.tree_map(to_host, model_params),
        config=meta.get("config"),
    )
    weights.save_params(temporary / OPT_STATE_FILE, jax.tree_util.tree_map(to_host, opt_state))
    weights.atomic_write(temporary / META_FILE, json.dumps(meta, indent=1, sort_keys=True) + "\n")
    weights.fsync_dir(temporary)
    if final.exists():  # the same step saved again (e.g. Ctrl-C right after a periodic save)
        shutil.rmtree(final)
    os.rename(temporary, final)
    weights.fsync_dir(root)
    weights.atomic_write(root / LATEST, name + "\n")
    return final


def latest_checkpoint(run_dir) -> pathlib.Path | None:
    """The newest complete checkpoint of a run (what `latest` names), or None if there is none.

    Args:
        run_dir: the run folder, or a checkpoint folder itself.

    Raises:
        InputError: `latest` names a folder that is missing or incomplete.
    """
    path = pathlib.Path(run_dir)
    if (path / META_FILE).is_file():
        return path
    root = path / CHECKPOINTS
    pointer = root / LATEST
    if not pointer.is_file():
        return None
    folder = root / pointer.read_text().strip()
    for file in CHECKPOINT_FILES:
        if not (folder / file).is_file():
            raise InputError(f"{pointer} names {folder.name}, which lacks {file}")
    return folder


def read_meta(checkpoint) -> dict:
    """meta.json of a checkpoint folder.

    Raises:
        InputError: it is missing, not JSON, or not a CHECKPOINT_FORMAT checkpoint.
    """
    path = pathlib.Path(checkpoint) / META_FILE
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: unreadable checkpoint metadata ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    return meta


def load_checkpoint(checkpoint, params_like, opt_state_like=None) -> tuple[Any, Any, dict]:
    """A checkpoint's model params, optimiser state and metadata.

    Args:
        checkpoint: a checkpoint folder (e.g. from `latest_checkpoint`).
        params_like: the params pytree (or its `jax.eval_shape`) the file must match.
        opt_state_like: the optimiser state's pytree, or None to skip loading it.

    Returns:
        (params, opt_state or None, meta).

    Raises:
        InputError: a file is missing, unreadable or does not match the templates.
    """
    from hafmat_jax import weights

    checkpoint = pathlib.Path(checkpoint)
    meta = read_meta(checkpoint)
    params = weights.load_params(checkpoint / PARAMS_FILE, like=params_like)
    opt_state = None
    if opt_state_like is not None:
        opt_state = weights.load_params(checkpoint / OPT_STATE_FILE, like=opt_state_like)
    return params, opt_state, meta


def prune_checkpoints(run_dir, keep: int) -> None:
    """Delete all but the newest `keep` checkpoints (never the one `latest` names), and debris."""
    root = pathlib.Path(run_dir) / CHECKPOINTS
    current = latest_checkpoint(run_dir)
    folders = sorted(p for p in root.glob("step_*") if p.is_dir())
    for folder in folders[:-keep]:
        if current is None or folder.resolve() != current.resolve():
            shutil.rmtree(folder, ignore_errors=True)
    for stale in root.glob(".tmp-step_*"):  # left by an interrupted save
        shutil.rmtree(stale, ignore_errors=True)
