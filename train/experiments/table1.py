"""Table 1 (`hafmat eval`): a model's row and the priors' rows on a dataset split.

`evaluate_model` predicts every sample of a split (optionally refined at test time under the
photo's fitted light) and scores it with `train.experiments.evaluate`; `evaluate_priors` scores
the dataset's HM and AFHR prior maps (and their best fixed blend) the same way.
"""

from __future__ import annotations

import functools
import pathlib
from typing import Any, NamedTuple

import jax
import numpy as np

from hafmat_jax import config as config_lib
from hafmat_jax import model, schema
from hafmat_jax.errors import InputError
from hafmat_jax.relight import lights_from_meta
from hafmat_jax.schema import MAP_NAMES
from train import data
from train.console import Console
from train.experiments import evaluate


@functools.partial(jax.jit, static_argnames=("cfg",))
def _predict_maps(params, inputs, cfg):
    return model.apply(params, inputs, cfg).maps


def evaluate_model(
    params,
    cfg: config_lib.ModelConfig,
    data_dir,
    split: str = "test",
    *,
    batch_size: int = 1,
    progress: bool = True,
    refine_steps: int = 0,
    figures=None,
    light_steps: int | None = None,
    console: Console | None = None,
) -> dict[str, float]:
    """The Table 1 row of a model on a dataset split (docs/training.md#metrics).

    With `figures` (a `train.experiments.eval_figures.EvalFigures`), its per-sample CSV and
    sheets are written.

    With `refine_steps`, every prediction is refined at test time first: the photo's light is
    fitted to the predicted maps and the maps corrected under it (hafmat_jax.lighting), using only
    the photo and mask, never the ground truth; `light_steps` is that light fit's step limit
    (`hafmat eval --light-steps`, default `hafmat_jax.lighting.DEFAULT_MAX_STEPS`).
    """
    console = console or Console()
    dataset = data.Dataset(
        data_dir, split, components=model.guidance_inputs(cfg), with_relit=True, console=console
    )
    if len(dataset) == 0:
        raise InputError(f"{data_dir}/{split}: no samples")
    lights = lights_from_meta(data_dir, dataset.meta)
    input_names = model.input_names(cfg)

    def predict(batch):
        inputs = {name: np.asarray(batch[name]) for name in input_names}
        maps = jax.device_get(_predict_maps(params, inputs, cfg))
        if refine_steps:
            maps = _refined(maps, batch, refine_steps, light_steps)
        if figures is not None:
            figures.add(batch, maps)
        return maps

    with dataset:
        batches = dataset.batches(batch_size, seed=0, drop_last=False, prefetch=2, shard=(0, 1))
        with console.progress(len(dataset), f"eval {split}", "sample", progress) as bar:
            valid_batches = (
                _valid_only(bar.advance(batch, _valid_count(batch))) for batch in batches
            )
            summary, per_image = evaluate.evaluate(predict, valid_batches, lights)
    if figures is not None:
        figures.write(per_image, lights)
    return summary


PRIOR_METHODS = {"HM": "hm", "AFHR": "afhr"}
"""Table 1 row name -> guidance prefix of the two prior networks."""


BLEND_ROW = "Prior blend"
"""Table 1's learning-free row: the best fixed per-map blend of HM and AFHR
(`train.training.blend`)."""


