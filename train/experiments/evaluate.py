"""The paper's Table 1 and Table 2 columns (docs/training.md#metrics).

Masked PSNR on the stored [0, 1] encodings (relit images sRGB, clamped), per image, then the mean
over images. Columns: N D R S SSS | Point Real_1..4 Syn | Mean Material, Mean Relit, Total.
"""

from __future__ import annotations

import csv
import json
import math
import pathlib
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np

from hafmat_jax import schema
from hafmat_jax.errors import InputError
from hafmat_jax.metrics import PSNR_CAP, masked_psnr  # noqa: F401  (PSNR_CAP: part of this API)
from hafmat_jax.relight import render_srgb

#: Material columns of Table 1 -> the map they score.
MATERIAL_COLUMNS = dict(zip(("N", "D", "R", "S", "SSS"), schema.MAP_NAMES, strict=True))
#: Relit columns of Table 1 ("Point", "Real_1", ..., "Syn") -> the stored relit image they score.
RELIT_COLUMNS = {name.capitalize(): schema.relit_name(name) for name in schema.RELIT_NAMES}
SUMMARY_COLUMNS = ("Mean Material", "Mean Relit", "Total")
COLUMNS = (*MATERIAL_COLUMNS, *RELIT_COLUMNS, *SUMMARY_COLUMNS)

#: The prior rows of the paper's Table 1 (HumanMaterial and AFHR on OpenHumanBRDF). AFHR predicts
#: no SSS and the paper gives it no Point column; its means are over the columns it has.
PAPER_PRIOR_ROWS = {
    "HM": dict(zip(COLUMNS, (21.7, 27.2, 24.7, 40.6, 42.0, 24.0, 22.4, 22.8, 22.8, 22.4, 24.5,
                             31.2, 23.2, 27.2))),
    "AFHR": {
        **dict(zip(("N", "D", "R", "S"), (20.8, 26.0, 22.5, 38.2))),
        **dict(zip(tuple(RELIT_COLUMNS)[1:], (21.6, 22.0, 21.7, 22.5, 23.6))),
        **dict(zip(SUMMARY_COLUMNS, (26.9, 22.3, 24.6))),
    },
}  # fmt: skip


def relit_predictions(maps: Mapping[str, np.ndarray], mask, lights: Mapping[str, object]):
    """Render predicted maps (stored encodings) under every relit condition of Table 1.

    Args:
      maps: the five maps, [B, H, W, C] in stored encodings.
      mask: [B, H, W, 1].
      lights: {"point": PointLights, "real_1": DirectionalLights, ...} (hafmat_jax.relight).

    Returns:
      {"relit_point": [B, H, W, 3] sRGB, ...}.
    """
    materials = schema.materials_from_maps(maps)
    return {
        schema.relit_name(name): np.asarray(render_srgb(materials, mask, lights[name]))
        for name in lights
    }


def score_batch(
    predicted: Mapping[str, np.ndarray],
    batch: Mapping[str, np.ndarray],
    lights: Mapping[str, object],
    scored: Sequence[str] = schema.MAP_NAMES,
) -> list[dict[str, float]]:
    """Per-image Table 1 columns of one batch.

    Args:
      predicted: the five predicted maps [B, H, W, C] in stored encodings.
      batch: the ground truth: the five maps, `mask` and the stored `relit_*` images.
      lights: the relit conditions, as hafmat_jax.relight.lights_from_meta gives them.
      scored: the maps whose material column is scored (all five, or the ones a method predicts;
        the others still take part in its renders).

    Returns:
      One dict per image mapping every scored material column and every relit column to its PSNR.
    """
    relit = relit_predictions(predicted, batch[schema.MASK], lights)
    rows = []
    for b in range(np.asarray(batch[schema.MASK]).shape[0]):
        mask = batch[schema.MASK][b]
        row = {
            column: masked_psnr(batch[name][b], np.asarray(predicted[name][b]), mask)
            for column, name in MATERIAL_COLUMNS.items()
            if name in scored
        }
        for column, name in RELIT_COLUMNS.items():
            row[column] = masked_psnr(batch[name][b], relit[name][b], mask)
        rows.append(row)
    return rows


