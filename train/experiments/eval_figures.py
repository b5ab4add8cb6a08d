"""`hafmat eval --figures DIR`: a per-sample CSV of every Table 1 column and per-sample sheets.

The evaluation (`train.experiments.table1.evaluate_model`) hands every scored batch and its
predicted maps to an `EvalFigures`, which keeps the first few views; once the split is scored,
`write` puts into DIR:

- `per_sample.csv`: one row per test view (subject, view, then every column of Table 1, the means
  of that view included), in evaluation order;
- `<subject>_<view>.png` for the first `count` views: ground truth above prediction above the
  per-pixel error, for the photo and mask, the five maps and the six relit images; column labels
  carry the view's PSNR. Scalar maps and errors are drawn in viridis with their stated range
  (`hafmat_jax.figures`), the point-lit images at `figures.POINT_LIGHT_EXPOSURE`.
"""

from __future__ import annotations

import csv
import io as _io
import pathlib
from collections.abc import Mapping, Sequence

import numpy as np

from hafmat_jax import figures, io, schema
from hafmat_jax.errors import InputError
from hafmat_jax.weights import atomic_write
from train.experiments import evaluate

CSV_FILE = "per_sample.csv"
#: The error row is drawn over this fraction of each map's display range (1 for colour images).
ERROR_FRACTION = 0.5


def sample_name(path: str) -> tuple[str, str]:
    """(subject, view) of a view folder path."""
    view = pathlib.Path(path)
    return view.parent.name, view.name


class EvalFigures:
    """Collects what the figures of one evaluation need; `write` draws them.

    Args:
      out_dir: the folder to write into (created): new, empty, or one a previous run wrote (its
        CSV and sheets are replaced, so the folder never mixes two evaluations).
      count: number of views that get a sheet (the first ones in evaluation order), >= 0.

    Raises:
      InputError: `out_dir` is a file, or a non-empty folder that holds no previous `per_sample.csv`
        (checked here, before the evaluation runs).
    """

    def __init__(self, out_dir, count: int = 4):
        self.out_dir = pathlib.Path(out_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise InputError(f"--figures {self.out_dir}: is a file, not a folder")
        if self.out_dir.is_dir() and any(self.out_dir.iterdir()):
            if not (self.out_dir / CSV_FILE).is_file():
                raise InputError(
                    f"--figures {self.out_dir}: not empty, and holds no previous {CSV_FILE}"
                )
        self.count = count
        self.names: list[tuple[str, str]] = []
        self.kept: list[tuple[dict, dict]] = []  # (ground truth, prediction) of one view

    def add(self, batch: Mapping[str, np.ndarray], predicted: Mapping[str, np.ndarray]) -> None:
        """Record one scored batch (its valid rows only) and the predicted maps [B, H, W, C]."""
        for b, path in enumerate(batch["path"]):
            self.names.append(sample_name(str(path)))
            if len(self.kept) < self.count:
                arrays = {
                    k: v for k, v in batch.items() if isinstance(v, np.ndarray) and v.ndim == 4
                }
                truth = {k: np.asarray(v[b]) for k, v in arrays.items()}
                prediction = {n: np.asarray(predicted[n][b]) for n in schema.MAP_NAMES}
                self.kept.append((truth, prediction))

    def write(self, per_image: Sequence[Mapping[str, float]], lights) -> list[pathlib.Path]:
        """Write the CSV (one row per recorded view) and the sheets; returns the paths.

        Args:
          per_image: the per-view columns from `train.experiments.evaluate.evaluate`, in the order
            of `add`.
          lights: the dataset's relit conditions (`hafmat_jax.relight.lights_from_meta`).
        """
        if len(per_image) != len(self.names):
            raise ValueError(f"{len(per_image)} scored views but {len(self.names)} recorded")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for subject, view in read_per_sample_names(self.out_dir / CSV_FILE):
            (self.out_dir / f"{subject}_{view}.png").unlink(missing_ok=True)  # a previous run's
        written = [write_per_sample_csv(self.out_dir / CSV_FILE, self.names, per_image)]
        for (truth, predicted), name, row in zip(self.kept, self.names, per_image):
            path = self.out_dir / f"{name[0]}_{name[1]}.png"
            io.write_png(path, sample_sheet(truth, predicted, row, lights, "/".join(name)))
            written.append(path)
        return written


def write_per_sample_csv(path, names, per_image) -> pathlib.Path:
    """subject, view and every Table 1 column (the view's own means included), 4 decimals."""
    buffer = _io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["subject", "view", *evaluate.COLUMNS])
    for (subject, view), row in zip(names, per_image):
        full = evaluate.summarise([row])
        writer.writerow([subject, view, *(_value(full.get(c)) for c in evaluate.COLUMNS)])
    atomic_write(path, buffer.getvalue())
    return pathlib.Path(path)


