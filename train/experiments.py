"""What the user runs end to end: evaluate a checkpoint, train the Table 2 ablations, the demo.

These glue the layers below (data, loop, evaluate, hafmat_jax.predict); the command line in
`train/cli.py` only parses flags and calls them. Training always goes through `train.run` with a
`TrainConfig`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import pathlib
import socket
import sys
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from hafmat_jax import config as config_lib
from hafmat_jax import model, packaged, schema
from hafmat_jax.errors import InputError
from hafmat_jax.relight import lights_from_meta
from hafmat_jax.schema import MAP_NAMES
from hafmat_jax.weights import atomic_write
from train import checkpoint, data, evaluate, loop
from train.config import TrainConfig
from train.devices import select_devices
from train.loop import RunResult

#: Table 2 row labels (one definition, in hafmat_jax.config).
ABLATION_LABELS = config_lib.ABLATION_LABELS


def load_model(path) -> tuple[dict, config_lib.ModelConfig, dict]:
    """Params, config and metadata of a run folder's latest checkpoint, a checkpoint folder or a
    packaged model folder (`hafmat_jax.packaged`; its metadata is model.json's record).

    Raises:
      InputError: no checkpoint or model there, or its files do not match its config.
    """
    if packaged.is_model_folder(path):
        return packaged.load_model(path)
    found = checkpoint.latest_checkpoint(path)
    if found is None:
        raise InputError(
            f"--checkpoint {path}: no checkpoint found (expected RUN/checkpoints/ or a packaged "
            f"model's {packaged.MODEL_FILE})"
        )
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
    """The Table 1 row of a model on a dataset split (docs/training.md#metrics).

    With `figures` (a `train.eval_figures.EvalFigures`), its per-sample CSV and sheets are written.

    With `refine_steps`, every prediction is refined at test time first: the photo's light is
    fitted to the predicted maps and the maps corrected under it (hafmat_jax.lighting), using only
    the photo and mask, never the ground truth; `light_steps` is that light fit's step limit
    (`hafmat eval --light-steps`, default `hafmat_jax.lighting.DEFAULT_MAX_STEPS`).
    """
    dataset = data.Dataset(data_dir, split, components=model.guidance_inputs(cfg), with_relit=True)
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
        with loop.Progress(len(dataset), f"eval {split}", "sample", progress) as bar:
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
"""Table 1's learning-free row: the best fixed per-map blend of HM and AFHR (`train.blend`)."""


def evaluate_priors(
    data_dir, split: str = "test", *, batch_size: int = 8, progress: bool = True,
    with_blend: bool = False,
) -> dict[str, dict[str, float]]:  # fmt: skip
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
    from train import blend

    components = (*schema.HM_COMPONENTS, *schema.AFHR_COMPONENTS)
    dataset = data.Dataset(data_dir, split, components=components, with_relit=True)
    if len(dataset) == 0:
        raise InputError(f"{data_dir}/{split}: no samples")
    lights = lights_from_meta(data_dir, dataset.meta)
    methods = dict(PRIOR_METHODS)
    if with_blend:
        sources = {
            name: tuple(c for c in (f"hm_{name}", f"afhr_{name}") if c in components)
            for name in schema.MAP_NAMES
        }
        weights = blend.fit_weights(blend.load_views(data_dir, "train", components), sources)
        methods[BLEND_ROW] = None
    per_image = {method: [] for method in methods}
    with dataset:
        batches = dataset.batches(batch_size, seed=0, drop_last=False, prefetch=2, shard=(0, 1))
        bar = loop.Progress(len(dataset), f"priors {split}", "sample", progress)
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
    """A batch's blend of one map's priors (`train.blend.blend_maps` per sample)."""
    from train import blend

    inside = np.asarray(batch[schema.MASK])[..., 0] > 0.5
    return np.stack([
        blend.blend_maps(name, weights, [np.asarray(batch[s][b]) for s in sources], inside[b])
        for b in range(len(inside))
    ]).astype(np.float32)  # fmt: skip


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


def train_or_raise(config: TrainConfig) -> RunResult:
    """`train.run(config)`, raising unless the run finished (for the commands built on training).

    Raises:
        InputError: the run stopped early (a non-finite loss, Ctrl-C); its message says so.
    """
    result = loop.run(config)
    if result.exit_code != 0:
        raise InputError(f"training in {config.out} stopped with exit code {result.exit_code}")
    return result


# --- Table 2: the ablation study ------------------------------------------------------------------

#: Every row `ablate` knows, in the paper's order, plus the extra "eq. 8 + residual" reading
#: (issue 14) and "w/o material priors" (the guidance a photo gets without the two material
#: networks). A row runs only when `hafmat_jax.config.VARIANTS` has it (`plan_rows`).
STUDY_ROWS = ("full", "wo_guid", "wo_pguid", "wo_maffm", "wo_dino", "wo_hm", "wo_afhr",
              "eq8_residual", "wo_mprior")  # fmt: skip
#: Rows trained with every `--seeds` seed by default (issue 14: their seed spread is reported).
SPREAD_ROWS = ("full", "wo_guid")
ROW_FILE = "row.json"
"""A finished row's result inside its run folder: what makes `ablate` resumable."""
NEEDS_DINO = "needs DinoV2 weights"


class StudyRow(NamedTuple):
    """One planned Table 2 run.

    Attributes:
        name: the ablation name ("full" for the unablated model).
        label: the Table 2 row label.
        seed: the training seed.
        skip: why the row is not trained (None: it is).
    """

    name: str
    label: str
    seed: int
    skip: str | None


def parse_list(text: str, flag: str, kind=str) -> tuple:
    """A comma-separated flag value as a tuple (`kind` converts each item).

    Raises:
        InputError: an empty or unconvertible item, naming the flag.
    """
    items = tuple(item.strip() for item in str(text).split(","))
    if not all(items):
        raise InputError(f"{flag}: empty item in {text!r}")
    try:
        return tuple(kind(item) for item in items)
    except ValueError:
        raise InputError(
            f"{flag}: expected comma-separated {kind.__name__}s, got {text!r}"
        ) from None


def plan_rows(
    names: Sequence[str] | None = None,
    seeds: Sequence[int] = (0,),
    spread_rows: Sequence[str] = SPREAD_ROWS,
    *,
    base: TrainConfig,
) -> list[StudyRow]:
    """The study's runs: each row once with `seeds[0]`, the `spread_rows` with every seed.

    A row is skipped (kept in the plan with its reason) when it cannot differ from Full: w/o
    DinoV2 without `--dino` weights (DinoV2 is then absent or random), or any row whose model
    config equals Full's; a row this build does not define (eq. 8 + residual needs
    `ModelConfig.deep_residual`) is skipped too.

    Args:
        names: rows (STUDY_ROWS names); None: all of STUDY_ROWS. "full" is always planned first.
        seeds: the seeds; `seeds[0]` is every row's.
        spread_rows: rows that also run with `seeds[1:]`.
        base: the shared TrainConfig (its ablation and seed are replaced per row).

    Raises:
        InputError: an unknown row name or no seed.
    """
    names = tuple(STUDY_ROWS if names is None else names)
    unknown = [n for n in (*names, *spread_rows) if n not in STUDY_ROWS]
    if unknown:
        raise InputError(f"--rows: unknown row {unknown[0]!r} (valid: {', '.join(STUDY_ROWS)})")
    if not seeds:
        raise InputError("--seeds: give at least one seed")
    names = ("full", *(n for n in STUDY_ROWS if n in names and n != "full"))
    full_model = _model_config(base, "full")
    rows = []
    for name in names:
        label = ABLATION_LABELS.get(name, name)
        skip = None
        if name not in config_lib.VARIANTS:
            skip = f"not in this build (hafmat_jax.config.VARIANTS has no {name!r})"
        elif name == "wo_dino" and base.dino is None:
            skip = f"{NEEDS_DINO} (--dino): without them it equals Full or drops random features"
        elif name != "full" and _model_config(base, name) == full_model:
            skip = "identical to Full with these settings"
        row_seeds = seeds if name in spread_rows else seeds[:1]
        rows.extend(StudyRow(name, label, seed, skip) for seed in row_seeds)
    return rows


def _model_config(base: TrainConfig, name: str):
    config = base.replace(ablation=None if name == "full" else name)
    return dataclasses.replace(loop.model_config_for(config), name="")


def row_dir(out_dir, name: str, seed: int) -> pathlib.Path:
    """The run folder of one study row: OUT/<name>/seed<seed>."""
    return pathlib.Path(out_dir) / name / f"seed{seed}"


def _settings(config: TrainConfig) -> dict:
    """The fields that define a row's result (not where it runs or how it reports)."""
    skip = {"out", "resume", "progress", "log_every", "checkpoint_every", "keep", "devices",
            "coordinator", "num_processes", "process_id"}  # fmt: skip
    values = {}
    for field in dataclasses.fields(config):
        if field.name not in skip:
            value = getattr(config, field.name)
            values[field.name] = str(value) if isinstance(value, pathlib.Path) else value
    return values


def machine(devices_per_process: int | None = None) -> dict:
    """The machine a study ran on: host, CPU, the JAX devices its rows trained on (table2.json).

    Args:
        devices_per_process: the rows' `devices` setting (None: every device, as in training).
    """
    import platform

    devices = select_devices(devices_per_process)
    return {
        "host": platform.node(),
        "cpu": platform.processor() or platform.machine(),
        "platform": devices[0].platform,
        "devices": f"{len(devices)} x {devices[0].device_kind}",
        "jax": jax.__version__,
    }


def ablate(
    data_dir,
    out_dir,
    *,
    steps: int | None = None,
    preset: str = "small",
    seeds: Sequence[int] = (0,),
    names: Sequence[str] | None = None,
    spread_rows: Sequence[str] = SPREAD_ROWS,
    progress: bool = True,
    command: str | None = None,
    json_path=None,
    **train_options,
) -> dict:
    """Train Full and the ablations (same data, steps and settings) and score them: Table 2.

    Resumable: a row whose OUT/<name>/seed<s>/row.json matches its settings is not retrained; a
    row with a checkpoint but no result resumes from it. So a study cut off part-way continues
    when the same command is run again. With `json_path`, the study JSON there is rewritten
    after every finished row (so the rows done so far can be committed), and rows it already
    holds with the same settings count as finished: a study continues on another machine from
    its committed JSON (rows that were part-way restart, their checkpoints stayed behind).

    Args:
        data_dir: the dataset.
        out_dir: the study folder (one run folder per row and seed, see `row_dir`).
        steps: training steps per row (None: the TrainConfig default length).
        preset: the model preset.
        seeds: the seeds (`plan_rows`).
        names: the rows (STUDY_ROWS names; None: all).
        spread_rows: rows trained with every seed.
        progress: progress reporting.
        command: the command line, recorded in the result.
        **train_options: any other TrainConfig field (not `ablation`, `seed`, `resume`), shared
            by every row.

    Returns:
        The study: {"rows": [row dicts], "skipped": [...], "table": {label: mean columns},
        "spread": {label: half-range columns}, "difference": {label: columns minus Full's},
        "steps", "preset", "seeds", "machine", "command", "settings"}.

    Raises:
        InputError: a bad setting (every row's TrainConfig is checked before the first trains),
            or a run that stopped early.
    """
    out_dir = pathlib.Path(out_dir)
    base = TrainConfig(
        data=data_dir, out=out_dir, preset=preset, steps=steps, seed=seeds[0] if seeds else 0,
        progress=progress, **train_options,
    )  # fmt: skip
    plan = plan_rows(names, seeds, spread_rows, base=base)
    configs = {
        row: base.replace(
            out=row_dir(out_dir, row.name, row.seed),
            seed=row.seed,
            ablation=None if row.name == "full" else row.name,
        )
        for row in plan
        if row.skip is None
    }
    _print_plan(plan, base)
    skipped = [
        {"name": row.name, "label": row.label, "reason": row.skip}
        for row in plan
        if row.skip is not None
    ]
    finished: dict[StudyRow, dict] = {}
    committed = _committed_rows(json_path)
    for row in plan:
        done = committed.get((row.name, row.seed))
        if (
            row.skip is None
            and done is not None
            and done.get("settings") == _settings(configs[row])
        ):
            print(f"[ablate] {row.label} seed {row.seed}: finished earlier ({json_path})",
                  file=sys.stderr)  # fmt: skip
            finished[row] = done

    def record(row: StudyRow, result: dict) -> None:
        finished[row] = result
        if json_path is not None:
            partial = summarise_study([finished[r] for r in plan if r in finished], skipped)
            partial.update(
                steps=steps, preset=preset, seeds=list(seeds), machine=machine(base.devices),
                command=command, settings=_settings(base.replace(ablation=None)),
                partial=len(finished) < len([r for r in plan if r.skip is None]),
            )  # fmt: skip
            write_study(json_path, partial)

    with loop.notes_once():
        pending = [row for row in plan if row.skip is None and row not in finished]
        while pending:
            held = []
            for row in pending:
                result = _run_row(row, configs[row], data_dir, progress)
                if result is None:
                    held.append(row)
                else:
                    record(row, result)
            if held:
                print(
                    f"[ablate] waiting for {len(held)} row(s) another ablate process is training: "
                    + ", ".join(str(configs[row].out) for row in held)
                    + f" (checking every {WAIT_S:.0f} s)",
                    file=sys.stderr,
                )
                time.sleep(WAIT_S)
            pending = held
    results = [finished[row] for row in plan if row in finished]
    study = summarise_study(results, skipped)
    study.update(
        steps=steps, preset=preset, seeds=list(seeds), machine=machine(base.devices),
        command=command, settings=_settings(base.replace(ablation=None)),
    )  # fmt: skip
    return study


def _committed_rows(json_path) -> dict[tuple[str, int], dict]:
    """The finished rows of a study JSON written earlier (by `ablate`), by (name, seed)."""
    if json_path is None or not pathlib.Path(json_path).is_file():
        return {}
    try:
        rows = json.loads(pathlib.Path(json_path).read_text()).get("rows", [])
    except (OSError, ValueError) as error:
        raise InputError(f"--json {json_path}: not a study JSON ({error})") from None
    return {(row["name"], row["seed"]): row for row in rows if "columns" in row}


def _print_plan(plan: Sequence[StudyRow], base: TrainConfig) -> None:
    length = f"{base.steps} steps" if base.steps else f"{base.epochs or 'paper'} epochs"
    print(f"[ablate] {len(plan)} runs, preset {base.preset}, {length} each:", file=sys.stderr)
    for row in plan:
        state = f"skipped: {row.skip}" if row.skip else str(row_dir(base.out, row.name, row.seed))
        print(f"[ablate]   {row.label:<18} seed {row.seed}  {state}", file=sys.stderr)


def _finished_result(config: TrainConfig) -> dict | None:
    """A row's saved result when it was trained with these settings, else None."""
    result_path = config.out / ROW_FILE
    if result_path.is_file():
        done = json.loads(result_path.read_text())
        if done.get("settings") == _settings(config):
            return done
    return None


def _run_row(row: StudyRow, config: TrainConfig, data_dir, progress: bool) -> dict | None:
    """Train (or resume) one row and score it on the test split; reuse a finished result.

    Returns None, without training, while another live `ablate` process holds the row
    (`claim_row`): several processes started with the same command share a study's rows.
    """
    done = _finished_result(config)
    if done is not None:
        print(f"[ablate] {row.label} seed {row.seed}: finished earlier ({config.out / ROW_FILE})",
              file=sys.stderr)  # fmt: skip
        return done
    with claim_row(config.out) as claimed:
        if not claimed:
            return None
        done = _finished_result(config)  # finished by another process since the first look
        if done is not None:
            return done
        # Resume whatever is there now: a process cut off part-way may have left checkpoints.
        config = config.replace(resume=checkpoint.latest_checkpoint(config.out) is not None)
        return _train_and_score(row, config, data_dir, progress)


def _train_and_score(row: StudyRow, config: TrainConfig, data_dir, progress: bool) -> dict:
    print(f"[ablate] training {row.label} seed {row.seed} -> {config.out}", file=sys.stderr)
    timing_path = config.out / "ablate_timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.is_file() else {"train_s": 0.0}
    start = time.perf_counter()
    try:
        run = train_or_raise(config)
    finally:  # a cut-off session still counts towards the row's wall time
        timing["train_s"] += time.perf_counter() - start
        if config.out.is_dir():
            atomic_write(timing_path, json.dumps(timing))
    start = time.perf_counter()
    params, cfg, _ = load_model(config.out)
    columns = evaluate_model(params, cfg, data_dir, progress=progress)
    result = {
        "name": row.name, "label": row.label, "seed": row.seed, "steps": run.step,
        "train_wall_s": round(timing["train_s"], 1),
        "eval_wall_s": round(time.perf_counter() - start, 1),
        "run": str(config.out), "settings": _settings(config), "columns": columns,
        "convergence": (
            convergence(config.out) if (config.out / loop.METRICS_FILE).is_file() else None
        ),
    }  # fmt: skip
    atomic_write(config.out / ROW_FILE, json.dumps(result, indent=2) + "\n")
    return result


WORKER_ENV = "HAFMAT_ABLATE_WORKER"
"""Set in the environment of the worker processes `start_workers` starts (their index)."""


def start_workers(count: int | None, argv: Sequence[str], out_dir) -> list:
    """Start the extra `ablate` processes of a study, one per CPU core, each pinned to its core.

    Two training processes pinned one per core train more images per second than one process
    using both (XLA:CPU's threads scale poorly on a few cores). This process pins itself to the
    first core and starts `count - 1` copies of the same command (with `--workers 1`) on the
    others; they share the rows through `claim_row`. Their output goes to OUT/worker_K.log.

    Args:
        count: processes in all; None: one per core when JAX runs on the CPU, else 1.
        argv: the `hafmat ablate` arguments (without the program name).
        out_dir: the study folder.

    Returns:
        The started subprocess.Popen objects (`join_workers` waits for them).
    """
    import subprocess

    if os.environ.get(WORKER_ENV) is not None or not hasattr(os, "sched_setaffinity"):
        return []
    cores = sorted(os.sched_getaffinity(0))
    if count is None:
        count = len(cores) if jax.default_backend() == "cpu" else 1
    count = min(count, len(cores))
    if count <= 1:
        return []
    os.sched_setaffinity(0, {cores[0]})
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    workers = []
    for index, core in enumerate(cores[1:count], start=1):
        log_path = out_dir / f"worker_{index}.log"
        command = [sys.executable, "-m", "train", *argv, "--workers", "1"]
        env = {**os.environ, WORKER_ENV: str(index)}
        with open(log_path, "a") as log_file:
            workers.append(subprocess.Popen(
                command, stdout=log_file, stderr=subprocess.STDOUT, env=env,
                preexec_fn=functools.partial(os.sched_setaffinity, 0, {core}),
            ))  # fmt: skip
        print(f"[ablate] worker {index} on core {core}: {log_path}", file=sys.stderr)
    print(f"[ablate] this process on core {cores[0]}", file=sys.stderr)
    return workers


def join_workers(workers: Sequence) -> None:
    """Wait for the processes `start_workers` started (a failed one is reported, not raised)."""
    for index, worker in enumerate(workers, start=1):
        code = worker.wait()
        if code:
            print_warning(f"ablate worker {index} exited with status {code} (see its log)")


WAIT_S = 30.0
"""Seconds between looks at rows another `ablate` process is training."""
LOCK_FILE = "ablate.lock"
"""Inside a run folder while an `ablate` process trains it: "HOST PID"."""


@contextlib.contextmanager
def claim_row(run_dir):
    """Hold a study row for this process; yields False when another live process holds it.

    The claim is a file created exclusively (`LOCK_FILE`). A claim left by a process that no
    longer runs on this host (killed, machine restarted) is taken over; one from another host
    is respected until its file is deleted.
    """
    run_dir = pathlib.Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = run_dir / LOCK_FILE
    me = f"{socket.gethostname()} {os.getpid()}"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if not _stale(lock):
                yield False
                return
            print(f"[ablate] taking over {lock} (its process no longer runs)", file=sys.stderr)
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(me)
        try:
            yield True
        finally:
            lock.unlink(missing_ok=True)
        return
    yield False


def _stale(lock: pathlib.Path) -> bool:
    """Whether a claim file names a process of this host that no longer runs."""
    try:
        host, pid = lock.read_text().split()
        pid = int(pid)
    except (OSError, ValueError):
        return True  # unreadable or half-written: its writer died before finishing the line
    if host != socket.gethostname():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def summarise_study(results: Sequence[dict], skipped: Sequence[dict] = ()) -> dict:
    """Table 2 from the per-row results: mean and half-range over seeds, difference to Full.

    Returns:
        {"rows": results with "difference" added, "skipped", "table": {label: mean columns},
        "spread": {label: half-range columns} (rows with 2+ seeds), "difference": {label: mean
        minus Full's mean}}.
    """
    by_label: dict[str, list[dict]] = {}
    for result in results:
        by_label.setdefault(result["label"], []).append(result["columns"])
    table, spread = {}, {}
    for label, runs in by_label.items():
        columns = [c for c in evaluate.COLUMNS if all(c in run for run in runs)]
        table[label] = {c: float(np.mean([run[c] for run in runs])) for c in columns}
        if len(runs) > 1:
            spread[label] = {
                c: float((max(r[c] for r in runs) - min(r[c] for r in runs)) / 2) for c in columns
            }
    full = table.get(ABLATION_LABELS["full"])
    difference = {}
    if full is not None:
        for label, row in table.items():
            difference[label] = {c: row[c] - full[c] for c in row if c in full}
    rows = []
    for result in results:
        own = result["columns"]
        diff = {c: own[c] - full[c] for c in own if full and c in full} if full else {}
        rows.append({**result, "difference": diff})
    return {"rows": rows, "skipped": list(skipped), "table": table, "spread": spread,
            "difference": difference}  # fmt: skip


def format_study(study: dict) -> str:
    """Table 2 as text: mean columns (± half-range over seeds in a second block), the difference
    to Full, the skipped rows and their reasons."""
    title = f"Table 2 ({study.get('preset')}, {study.get('steps')} steps)"
    parts = [evaluate.format_table(study["table"], title)]
    if study["spread"]:
        parts.append(evaluate.format_table(study["spread"], "seed spread (± half-range, dB)"))
    if study["difference"]:
        parts.append(evaluate.format_table(study["difference"], "difference to Full (dB)"))
    parts.extend(f"skipped {s['label']}: {s['reason']}" for s in study["skipped"])
    return "\n\n".join(parts)


def write_study(path, study: dict) -> list[str]:
    """The study as JSON at `path` (atomic) and its mean table as CSV beside it."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    csv_path = evaluate.write_results(path, study["table"])[1]
    atomic_write(path, json.dumps({"columns": list(evaluate.COLUMNS), **study}, indent=2) + "\n")
    return [str(path), csv_path]


# --- the convergence rule ------------------------------------------------------------------------

CONVERGENCE_DB = 0.2
CONVERGENCE_FRACTION = 0.25


def convergence(metrics_path, tolerance_db: float = CONVERGENCE_DB,
                fraction: float = CONVERGENCE_FRACTION) -> dict:  # fmt: skip
    """The study's convergence rule on one run's held-out PSNRs (RUN/metrics.jsonl "eval" lines).

    The run has converged when its held-out Total (or, when only map PSNRs are logged, the
    material mean "psnr_material") moved by less than `tolerance_db` over the last `fraction` of
    its steps: max - min over the evaluations at or after step (1 - fraction) x last step, plus
    the last evaluation before that point (the value the window starts from).

    Returns:
        {"converged": bool, "moved_db": float | None, "key": str | None, "window": [first, last]
        step, "evaluations": count in the window, "reason": why undecided (or None)}.

    Raises:
        InputError: the file is missing.
    """
    path = pathlib.Path(metrics_path)
    if path.is_dir():
        path = path / loop.METRICS_FILE
    if not path.is_file():
        raise InputError(f"{path}: no such metrics file")
    evals = []
    for line in path.read_text().splitlines():
        record = json.loads(line) if line.strip() else {}
        if record.get("eval"):
            evals.append((int(record["step"]), record["eval"]))
    undecided = {"converged": False, "moved_db": None, "key": None, "window": None,
                 "evaluations": len(evals)}  # fmt: skip
    if not evals:
        return {**undecided, "reason": "no held-out evaluation logged (--eval-every)"}
    key = "Total" if "Total" in evals[-1][1] else "psnr_material"
    series = [(s, e[key]) for s, e in evals if key in e]
    last_step = series[-1][0]
    boundary = (1 - fraction) * last_step
    before = [p for p in series if p[0] < boundary]
    window = before[-1:] + [p for p in series if p[0] >= boundary]
    if len(window) < 2:
        return {**undecided, "key": key, "reason": "fewer than 2 evaluations in the last quarter"}
    values = [v for _, v in window]
    moved = float(max(values) - min(values))
    return {
        "converged": moved < tolerance_db,
        "moved_db": moved,
        "key": key,
        "window": [window[0][0], window[-1][0]],
        "evaluations": len(window),
        "reason": None,
    }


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