def summarise(per_image: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Means over images, then Mean Material, Mean Relit and Total (mean of the two means).

    A column missing from the rows (a map the method does not predict) is left out of the row
    and of its mean.
    """
    if not per_image:
        raise InputError("no images to evaluate")
    summary = {
        column: float(np.mean([row[column] for row in per_image]))
        for column in (*MATERIAL_COLUMNS, *RELIT_COLUMNS)
        if column in per_image[0]
    }
    for name, columns in (("Mean Material", MATERIAL_COLUMNS), ("Mean Relit", RELIT_COLUMNS)):
        present = [summary[c] for c in columns if c in summary]
        summary[name] = float(np.mean(present)) if present else math.nan
    summary["Total"] = (summary["Mean Material"] + summary["Mean Relit"]) / 2
    return summary


def evaluate(
    predict: Callable[[Mapping[str, np.ndarray]], Mapping[str, np.ndarray]],
    batches: Iterable[Mapping[str, np.ndarray]],
    lights: Mapping[str, object],
) -> tuple[dict[str, float], list[dict[str, float]]]:
    """Table 1 of a predictor over batches of a dataset split.

    Args:
      predict: batch -> the five maps in stored encodings.
      batches: batches with the ground-truth maps, mask and relit images.
      lights: the dataset's relit conditions.

    Returns:
      (summary, per_image): the Table 1 row and the per-image columns.
    """
    per_image: list[dict[str, float]] = []
    for batch in batches:
        per_image.extend(score_batch(predict(batch), batch, lights))
    return summarise(per_image), per_image


def model_label(preset: str, ablation: str | None = None) -> str:
    """A trained model's Table 1 row name: `HAFMat small (wo_pguid)`, `HAFMat paper`."""
    return f"HAFMat {preset}" + (f" ({ablation})" if ablation else "")


def format_table(rows: Mapping[str, Mapping[str, float]], title: str = "Table 1") -> str:
    """An aligned text table like the paper's: one row per method, PSNR (dB) with 2 decimals."""
    name_width = max([len("Method"), *(len(name) for name in rows)])
    widths = [max(len(c), 6) for c in COLUMNS]
    header = "  ".join(["Method".ljust(name_width), *(c.rjust(w) for c, w in zip(COLUMNS, widths))])
    groups = (
        f"{'':{name_width}}  {'Material (PSNR dB)':^{sum(widths[:5]) + 8}}  "
        f"{'Relit (PSNR dB)':^{sum(widths[5:11]) + 10}}"
    )
    lines = [title, groups, header, "-" * len(header)]
    for name, row in rows.items():
        cells = [_cell(row.get(c), w) for c, w in zip(COLUMNS, widths)]
        lines.append("  ".join([name.ljust(name_width), *cells]))
    return "\n".join(lines)


def _cell(value: float | None, width: int) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "/".rjust(width)  # as the paper marks a map a method does not predict
    return f"{value:.2f}".rjust(width)


def write_results(
    path: str | pathlib.Path,
    rows: Mapping[str, Mapping[str, float]],
    meta: Mapping[str, object] | None = None,
) -> list[str]:
    """Write a table as JSON at `path` and as CSV beside it (same stem); returns both paths.

    The JSON is `{"meta": ..., "columns": [...], "rows": {method: {column: PSNR}}}`; `meta` (what
    the table was computed from: `hafmat eval` records data, split, samples, checkpoint and step)
    is left out when not given.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {**({"meta": dict(meta)} if meta is not None else {}), "columns": list(COLUMNS)}
    path.write_text(json.dumps({**record, "rows": rows}, indent=2) + "\n")
    csv_path = path.with_suffix(".csv")
    with open(csv_path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", *COLUMNS])
        for name, row in rows.items():
            writer.writerow([name, *(f"{row[c]:.4f}" if c in row else "" for c in COLUMNS)])
    return [str(path), str(csv_path)]
