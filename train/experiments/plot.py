"""Training curves of a run: loss terms and held-out PSNR against step, from RUN/metrics.jsonl.

`hafmat plot RUN [--out FILE.png]` draws one PNG with two panels: the eq. 9-11 loss terms of every
logged step (total, L_material, L_relit, and each material L1), and the held-out masked PSNR
(docs/training.md#metrics) of each map at every evaluation. Lines of the file that are not JSON
objects (a run killed mid-write) are skipped and counted.
"""

from __future__ import annotations

import json
import math
import pathlib
from collections.abc import Iterable

from hafmat_jax import schema
from hafmat_jax.errors import InputError
from train.training.loop import METRICS_FILE

LOSS_TERMS = ("loss", "material", "relit", *(f"material_{name}" for name in schema.MAP_NAMES))
"""Loss keys of a logged step, in the order they are drawn."""
PSNR_TERMS = (*(f"psnr_{name}" for name in schema.MAP_NAMES), "psnr_material")
"""Held-out PSNR keys of an evaluation record."""


def read_metrics(path) -> tuple[list[dict], int]:
    """Reads a metrics.jsonl file.

    Args:
        path: the file.

    Returns:
        (records, skipped): the JSON objects that have an integer "step", in file order, and the
        number of lines that were not such objects.

    Raises:
        InputError: the file does not exist or holds no record.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such metrics file (is this a run folder?)")
    records, skipped = [], 0
    for line in path.read_text(errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            skipped += 1
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int):
            records.append(record)
        else:
            skipped += 1
    if not records:
        raise InputError(f"{path}: no logged steps yet")
    return records, skipped


def _series(records: Iterable[dict], key: str) -> tuple[list[int], list[float]]:
    """(steps, values) of the records that hold a finite number under `key`."""
    steps, values = [], []
    for record in records:
        value = record.get(key)
        if isinstance(value, int | float) and math.isfinite(value):
            steps.append(record["step"])
            values.append(float(value))
    return steps, values


def plot_run(run_dir, out=None) -> pathlib.Path:
    """Draws the training curves of a run as one PNG.

    Args:
        run_dir: the run folder (holds metrics.jsonl).
        out: the PNG to write; default RUN/curves.png.

    Returns:
        The PNG's path.

    Raises:
        InputError: no metrics file, no records, or an output path that is not a .png.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only; never opens a window
    import matplotlib.pyplot as plt

    run_dir = pathlib.Path(run_dir)
    out = pathlib.Path(out) if out is not None else run_dir / "curves.png"
    if out.suffix.lower() != ".png":
        raise InputError(f"--out: {out} must end in .png")
    records, skipped = read_metrics(run_dir / METRICS_FILE)  # first: names a missing run
    if not out.parent.is_dir():
        raise InputError(f"--out: folder {out.parent} does not exist")

    figure, (losses, psnrs) = plt.subplots(1, 2, figsize=(12, 4.5), dpi=100)
    for key in LOSS_TERMS:
        steps, values = _series(records, key)
        if steps:
            style = "-" if key in ("loss", "material", "relit") else ":"
            losses.plot(steps, values, style, label=key, linewidth=1.6 if style == "-" else 1.0)
    losses.set(xlabel="step", ylabel="loss (masked L1)", title="Loss terms (eq. 9-11)")
    losses.set_yscale("log")
    losses.legend(fontsize=7, ncol=2)
    losses.grid(alpha=0.3)

    drawn = False
    for key in PSNR_TERMS:
        steps, values = _series(records, key)
        if steps:
            drawn = True
            psnrs.plot(steps, values, "o-", label=key.removeprefix("psnr_"), markersize=3)
    psnrs.set(xlabel="step", ylabel="PSNR (dB)", title="Held-out masked PSNR")
    if drawn:
        psnrs.legend(fontsize=7)
    else:
        psnrs.text(
            0.5,
            0.5,
            "no held-out evaluation yet\n(--eval-every)",
            ha="center",
            va="center",
            transform=psnrs.transAxes,
        )
    psnrs.grid(alpha=0.3)
    title = f"{run_dir.name}: {len(records)} records, last step {records[-1]['step']}"
    if skipped:
        title += f" ({skipped} unreadable lines skipped)"
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(out)
    plt.close(figure)
    return out
