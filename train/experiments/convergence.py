"""The study's convergence rule: has a run's held-out PSNR stopped moving?

`hafmat ablate` records it per row (row.json, table2.json) and docs/results.md reports it.
"""

from __future__ import annotations

import json
import pathlib

from hafmat_jax.errors import InputError
from train.training.loop import METRICS_FILE

CONVERGENCE_DB = 0.2
CONVERGENCE_FRACTION = 0.25


def convergence(
    metrics_path, tolerance_db: float = CONVERGENCE_DB, fraction: float = CONVERGENCE_FRACTION
) -> dict:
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
        path = path / METRICS_FILE
    if not path.is_file():
        raise InputError(f"{path}: no such metrics file")
    evals = []
    for line in path.read_text().splitlines():
        record = json.loads(line) if line.strip() else {}
        if record.get("eval"):
            evals.append((int(record["step"]), record["eval"]))
    undecided = {
        "converged": False,
        "moved_db": None,
        "key": None,
        "window": None,
        "evaluations": len(evals),
    }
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
