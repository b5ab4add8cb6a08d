"""Table 2 (`hafmat ablate`): train Full and the ablations on the same data and score them.

`plan_rows` decides which rows run (and why the others are skipped), `ablate` trains and scores
them, resumably and shared between processes (`train.experiments.workers`), and
`summarise_study` / `format_study` / `write_study` turn the rows into the table.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from hafmat_jax import config as config_lib
from hafmat_jax.errors import InputError
from hafmat_jax.weights import atomic_write
from train.console import Console
from train.experiments import evaluate, table1, workers
from train.experiments.convergence import convergence
from train.training import checkpoint, loop, session
from train.training.config import TrainConfig
from train.training.devices import select_devices

#: Table 2 row labels (one definition, in hafmat_jax.config).
ABLATION_LABELS = config_lib.ABLATION_LABELS

#: Every row `ablate` knows: the paper's Table 2 in its order, plus the extra "eq. 8 + residual"
#: reading (issue 14) and "w/o material priors" (the guidance a photo gets without the two
#: material networks); one list, `hafmat_jax.config.VARIANTS`. A row runs only when
#: `VARIANTS` has it at call time (`plan_rows`).
STUDY_ROWS = config_lib.VARIANTS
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
    rows: list[StudyRow] = []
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
    return dataclasses.replace(session.model_config_for(config), name="")


def row_dir(out_dir, name: str, seed: int) -> pathlib.Path:
    """The run folder of one study row: OUT/<name>/seed<seed>."""
    return pathlib.Path(out_dir) / name / f"seed{seed}"


def _settings(config: TrainConfig) -> dict:
    """The fields that define a row's result (not where it runs or how it reports)."""
    skip = {
        "out",
        "resume",
        "progress",
        "log_every",
        "checkpoint_every",
        "keep",
        "devices",
        "coordinator",
        "num_processes",
        "process_id",
    }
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
    console: Console | None = None,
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
        json_path: the study JSON to keep up to date (and to continue from).
        console: where the study reports (one for every row: shared notes are shown once).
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
    console = console or Console()
    out_dir = pathlib.Path(out_dir)
    base = TrainConfig(
        data=data_dir,
        out=out_dir,
        preset=preset,
        steps=steps,
        seed=seeds[0] if seeds else 0,
        progress=progress,
        **train_options,
    )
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
    _print_plan(plan, base, console)
    skipped = [
        {"name": row.name, "label": row.label, "reason": row.skip}
        for row in plan
        if row.skip is not None
    ]
    record = {
        "steps": steps,
        "preset": preset,
        "seeds": list(seeds),
        "machine": machine(base.devices),
        "command": command,
        "settings": _settings(base.replace(ablation=None)),
    }
    finished = _committed_rows(json_path, configs, console)

    def done(row: StudyRow, result: dict) -> None:
        finished[row] = result
        if json_path is not None:
            partial = summarise_study([finished[r] for r in plan if r in finished], skipped)
            partial.update(record, partial=len(finished) < len(configs))
            write_study(json_path, partial)

    pending = [row for row in configs if row not in finished]
    _train_rows(pending, configs, data_dir, progress, console, done)
    study = summarise_study([finished[row] for row in plan if row in finished], skipped)
    study.update(record)
    return study


def _train_rows(pending, configs, data_dir, progress, console, done) -> None:
    """Train every pending row, calling `done(row, result)` for each; a row another process
    holds is looked at again every WAIT_S seconds until its result is there."""
    while pending:
        held = []
        for row in pending:
            result = _run_row(row, configs[row], data_dir, progress, console)
            if result is None:
                held.append(row)
            else:
                done(row, result)
        if held:
            console.say(
                f"[ablate] waiting for {len(held)} row(s) another ablate process is training: "
                + ", ".join(str(configs[row].out) for row in held)
                + f" (checking every {WAIT_S:.0f} s)"
            )
            time.sleep(WAIT_S)
        pending = held