def evaluate_priors(
    data_dir,
    split: str = "test",
    *,
    batch_size: int = 8,
    progress: bool = True,
    with_blend: bool = False,
    console: Console | None = None,
) -> dict[str, dict[str, float]]:
    """The HM and AFHR rows of Table 1: the dataset's prior maps scored as predictions.

    Material columns score each prior map against the ground truth; relit columns render the prior
    maps through the same relighting path a prediction takes (`evaluate.score_batch`). AFHR
    predicts no SSS: its SSS column is left out ("/" in the table) and it renders with sss = 0.
    With `with_blend`, also BLEND_ROW: per map the fixed `w HM + (1 - w) AFHR` whose weight is
    best on the *train* split (SSS: HM's), the residual prior head's starting point and the best
    learning-free use of the two priors this project knows.

    Returns:
        {"HM": row, "AFHR": row} (and BLEND_ROW: row).
    """
    from train.training import blend

    console = console or Console()
    components = (*schema.HM_COMPONENTS, *schema.AFHR_COMPONENTS)
    dataset = data.Dataset(data_dir, split, components=components, with_relit=True, console=console)
    if len(dataset) == 0:
        raise InputError(f"{data_dir}/{split}: no samples")
    lights = lights_from_meta(data_dir, dataset.meta)
    methods: dict[str, str | None] = dict(PRIOR_METHODS)  # None: the blend row
    if with_blend:
        sources = {
            name: tuple(c for c in (f"hm_{name}", f"afhr_{name}") if c in components)
            for name in schema.MAP_NAMES
        }
        views = blend.load_views(data_dir, "train", components, console=console)
        weights = blend.fit_weights(views, sources)
        methods[BLEND_ROW] = None
    per_image: dict[str, list[dict]] = {method: [] for method in methods}
    with dataset:
        batches = dataset.batches(batch_size, seed=0, drop_last=False, prefetch=2, shard=(0, 1))
        bar = console.progress(len(dataset), f"priors {split}", "sample", progress)
        for batch in (_valid_only(bar.advance(batch, _valid_count(batch))) for batch in batches):
            for method, prefix in methods.items():
                maps, scored = {}, []
                for name in schema.MAP_NAMES:
                    key = f"{prefix}_{name}"
                    if prefix is None:
                        maps[name] = _blended(name, sources[name], weights[name], batch)
                        scored.append(name)
                    elif key in batch:
                        maps[name] = np.asarray(batch[key])
                        scored.append(name)
                    else:
                        maps[name] = np.zeros_like(np.asarray(batch[name]))
                rows = evaluate.score_batch(maps, batch, lights, scored=scored)
                per_image[method].extend(rows)
        bar.close()
    return {method: evaluate.summarise(rows) for method, rows in per_image.items()}


def _blended(name: str, sources, weights, batch: dict) -> np.ndarray:
    """A batch's blend of one map's priors (`train.training.blend.blend_maps` per sample)."""
    from train.training import blend

    inside = np.asarray(batch[schema.MASK])[..., 0] > 0.5
    return np.stack(
        [
            blend.blend_maps(name, weights, [np.asarray(batch[s][b]) for s in sources], inside[b])
            for b in range(len(inside))
        ]
    ).astype(np.float32)


def _refined(maps: dict, batch: dict, steps: int, light_steps: int | None = None) -> dict:
    """Test-time refinement of each image's predicted maps under its own fitted light."""
    from hafmat_jax import predict as predict_lib

    rows = []
    for b in range(len(batch["mask"])):
        one = {name: np.asarray(maps[name][b]) for name in MAP_NAMES}
        _, _, refined = predict_lib.fit_light(
            one, batch["image"][b], batch["mask"][b], refine_steps=steps, light_steps=light_steps
        )
        rows.append(refined)
    return {name: np.stack([row[name] for row in rows]) for name in MAP_NAMES}


def _valid_count(batch: dict) -> int:
    """Real (non-padding) samples in a batch."""
    return int(np.sum(np.asarray(batch.get("valid", np.ones(len(batch["mask"]), bool)), bool)))


def _valid_only(batch: dict) -> dict:
    """Drop the padding rows of a last, partial batch (`valid` is False there)."""
    valid = np.asarray(batch.get("valid", np.ones(len(batch["mask"]), bool)), bool)
    if valid.all():
        return batch
    return {k: (v[valid] if isinstance(v, np.ndarray) else v) for k, v in batch.items()}


class Table1(NamedTuple):
    """What `hafmat eval` prints and writes.

    Attributes:
        rows: {row label: columns}: the prior rows, then the model's (and its refined one's).
        record: what it was computed from (data, split, samples, checkpoint, step, refinement).
        title: the table's header line.
        figures: the `EvalFigures` written (`figures_dir`), one per model row.
    """

    rows: dict[str, dict[str, float]]
    record: dict
    title: str
    figures: list


