"""The dataset folder of `hafmat synth`: what may be written where, the files, and meta.json.

A dataset is built in a staging folder inside OUT (`.hafmat-synth-partial/`) and moved into place
only when it is complete, meta.json last: an interrupted or failed run leaves OUT as it was (a
dataset that was there stays whole), and OUT never shows half a dataset under a valid meta.json.
A non-empty OUT is refused unless it holds a hafmat dataset and `overwrite` is set; then only that
dataset's entries (`meta.json`, `envmaps/`, `train/`, `test/`) are replaced.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil

import numpy as np

from hafmat_jax import io
from hafmat_jax.errors import InputError
from hafmat_jax.schema import DATASET_FORMAT, ENVMAP_DIR, META_FILE, SPLITS

STAGING = ".hafmat-synth-partial"
DATASET_ENTRIES = (META_FILE, ENVMAP_DIR, *SPLITS)
"""What a dataset owns in its folder; `overwrite` replaces exactly these."""


def _read_format(folder: pathlib.Path) -> str | None:
    """The "format" of folder/meta.json, or None when there is no readable JSON object."""
    try:
        meta = json.loads((folder / META_FILE).read_text())
    except (OSError, ValueError):
        return None
    return meta.get("format") if isinstance(meta, dict) else None


def check_output(out_dir: pathlib.Path, overwrite: bool) -> None:
    """Raise InputError unless `generate` may write `out_dir`; touches nothing.

    Args:
        out_dir: the dataset folder asked for.
        overwrite: whether a dataset already there may be replaced.
    """
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    existing = out_dir
    while not existing.exists():
        existing = existing.parent
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"{out_dir}: cannot write in {existing} (permission denied)")
    if not out_dir.is_dir() or not any(p.name != STAGING for p in out_dir.iterdir()):
        return
    if _read_format(out_dir) != DATASET_FORMAT:
        raise InputError(
            f"{out_dir}: not empty and not a hafmat dataset (no {META_FILE} of format "
            f"{DATASET_FORMAT}); choose an empty or new folder"
        )
    if not overwrite:
        raise InputError(
            f"{out_dir}: not empty (it holds a dataset); pass --overwrite to replace it, or choose "
            "an empty or new folder"
        )


def start(out_dir: pathlib.Path) -> pathlib.Path:
    """Create `out_dir` and an empty staging folder in it (a crashed run's is cleared first).

    Returns:
        the staging folder, where the whole dataset is written.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = out_dir / STAGING
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    return staging


def finish(out_dir: pathlib.Path, staging: pathlib.Path) -> None:
    """Replace the dataset entries of `out_dir` by the staged ones (old meta.json out first,
    new meta.json in last), then remove the staging folder."""
    for name in DATASET_ENTRIES:
        old = out_dir / name
        if old.is_dir():
            shutil.rmtree(old)
        elif old.exists():
            old.unlink()
    for name in (*DATASET_ENTRIES[1:], DATASET_ENTRIES[0]):
        if (staging / name).exists():
            (staging / name).rename(out_dir / name)
    staging.rmdir()


def abandon(out_dir: pathlib.Path, staging: pathlib.Path, created: bool) -> None:
    """Remove a failed run's staging folder, and `out_dir` too if this run created it."""
    shutil.rmtree(staging, ignore_errors=True)
    if created:
        try:
            out_dir.rmdir()  # only if empty: nothing of anyone else's goes
        except OSError:
            pass


def write_png(path: pathlib.Path, image: np.ndarray) -> None:
    """An 8-bit PNG at zlib level 1: at 24 files per sample, level 6 costs a third of the time."""
    io.write_png(path, image, compress_level=1)


def write_maps(view_dir: pathlib.Path, maps: dict[str, np.ndarray]) -> None:
    """Every map of a view as `view_dir/<file stem>.png` (stems as `view.make_view` names them)."""
    for name, value in maps.items():
        write_png(view_dir / f"{name}.png", value)


def write_meta(root: pathlib.Path, meta: dict) -> None:
    """root/meta.json, indented one space, with a final newline."""
    (root / META_FILE).write_text(json.dumps(meta, indent=1) + "\n")
