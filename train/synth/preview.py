"""The preview sheet of a synthetic dataset: every file of a few views side by side (Fig. 3)."""

from __future__ import annotations

import json
import pathlib

from hafmat_jax import figures, io
from hafmat_jax.errors import InputError
from hafmat_jax.schema import (
    GUIDANCE_DIR,
    GUIDANCE_FILES,
    IMAGE,
    MAP_NAMES,
    MASK,
    META_FILE,
    RELIT_NAMES,
    SPLITS,
    relit_name,
)

MAP_LABELS = {"normal": "N", "diffuse": "D", "roughness": "R", "specular": "S", "sss": "SSS"}
CELL = 128  # cells larger than this are shrunk to it


def _label(name: str) -> str:
    return name.upper().replace("_", " ")


PREVIEW_COLUMNS: tuple[tuple[str, str], ...] = (
    (IMAGE, _label(IMAGE)),
    (MASK, _label(MASK)),
    *((name, MAP_LABELS[name]) for name in MAP_NAMES),
    *((f"{GUIDANCE_DIR}/{name}", _label(name)) for name in GUIDANCE_FILES),
    *((relit_name(name), _label(name)) for name in RELIT_NAMES),
)
"""(file stem, column label) of the sheet, left to right."""


def preview_sheet(dataset_dir, out_png, *, count: int = 4, split: str = "train") -> pathlib.Path:
    """A labelled PNG contact sheet of the first `count` views of a split (like the paper's Fig. 3).

    One row per view; columns: photo, mask, the five GT maps, the eleven guidance maps and the six
    relit images (PREVIEW_COLUMNS). Cells larger than 128 px are shrunk to 128 px.

    Args:
        dataset_dir: a dataset written by `generate`.
        out_png: where to write the sheet.
        count: number of views (rows), >= 1; fewer when the split has fewer.
        split: "train" or "test".

    Returns:
        out_png as a pathlib.Path.

    Raises:
        InputError: a bad count or split, no readable dataset, or a split without views.
    """
    dataset_dir = pathlib.Path(dataset_dir)
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise InputError(f"count must be a positive integer, got {count!r}")
    if split not in SPLITS:
        raise InputError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    try:
        meta = json.loads((dataset_dir / META_FILE).read_text())
    except (OSError, ValueError):
        raise InputError(f"{dataset_dir}: not a hafmat dataset (no readable meta.json)") from None
    if split not in meta.get("splits", {}):
        raise InputError(f"{dataset_dir}/meta.json: no split {split!r}")
    view_dirs = [
        view
        for subject in meta["splits"][split]
        for view in sorted((dataset_dir / split / subject).glob("view_*"))
    ][:count]
    if not view_dirs:
        raise InputError(f"{dataset_dir / split}: holds no views")
    rows = []
    for view in view_dirs:
        row = []
        for name, _ in PREVIEW_COLUMNS:
            image = io.read_image(view / f"{name}.png")
            if image.shape[0] > CELL:
                step = image.shape[0] // CELL
                image = (
                    image[: step * CELL, : step * CELL]
                    .reshape(CELL, step, CELL, step, -1)
                    .mean((1, 3))
                )
            row.append(image)
        rows.append(row)
    sheet = figures.contact_sheet(
        rows,
        column_labels=[label for _, label in PREVIEW_COLUMNS],
        row_labels=[f"{v.parent.name[-4:]}/{v.name[-2:]}" for v in view_dirs],
    )
    out_png = pathlib.Path(out_png)
    io.write_png(out_png, sheet)
    return out_png