def read_per_sample_names(path) -> list[tuple[str, str]]:
    """(subject, view) of every row of a per-sample CSV; [] when there is none."""
    try:
        with open(path, newline="") as f:
            return [(row["subject"], row["view"]) for row in csv.DictReader(f)]
    except (OSError, KeyError, csv.Error):
        return []


def _value(value) -> str:
    return "" if value is None or not np.isfinite(value) else f"{value:.4f}"


def _error(name: str, truth, predicted, mask) -> figures.ScalarMap:
    """|predicted - truth| averaged over channels, over ERROR_FRACTION of the map's range."""
    scalar = figures.map_cell(name, truth, mask)
    high = scalar.high - scalar.low if isinstance(scalar, figures.ScalarMap) else 1.0
    error = np.abs(np.asarray(predicted, np.float32) - np.asarray(truth, np.float32)).mean(-1)
    return figures.ScalarMap(error, 0.0, ERROR_FRACTION * high, mask)


def sample_sheet(truth, predicted, row, lights, title: str = "") -> np.ndarray:
    """Ground truth, prediction and error of one view as a labelled sheet [H', W', 3].

    Args:
      truth: the view's stored arrays [H, W, C]: image, mask, the five maps, relit_*.
      predicted: the five predicted maps [H, W, C] in stored encodings.
      row: the view's Table 1 columns (PSNR), shown in the column labels.
      lights: the dataset's relit conditions, to render the prediction.
      title: text above the sheet.
    """
    mask = truth[schema.MASK]
    relit = evaluate.relit_predictions(
        {k: v[None] for k, v in predicted.items()}, mask[None], lights
    )
    truth_row, predicted_row = [truth[schema.IMAGE]], [mask]
    error_row: list[figures.ScalarMap | None] = [None]
    labels = ["photo / mask"]
    for column, name in evaluate.MATERIAL_COLUMNS.items():
        truth_row.append(figures.map_cell(name, truth[name], mask))
        # Masked like the ground truth: Table 1 scores only the body.
        predicted_row.append(figures.map_cell(name, predicted[name] * (mask > 0.5), mask))
        error_row.append(_error(name, truth[name], predicted[name], mask))
        labels.append(f"{column} {row[column]:.1f} dB" if column in row else column)
    for column, stored in evaluate.RELIT_COLUMNS.items():
        light = stored.removeprefix("relit_")
        shown, label = figures.relit_cell(light, truth[stored])
        truth_row.append(shown)
        predicted_row.append(figures.relit_cell(light, relit[stored][0])[0])
        error_row.append(_error(stored, truth[stored], relit[stored][0], mask))
        labels.append(f"{label} {row[column]:.1f}" if column in row else label)
    sheet = figures.contact_sheet(
        [truth_row, predicted_row, error_row], labels, ["truth", "pred", "|err|"]
    )
    if title:
        full = evaluate.summarise([row])
        sheet = figures.titled(
            sheet, f"{title}   total {full['Total']:.2f} dB   (PSNR per column in dB)"
        )
    return sheet