def table1(
    data_dir,
    split: str = "test",
    *,
    checkpoint_path=None,
    priors: bool = False,
    batch_size: int = 1,
    refine_steps: int = 0,
    light_steps: int | None = None,
    figures_dir=None,
    figures_count: int = 4,
    progress: bool = True,
    console: Console | None = None,
) -> Table1:
    """Table 1 of a checkpoint (a run folder, checkpoint folder or packaged model) and/or of the
    dataset's priors (with `priors`: HM, AFHR and, off the train split, their fitted blend).

    With `refine_steps`, the model is scored a second time with test-time refinement; with
    `figures_dir`, each model row writes its per-sample CSV and sheets there (`refine_N/` for
    the refined row).

    Raises:
        InputError: neither a checkpoint nor priors, refinement or figures without a checkpoint,
            or bad data / checkpoint files.
    """
    from train.experiments.eval_figures import EvalFigures
    from train.training import checkpoint

    if checkpoint_path is None and not priors:
        raise InputError("eval needs --checkpoint RUN, --priors, or both")
    if refine_steps and checkpoint_path is None:
        raise InputError("--refine refines a model's predictions: it needs --checkpoint")
    if figures_dir is not None and checkpoint_path is None:
        raise InputError("--figures draws a model's predictions: it needs --checkpoint")
    console = console or Console()
    steps_scored = (0, refine_steps) if refine_steps else (0,)
    figure_writers = dict.fromkeys(steps_scored)  # made before anything is evaluated
    if figures_dir is not None:
        for steps in steps_scored:
            folder = pathlib.Path(figures_dir) / (f"refine_{steps}" if steps else "")
            figure_writers[steps] = EvalFigures(folder, figures_count)
    found: pathlib.Path | None = None
    params: dict | None = None
    cfg: Any = None  # the ModelConfig, with params
    meta: dict = {}
    if checkpoint_path is not None:
        # The checkpoint folder itself, so the record names the one scored.
        found = checkpoint.latest_checkpoint(checkpoint_path)
        params, cfg, meta = checkpoint.load_model(found or checkpoint_path)
    with data.Dataset(data_dir, split, validate=False, console=console) as dataset:
        samples = len(dataset)
    record = {
        "data": str(data_dir),
        "split": split,
        "samples": samples,
        "checkpoint": None if found is None else str(found),
        "step": meta.get("step"),
        "refine_steps": refine_steps,
        "light_steps": light_steps if refine_steps else None,
    }
    rows = {}
    if priors:
        rows.update(
            evaluate_priors(
                data_dir,
                split,
                batch_size=max(batch_size, 8),
                progress=progress,
                with_blend=split != "train",
                console=console,
            )
        )
    if params is not None:
        name = model_row_label(cfg, meta)
        for steps in steps_scored:
            label = name if not steps else f"{name} + refine {steps}"
            rows[label] = evaluate_model(
                params,
                cfg,
                data_dir,
                split,
                batch_size=batch_size,
                progress=progress,
                refine_steps=steps,
                light_steps=light_steps,
                figures=figure_writers[steps],
                console=console,
            )
    figures = [writer for writer in figure_writers.values() if writer is not None]
    return Table1(rows, record, table1_title(record), figures)


def model_row_label(cfg, meta: dict) -> str:
    """A model's Table 1 row: `HAFMat small (wo_pguid)`, the head said when not the paper's."""
    name = f"HAFMat {meta.get('preset') or cfg.name}" + (
        f" ({meta['ablation']})" if meta.get("ablation") else ""
    )
    if cfg.prior_head != "paper":  # a deviation from the paper: said in every table
        name += f", {cfg.prior_head} head"
    return name


def table1_title(record: dict) -> str:
    """The table's header: e.g. `Table 1: data/syn, split test, 4 samples; RUN/... (step 200)`."""
    what = f"{record['data']}, split {record['split']}, {record['samples']} samples"
    if record["checkpoint"] is None:
        return f"Table 1: {what}; dataset priors only"
    return f"Table 1: {what}; checkpoint {record['checkpoint']} (step {record['step']})"
