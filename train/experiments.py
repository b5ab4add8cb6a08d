"""What the user runs end to end: evaluate a checkpoint, train the Table 2 ablations, the demo.

These glue the layers below (data, loop, evaluate, hafmat_jax.predict); the command line in
`train/cli.py` only parses flags and calls them. Training always goes through `train.run` with a
`TrainConfig`.
"""

from __future__ import annotations

import functools
import pathlib
import sys
import time
from collections.abc import Sequence

import jax
import numpy as np
from tqdm import tqdm

from hafmat_jax import config as config_lib
from hafmat_jax import guidance, model, schema
from hafmat_jax.errors import InputError
from hafmat_jax.relight import lights_from_meta
from hafmat_jax.schema import MAP_NAMES
from train import checkpoint, data, evaluate, loop
from train.config import TrainConfig
from train.loop import RunResult

#: Table 2 row names, in the paper's order.
ABLATION_LABELS = {
    "wo_guid": "w/o Guid",
    "wo_pguid": "w/o P-Guid",
    "wo_maffm": "w/o MAFFM",
    "wo_dino": "w/o DinoV2",
    "wo_hm": "w/o HM",
    "wo_afhr": "w/o AFHR",
    "full": "HAFMat (full)",
}


def load_model(path) -> tuple[dict, config_lib.ModelConfig, dict]:
    """Params, config and metadata of a run folder's latest checkpoint (or a checkpoint folder).

    Raises:
      InputError: no checkpoint there, or its files do not match its config.
    """
    found = checkpoint.latest_checkpoint(path)
    if found is None:
        raise InputError(f"--checkpoint {path}: no checkpoint found (expected RUN/checkpoints/)")
    cfg = config_lib.from_dict(checkpoint.read_meta(found)["config"])
    template = jax.eval_shape(lambda key: model.init_params(key, cfg), jax.random.key(0))
    params, _, meta = checkpoint.load_checkpoint(found, template)
    return params, cfg, meta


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
) -> dict[str, float]:
    """The Table 1 row of a model on a dataset split (DESIGN §8).

    With `figures` (a `train.eval_figures.EvalFigures`), its per-sample CSV and sheets are written.

    With `refine_steps`, every prediction is refined at test time first: the photo's light is
    fitted to the predicted maps and the maps corrected under it (hafmat_jax.lighting), using only
    the photo and mask, never the ground truth; `light_steps` is that light fit's step limit
    (`hafmat eval --light-steps`, default `hafmat_jax.lighting.DEFAULT_MAX_STEPS`).
    """
    components = tuple(c for c in guidance.components_for(cfg) if c != "image")
    dataset = data.Dataset(data_dir, split, components=components, with_relit=True)
    if len(dataset) == 0:
        raise InputError(f"{data_dir}/{split}: no samples")
    lights = lights_from_meta(data_dir, dataset.meta)
    input_names = ("image", "mask", *components)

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
        bar = tqdm(
            batches, total=dataset.epoch_batches(batch_size, drop_last=False, shard=(0, 1)),
            desc=f"eval {split}", unit="batch", disable=not progress, dynamic_ncols=True,
        )  # fmt: skip
        valid_batches = (_valid_only(batch) for batch in bar)
        summary, per_image = evaluate.evaluate(predict, valid_batches, lights)
    if figures is not None:
        figures.write(per_image, lights)
    return summary


PRIOR_METHODS = {"HM": "hm", "AFHR": "afhr"}
"""Table 1 row name -> guidance prefix of the two prior networks."""


