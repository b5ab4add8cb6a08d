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

CELL = 128  # cells larger than this are shrunk to it


def _label(name: str) -> str:
    return name.upper().replace("_", " ")


PREVIEW_COLUMNS: tuple[tuple[str, str], ...] = (
    (IMAGE, _label(IMAGE)),
    (MASK, _label(MASK)),
    *((name, figures.MAP_LABELS[name]) for name in MAP_NAMES),
    *((f"{GUIDANCE_DIR}/{name}", _label(name)) for name in GUIDANCE_FILES),
    *((relit_name(name), figures.relit_cell(name, 0.0)[1]) for name in RELIT_NAMES),
)
"""(file stem, column label) of the sheet, left to right; the point-lit column is shown brighter,
at `figures.POINT_LIGHT_EXPOSURE` (its label says so)."""


def _shrunk(image):
    """An image larger than CELL px, box-filtered down to CELL px."""
    if image.shape[0] <= CELL:
        return image
    step = image.shape[0] // CELL
    return image[: step * CELL, : step * CELL].reshape(CELL, step, CELL, step, -1).mean((1, 3))


def preview_sheet(dataset_dir, out_png, *, count: int = 4, split: str = "train") -> pathlib.Path:
    """A labelled PNG contact sheet of the first `count` views of a split (like the paper's Fig. 3).

    One row per view; columns: photo, mask, the five GT maps, the eleven guidance maps and the six
    relit images (PREVIEW_COLUMNS). Roughness, specular and sss are drawn in viridis over their
    stated range (`figures.MAP_DISPLAY_RANGES`, with a colour bar); the point-lit image at
    `figures.POINT_LIGHT_EXPOSURE`. Cells larger than 128 px are shrunk to 128 px.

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
        images = {name: _shrunk(io.read_image(view / f"{name}.png")) for name, _ in PREVIEW_COLUMNS}
        mask = images[MASK][..., :1]
        cells = {name: figures.map_cell(name, image, mask) for name, image in images.items()}
        for name in RELIT_NAMES:
            cells[relit_name(name)] = figures.relit_cell(name, images[relit_name(name)])[0]
        rows.append([cells[name] for name, _ in PREVIEW_COLUMNS])
    sheet = figures.contact_sheet(
        rows,
        column_labels=[label for _, label in PREVIEW_COLUMNS],
        row_labels=[f"{v.parent.name[-4:]}/{v.name[-2:]}" for v in view_dirs],
    )
    out_png = pathlib.Path(out_png)
    io.write_png(out_png, sheet)
    return out_png