def _committed_rows(json_path, configs: dict, console: Console) -> dict[StudyRow, dict]:
    """The rows of a study JSON written earlier (by `ablate`) finished with these settings."""
    if json_path is None or not pathlib.Path(json_path).is_file():
        return {}
    try:
        rows = json.loads(pathlib.Path(json_path).read_text()).get("rows", [])
    except (OSError, ValueError) as error:
        raise InputError(f"--json {json_path}: not a study JSON ({error})") from None
    committed = {(row["name"], row["seed"]): row for row in rows if "columns" in row}
    finished = {}
    for row, config in configs.items():
        done = committed.get((row.name, row.seed))
        if done is not None and done.get("settings") == _settings(config):
            console.say(f"[ablate] {row.label} seed {row.seed}: finished earlier ({json_path})")
            finished[row] = done
    return finished


def _print_plan(plan: Sequence[StudyRow], base: TrainConfig, console: Console) -> None:
    length = f"{base.steps} steps" if base.steps else f"{base.epochs or 'paper'} epochs"
    console.say(f"[ablate] {len(plan)} runs, preset {base.preset}, {length} each:")
    for row in plan:
        state = f"skipped: {row.skip}" if row.skip else str(row_dir(base.out, row.name, row.seed))
        console.say(f"[ablate]   {row.label:<18} seed {row.seed}  {state}")


def _finished_result(config: TrainConfig) -> dict | None:
    """A row's saved result when it was trained with these settings, else None."""
    result_path = config.out / ROW_FILE
    if result_path.is_file():
        done = json.loads(result_path.read_text())
        if done.get("settings") == _settings(config):
            return done
    return None


def _run_row(
    row: StudyRow, config: TrainConfig, data_dir, progress: bool, console: Console
) -> dict | None:
    """Train (or resume) one row and score it on the test split; reuse a finished result.

    Returns None, without training, while another live `ablate` process holds the row
    (`workers.claim_row`): several processes started with the same command share a study's rows.
    """
    done = _finished_result(config)
    if done is not None:
        console.say(
            f"[ablate] {row.label} seed {row.seed}: finished earlier ({config.out / ROW_FILE})"
        )
        return done
    with workers.claim_row(config.out, console) as claimed:
        if not claimed:
            return None
        done = _finished_result(config)  # finished by another process since the first look
        if done is not None:
            return done
        # Resume whatever is there now: a process cut off part-way may have left checkpoints.
        config = config.replace(resume=checkpoint.latest_checkpoint(config.out) is not None)
        return _train_and_score(row, config, data_dir, progress, console)


def _train_and_score(
    row: StudyRow, config: TrainConfig, data_dir, progress: bool, console: Console
) -> dict:
    console.say(f"[ablate] training {row.label} seed {row.seed} -> {config.out}")
    timing_path = config.out / "ablate_timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.is_file() else {"train_s": 0.0}
    start = time.perf_counter()
    try:
        run = loop.train_or_raise(config, console)
    finally:  # a cut-off session still counts towards the row's wall time
        timing["train_s"] += time.perf_counter() - start
        if config.out.is_dir():
            atomic_write(timing_path, json.dumps(timing))
    start = time.perf_counter()
    params, cfg, _ = checkpoint.load_model(config.out)
    columns = table1.evaluate_model(params, cfg, data_dir, progress=progress, console=console)
    result = {
        "name": row.name,
        "label": row.label,
        "seed": row.seed,
        "steps": run.step,
        "train_wall_s": round(timing["train_s"], 1),
        "eval_wall_s": round(time.perf_counter() - start, 1),
        "run": str(config.out),
        "settings": _settings(config),
        "columns": columns,
        "convergence": (
            convergence(config.out) if (config.out / loop.METRICS_FILE).is_file() else None
        ),
    }
    atomic_write(config.out / ROW_FILE, json.dumps(result, indent=2) + "\n")
    return result


WAIT_S = 30.0
"""Seconds between looks at rows another `ablate` process is training."""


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
    return {
        "rows": rows,
        "skipped": list(skipped),
        "table": table,
        "spread": spread,
        "difference": difference,
    }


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