def evaluate_priors(
    data_dir, split: str = "test", *, batch_size: int = 8, progress: bool = True
) -> dict[str, dict[str, float]]:
    """The HM and AFHR rows of Table 1: the dataset's prior maps scored as predictions.

    Material columns score each prior map against the ground truth; relit columns render the prior
    maps through the same relighting path a prediction takes (`evaluate.score_batch`). AFHR
    predicts no SSS: its SSS column is left out ("/" in the table) and it renders with sss = 0.

    Returns:
        {"HM": row, "AFHR": row}.
    """
    components = tuple(c for c in schema.GUIDANCE_COMPONENTS if c.startswith(("hm_", "afhr_")))
    dataset = data.Dataset(data_dir, split, components=components, with_relit=True)
    if len(dataset) == 0:
        raise InputError(f"{data_dir}/{split}: no samples")
    lights = lights_from_meta(data_dir, dataset.meta)
    per_image = {method: [] for method in PRIOR_METHODS}
    with dataset:
        batches = dataset.batches(batch_size, seed=0, drop_last=False, prefetch=2, shard=(0, 1))
        bar = tqdm(
            batches, total=dataset.epoch_batches(batch_size, drop_last=False, shard=(0, 1)),
            desc=f"priors {split}", unit="batch", disable=not progress, dynamic_ncols=True,
        )  # fmt: skip
        for batch in (_valid_only(batch) for batch in bar):
            for method, prefix in PRIOR_METHODS.items():
                maps, scored = {}, []
                for name in schema.MAP_NAMES:
                    key = f"{prefix}_{name}"
                    if key in batch:
                        maps[name] = np.asarray(batch[key])
                        scored.append(name)
                    else:
                        maps[name] = np.zeros_like(np.asarray(batch[name]))
                rows = evaluate.score_batch(maps, batch, lights, scored=scored)
                per_image[method].extend(rows)
    return {method: evaluate.summarise(rows) for method, rows in per_image.items()}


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


def _valid_only(batch: dict) -> dict:
    """Drop the padding rows of a last, partial batch (`valid` is False there)."""
    valid = np.asarray(batch.get("valid", np.ones(len(batch["mask"]), bool)), bool)
    if valid.all():
        return batch
    return {k: (v[valid] if isinstance(v, np.ndarray) else v) for k, v in batch.items()}


def train_or_raise(config: TrainConfig) -> RunResult:
    """`train.run(config)`, raising unless the run finished (for the commands built on training).

    Raises:
        InputError: the run stopped early (a non-finite loss, Ctrl-C); its message says so.
    """
    result = loop.run(config)
    if result.exit_code != 0:
        raise InputError(f"training in {config.out} stopped with exit code {result.exit_code}")
    return result


def ablate(
    data_dir,
    out_dir,
    *,
    steps: int,
    preset: str = "small",
    seed: int = 0,
    names: Sequence[str] = config_lib.ABLATIONS,
    progress: bool = True,
    **train_options,
) -> dict[str, dict[str, float]]:
    """Train the full config and each ablation with the same seed, data and steps; Table 2 rows.

    Args:
        data_dir: the dataset.
        out_dir: one run folder per config is made inside (OUT/full, OUT/wo_guid, ...); a run
            that already has a checkpoint is resumed.
        steps: training steps per config.
        preset: the model preset.
        seed: the seed of every run.
        names: the configs (hafmat_jax.config.ABLATIONS names; "full" is the unablated model).
        progress: progress bars.
        **train_options: any other TrainConfig field, the same for every run.

    Returns:
        {Table 2 row label: Table 1 columns on the test split}.

    Raises:
        InputError: a bad setting (every run's TrainConfig is checked before the first trains).
    """
    out_dir = pathlib.Path(out_dir)
    configs = {}
    for name in names:
        run_dir = out_dir / name
        configs[name] = TrainConfig(
            data=data_dir, out=run_dir, preset=preset, steps=steps, seed=seed,
            ablation=None if name == "full" else name, progress=progress,
            resume=checkpoint.latest_checkpoint(run_dir) is not None, **train_options,
        )  # fmt: skip
    rows = {}
    for name, config in configs.items():
        label = ABLATION_LABELS.get(name, name)
        print(f"[ablate] training {label} -> {config.out}", file=sys.stderr)
        train_or_raise(config)
        params, cfg, _ = load_model(config.out)
        rows[label] = evaluate_model(params, cfg, data_dir, progress=progress)
    return rows


def print_warning(message: str) -> None:
    """A warning for the user: one `warning:` line on stderr."""
    print(f"warning: {message}", file=sys.stderr)


def timed(label: str):
    """A context manager printing how long a demo stage took."""

    class _Timer:
        def __enter__(self):
            self.start = time.perf_counter()
            print(f"[demo] {label} ...", file=sys.stderr, flush=True)
            return self

        def __exit__(self, *exc):
            if exc[0] is None:
                elapsed = time.perf_counter() - self.start
                print(f"[demo] {label}: done in {elapsed:.1f} s", file=sys.stderr, flush=True)

    return _Timer()
