"""docs/results.md from the committed study JSON (docs/results/**.json): never typed by hand.

Inputs (each optional; a missing one is reported as not run yet, with the command that makes it):

- ``table1.json``: `hafmat eval --priors --checkpoint RUN --json docs/results/table1.json` (the
  HM and AFHR prior rows, the learning-free prior blend and a Full row on the test split);
  ``table1_paper_head.json``, the same for the paper-head Full (its HAFMat row is added).
- ``STUDY/table2.json`` for each study of `STUDIES` (``residual/``: the prior-residual heads,
  ``paper/``: the paper's heads): `hafmat ablate ... --json docs/results/STUDY/table2.json`
  (every row, seed, steps, wall time, the difference to Full, skipped rows, the machine and the
  command), and ``STUDY/curves.json`` / ``curves.png``: every row's held-out PSNR series,
  collected by ``--curves STUDY=DIR`` from DIR/ROW/seedN/metrics.jsonl.
- ``fig5.json`` / ``fig5.png``: `hafmat fig5 --checkpoint FULL_RUN --data DIR --out
  docs/results`.
- ``notes.md``: the hand-written reading (why something does or does not reproduce), included
  as is; every number in the tables comes from the JSON.

Command: ``hafmat results [--results docs/results] [--out docs/results.md]
[--curves STUDY=DIR ...]``.
"""

from __future__ import annotations

import json
import math
import pathlib

from hafmat_jax.config import ABLATION_LABELS
from hafmat_jax.errors import InputError
from hafmat_jax.weights import atomic_write
from train.experiments import evaluate

COLUMNS = evaluate.COLUMNS

#: The paper's Table 2 (ablations on its synthetic dataset; HAFMat.tex, table-ablation_on_syn),
#: one tuple of `evaluate.COLUMNS` values per study row name.
PAPER_TABLE2 = {
    name: dict(zip(COLUMNS, values, strict=True))
    for name, values in {
        "wo_guid": (
            21.7,
            26.2,
            23.4,
            38.1,
            40.3,
            23.3,
            22.3,
            22.6,
            22.7,
            22.2,
            24.2,
            29.9,
            22.9,
            26.4,
        ),
        "wo_pguid": (
            22.0,
            27.6,
            25.0,
            40.6,
            42.3,
            24.4,
            22.7,
            22.9,
            23.0,
            22.7,
            24.8,
            31.5,
            23.4,
            27.5,
        ),
        "wo_maffm": (
            21.7,
            26.1,
            24.3,
            39.7,
            41.8,
            23.8,
            22.4,
            22.7,
            22.7,
            22.3,
            24.0,
            30.7,
            23.0,
            26.9,
        ),
        "wo_dino": (
            22.1,
            27.4,
            24.8,
            40.2,
            42.3,
            24.0,
            22.6,
            22.7,
            22.8,
            22.6,
            24.5,
            31.4,
            23.2,
            27.3,
        ),
        "wo_hm": (
            22.0,
            26.6,
            24.1,
            39.1,
            41.7,
            23.6,
            22.3,
            22.6,
            22.6,
            22.2,
            24.3,
            30.7,
            22.9,
            26.8,
        ),
        "wo_afhr": (
            22.1,
            27.1,
            24.9,
            40.3,
            42.3,
            24.0,
            22.6,
            22.1,
            22.9,
            22.5,
            24.4,
            31.3,
            23.1,
            27.2,
        ),
        "full": (
            22.5,
            28.3,
            25.3,
            40.8,
            42.5,
            24.8,
            22.9,
            23.2,
            23.1,
            22.8,
            24.9,
            31.9,
            23.6,
            27.7,
        ),
    }.items()
}

#: The two studies: docs/results/NAME/ holds each one's table2.json and curves.
STUDIES = {
    "residual": "Table 2 with the prior-residual heads (`--prior-head residual`, not the paper's)",
    "paper": "Table 2 with the paper's heads (`--prior-head paper`)",
}
NO_BASE_ROWS = ("wo_guid", "wo_pguid")
"""Rows whose guidance holds no material prior: in the residual study they keep the paper head."""

#: The study, step by step (N: the step count the convergence rule accepts for Full).
STUDY_COMMANDS = (
    "hafmat synth data/bench128 --subjects 256 --views 2 --resolution 128 --seed 0",
    "# ablate starts one process per CPU core itself (--workers); they share the rows",
    "hafmat ablate --data data/bench128 --out study_residual --prior-head residual --preset small "
    "--lr 0.001 --schedule cosine --warmup 100 --steps N --eval-every 250 --eval-samples 16 "
    "--checkpoint-every 250 --seeds 0,1 --seed-rows full --json docs/results/residual/table2.json",
    "hafmat ablate --data data/bench128 --out study_paper --prior-head paper (the same flags) "
    "--json docs/results/paper/table2.json",
    "hafmat eval --priors --checkpoint study_residual/full/seed0 --data data/bench128 "
    "--json docs/results/table1.json",
    "hafmat eval --checkpoint study_paper/full/seed0 --data data/bench128 "
    "--json docs/results/table1_paper_head.json",
    "hafmat fig5 --checkpoint study_residual/full/seed0 --data data/bench128 --out docs/results",
    "hafmat results --curves residual=study_residual --curves paper=study_paper",
)

HEADER = "<!-- Generated by `hafmat results` from docs/results/*.json; do not edit by hand. -->"


def _load(folder: pathlib.Path, name: str) -> dict | None:
    path = folder / name
    return json.loads(path.read_text()) if path.is_file() else None


def _number(value, signed: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "/"
    return f"{value:+.2f}" if signed else f"{value:.2f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def table1_section(table1: dict | None, paper_head: dict | None = None) -> list[str]:
    """Table 1: our HM, AFHR, prior-blend and Full rows beside the paper's."""
    lines = ["## Table 1 (test split)", ""]
    if table1 is None:
        command = "hafmat eval --priors --checkpoint STUDY/full/seed0 --data DATA --json FILE"
        return [*lines, f"Not run yet: `{command}` (FILE: docs/results/table1.json).", ""]
    ours = dict(table1["rows"])
    for label, row in (paper_head or {}).get("rows", {}).items():
        ours[f"{label}, paper head"] = row
    rows = []
    models = [label for label in ours if label.startswith("HAFMat")]
    for label, row in ours.items():
        rows.append([f"{label} (ours)", *(_number(row.get(c)) for c in COLUMNS)])
        paper = evaluate.PAPER_PRIOR_ROWS.get(label)
        if paper is None and models and label == models[-1]:  # the paper's row once, after ours
            paper = PAPER_TABLE2["full"]
        if paper is not None:
            # The paper's HAFMat row is its own model (paper preset, 512², its data), whatever
            # preset our row was trained with.
            theirs = "HAFMat" if label.startswith("HAFMat") else label
            rows.append([f"{theirs} (paper)", *(_number(paper.get(c)) for c in COLUMNS)])
    lines += _table(["Method", *COLUMNS], rows)
    return [
        *lines,
        "",
        "PSNR in dB; `/`: a map the method does not predict (AFHR has no SSS). Prior blend: per "
        "map the fixed `w HM + (1 - w) AFHR` with the best mean PSNR on the training split "
        "(SSS: HM's), no learning; the residual heads start there.",
        "",
    ]


INPUT_COLUMNS = ("N", "D", "R", "S", "SSS", "Total")


def inputs_section(table1: dict | None, table2: dict | None) -> list[str]:
    """Does Full beat its own inputs? Full minus the better prior and minus the prior blend."""
    if table1 is None or table2 is None:
        return []
    full_label = next((r["label"] for r in table2["rows"] if r["name"] == "full"), None)
    if full_label is None or full_label not in table2["table"]:
        return []
    full = table2["table"][full_label]
    spread = table2["spread"].get(full_label, {})
    rows = table1["rows"]
    better = {c: max(rows[p][c] for p in ("HM", "AFHR") if c in rows[p]) for c in INPUT_COLUMNS}
    lines = [
        "### Does the network beat its inputs?",
        "",
        f"{full_label} of this study (mean over its seeds) minus the better of the two priors "
        "and minus the learning-free prior blend, per column (dB); a difference counts only when "
        "it exceeds Full's seed spread (half-range" + (")." if spread else "; one seed: unknown)."),
        "",
    ]
    table = []
    beats = {"better prior": 0, "prior blend": 0}
    for name, reference in (("better prior", better), ("prior blend", rows.get("Prior blend"))):
        if reference is None:
            continue
        cells = []
        for c in INPUT_COLUMNS:
            gain = full[c] - reference[c]
            noise = spread.get(c)
            # Compared at the table's precision, so a tie on the page is not a win.
            wins = noise is not None and round(gain, 2) > round(noise, 2)
            beats[name] += wins and c != "Total"
            cells.append(f"{gain:+.2f}" + (" (beats)" if wins else ""))
        table.append([f"Full minus {name}", *cells])
    if spread:
        table.append(["Full's seed spread", *(f"±{spread.get(c, 0.0):.2f}" for c in INPUT_COLUMNS)])
    lines += _table(["", *INPUT_COLUMNS], table)
    return [*lines, ""]


def _row_name(label: str, table2: dict) -> str | None:
    for row in table2["rows"]:
        if row["label"] == label:
            return row["name"]
    return None


def table2_section(
    table2: dict | None, title: str = "Table 2 (ablations, test split)", residual: bool = False
) -> list[str]:
    """Table 2: ours (mean ± half-range over seeds) and the paper's, then both differences."""
    lines = [f"## {title}", ""]
    if table2 is None:
        return [*lines, "Not run yet (the study command is under Reproduce).", ""]
    if residual:
        no_base = [ABLATION_LABELS[n] for n in NO_BASE_ROWS]
        lines += [
            f"Rows without material priors in their guidance ({', '.join(no_base)}) have no "
            "base to correct and keep the paper head in this study too; w/o material priors "
            "corrects P-Nor for its normal map and keeps the paper head for the others. Rows "
            f"marked{SHARED_MARK} are the paper-head study's runs: with no base, both studies "
            "train the same model.",
            "",
        ]
    ours, paper_rows, diff_rows = [], [], []
    paper_full = PAPER_TABLE2["full"]
    for label, row in table2["table"].items():
        spread = table2["spread"].get(label, {})
        cells = [
            _number(row.get(c)) + (f" ± {spread[c]:.2f}" if c in spread else "") for c in COLUMNS
        ]
        ours.append([label, *cells])
        name = _row_name(label, table2)
        paper = PAPER_TABLE2.get(name) if name is not None else None
        if paper is not None:
            paper_rows.append([label, *(_number(paper[c]) for c in COLUMNS)])
        if name != "full":
            ours_diff = table2["difference"].get(label, {})
            cells = []
            for c in COLUMNS:
                mine = _number(ours_diff.get(c), signed=True)
                theirs = _number(paper[c] - paper_full[c], signed=True) if paper else "/"
                cells.append(f"{mine} / {theirs}")
            diff_rows.append([label, *cells])
    lines += ["Ours (mean ± half-range over seeds where a row has two):", ""]
    lines += _table(["Row", *COLUMNS], ours)
    lines += ["", "The paper's:", "", *_table(["Row", *COLUMNS], paper_rows)]
    lines += [
        "",
        "Difference to Full, ours / the paper's (dB; negative: the ablation is worse):",
        "",
    ]
    lines += _table(["Row", *COLUMNS], diff_rows)
    if table2["skipped"]:
        lines += ["", "Skipped rows:", ""]
        lines += [f"- {s['label']}: {s['reason']}" for s in table2["skipped"]]
    lines += ["", *reading(table2)]
    return [*lines, ""]


def reading(table2: dict) -> list[str]:
    """A plain reading of Table 2's Total column: does each ablation lose to Full, as in the paper,
    by more than the seed spread of Full?"""
    full_label = next((r["label"] for r in table2["rows"] if r["name"] == "full"), None)
    if full_label is None:
        return []
    if not table2["spread"]:
        return [
            "Reading: one seed per row, so the seed spread is unknown and no difference can be "
            "told from seed noise (run with --seeds 0,1).",
            "",
        ]
    noise = max(table2["spread"].get(label, {}).get("Total", 0.0) for label in table2["table"])
    lines = [f"Reading (Total column; seed spread up to ±{noise:.2f} dB):", ""]
    for label, diff in table2["difference"].items():
        name = _row_name(label, table2)
        if name == "full" or "Total" not in diff:
            continue
        ours = diff["Total"]
        paper = PAPER_TABLE2.get(name) if name is not None else None
        paper_diff = paper["Total"] - PAPER_TABLE2["full"]["Total"] if paper else None
        if abs(ours) <= 2 * noise:
            verdict = "within twice the seed spread of Full: no measurable effect"
        elif ours < 0:
            verdict = "worse than Full"
        else:
            verdict = "better than Full"
        against = (
            ""
            if paper_diff is None
            else (
                f"; the paper: {paper_diff:+.2f} dB — "
                + ("reproduces" if ours < -2 * noise and paper_diff < 0 else "does not reproduce")
            )
        )
        lines.append(f"- {label}: {ours:+.2f} dB, {verdict}{against}.")
    return lines


def runs_section(table2: dict | None) -> list[str]:
    """Wall time, steps, seed and convergence of every run; the machine and the command."""
    if table2 is None:
        return []
    rows = []
    for row in table2["rows"]:
        conv = row.get("convergence") or {}
        moved = conv.get("moved_db")
        rule = (
            "/"
            if moved is None
            else f"{'yes' if conv['converged'] else 'no'} ({moved:.2f} dB, {conv['key']})"
        )
        rows.append(
            [
                row["label"],
                str(row["seed"]),
                str(row["steps"]),
                f"{row['train_wall_s'] / 60:.1f}",
                f"{row['eval_wall_s']:.0f}",
                rule,
            ]
        )
    machine = table2.get("machine", {})
    lines = ["### Runs", ""]
    lines += _table(
        [
            "Row",
            "Seed",
            "Steps",
            "Train (min)",
            "Eval (s)",
            "Converged (< 0.2 dB over the last quarter)",
        ],
        rows,
    )
    lines += ["", "Machine: " + ", ".join(f"{k} {v}" for k, v in machine.items()), ""]
    settings = table2.get("settings", {})
    if settings:
        lines += [
            "Settings shared by every row: "
            + ", ".join(f"`{k}={v}`" for k, v in settings.items() if k not in ("ablation", "seed")),
            "",
        ]
    return lines


def fig5_section(fig5: dict | None) -> list[str]:
    """The Fig. 5 figure, the mean w_g table, the per-component changes and the paper's claims."""
    lines = ["## Fig. 5: MAFFM fusion weights", ""]
    if fig5 is None:
        command = "hafmat fig5 --checkpoint STUDY/full/seed0 --data DATA --out OUT"
        return [*lines, f"Not run yet: `{command}` (OUT: docs/results).", ""]
    lines += [
        f"![w_g of each decoder, shallow (S) and medium (M) stage](results/{fig5['figure']})",
        "",
        f"{fig5['views']} {fig5['split']} views, checkpoint step {fig5['step']}. "
        "Mean w_g over the body (w_g: the weight of the guidance features, eq. 6):",
        "",
    ]
    decoders = sorted(
        {k.split("/")[0] for k in fig5["mean_w_g"]}, key=["normal", "diffuse", "ssr"].index
    )
    lines += _table(
        ["Decoder", "shallow", "medium"],
        [
            [d, _number(fig5["mean_w_g"][f"{d}/shallow"]), _number(fig5["mean_w_g"][f"{d}/medium"])]
            for d in decoders
        ],
    )
    lines += [
        "",
        "Drop in mean w_g when one guidance component is zeroed at inference "
        "(positive: the decoder weighted the guidance more with it):",
        "",
    ]
    keys = [f"{d}/{s}" for d in decoders for s in ("shallow", "medium")]
    lines += _table(
        ["Zeroed", *keys],
        [[group, *(f"{change[k]:+.4f}" for k in keys)] for group, change in fig5["change"].items()],
    )
    lines += ["", "The paper's claims:", ""]
    for claim in fig5["claims"]:
        verdict = {True: "agrees", False: "does not agree", None: "cannot be checked"}
        lines.append(
            f"- {claim['claim']}: the per-component reading {verdict[claim['agrees']]}; "
            f"the raw mean w_g {verdict[claim['raw_agrees']]}."
        )
    return [*lines, ""]


def reproduce_section(studies: dict) -> list[str]:
    lines = ["## Reproduce", ""]
    for name, table2 in studies.items():
        if table2 and table2.get("command"):
            lines += [
                f"The {name} study as it ran (resumable: run it again to continue a cut-off "
                "study):",
                "",
                "```",
                table2["command"],
                "```",
                "",
            ]
    lines += [
        "The whole study, in order (N: the steps per row; a larger N run later extends every "
        "row from its checkpoint, and the convergence line says whether Full met the rule):",
        "",
        "```",
        *STUDY_COMMANDS,
        "```",
        "",
        "The tables of this page: `hafmat results` (from docs/results/**.json).",
        "",
    ]
    return lines


def collect_curves(study_dir, table2: dict) -> dict:
    """Each study row's held-out material-mean PSNR at every evaluation, from its metrics.jsonl.

    Returns:
        {"key": "psnr_material", "rows": [{"label", "seed", "steps": [...], "psnr": [...]}]}.

    Raises:
        InputError: a row's run folder (STUDY/ROW/seedN) has no metrics file.
    """
    from train.experiments import plot
    from train.experiments.study import row_dir

    rows = []
    for row in table2["rows"]:
        run = row_dir(study_dir, row["name"], row["seed"])
        records, _ = plot.read_metrics(run / plot.METRICS_FILE)
        evals = [
            (r["step"], r["eval"]["psnr_material"])
            for r in records
            if "psnr_material" in r.get("eval", {})
        ]
        rows.append(
            {
                "label": row["label"],
                "seed": row["seed"],
                "steps": [s for s, _ in evals],
                "psnr": [v for _, v in evals],
            }
        )
    return {"key": "psnr_material", "rows": rows}


def draw_curves(curves: dict, out) -> None:
    """One panel: held-out material-mean PSNR against step, a line per row and seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=120)
    colours: dict[str, str] = {}
    for row in curves["rows"]:
        colour = colours.setdefault(row["label"], f"C{len(colours)}")
        style = "-" if row["seed"] == 0 else "--"
        ax.plot(
            row["steps"],
            row["psnr"],
            style,
            color=colour,
            marker="o",
            markersize=3,
            label=f"{row['label']} (seed {row['seed']})",
        )
    ax.set_xlabel("training step")
    ax.set_ylabel("held-out PSNR, mean of the 5 maps (dB)")
    ax.set_title("Study runs: held-out material PSNR during training")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def curves_section(curves: dict | None, study: str) -> list[str]:
    if curves is None:
        return []
    return [
        "### Training curves",
        "",
        f"![held-out material PSNR of every run against step](results/{study}/curves.png)",
        "",
        "Held-out PSNR (mean of the five maps, 16 test views) at every evaluation of every run "
        f"(`hafmat results --curves {study}=DIR` collects them into "
        f"docs/results/{study}/curves.json).",
        "",
    ]


def _study_intro(table2: dict) -> list[str]:
    lines = [
        f"Preset `{table2['preset']}`, {table2['steps']} steps per row, seeds "
        f"{table2['seeds']}. The convergence rule: the held-out Total (or material "
        "mean) PSNR of a run moves by less than 0.2 dB over the last quarter of its "
        "training (`train.experiments.convergence`); the Runs table says which runs met it.",
        "",
    ]
    unconverged = [
        f"{row['label']} seed {row['seed']}"
        for row in table2["rows"]
        if not (row.get("convergence") or {}).get("converged", False)
    ]
    if unconverged:
        lines += [
            f"**Partial: {len(unconverged)} of {len(table2['rows'])} runs did not meet the "
            f"convergence rule** ({', '.join(unconverged)}); read those numbers as a reading "
            "at this training length. The same `ablate` command with a larger `--steps` "
            "extends every row from its checkpoint.",
            "",
        ]
    return lines


SHARED_MARK = " *"
"""Marks a residual-study row taken from the paper-head study (`with_shared_rows`)."""


def with_shared_rows(residual: dict | None, paper: dict | None) -> dict | None:
    """The residual study with the no-base rows it lacks taken from the paper-head study.

    A row whose guidance holds no material prior has no base, so it trains the same model in
    both studies (bit for bit: same config, seed and data); the residual study may leave it to
    the paper-head one. Such rows are labelled with SHARED_MARK.
    """
    if residual is None or paper is None:
        return residual
    have = {(row["name"], row["seed"]) for row in residual["rows"]}
    extra = [
        {**row, "label": row["label"] + SHARED_MARK}
        for row in paper["rows"]
        if row["name"] in NO_BASE_ROWS and (row["name"], row["seed"]) not in have
    ]
    if not extra:
        return residual
    from train.experiments.study import summarise_study

    return {**residual, **summarise_study([*residual["rows"], *extra], residual["skipped"])}


def build(folder) -> str:
    """docs/results.md's text from the JSON in `folder`."""
    folder = pathlib.Path(folder)
    table1 = _load(folder, "table1.json")
    studies = {name: _load(folder / name, "table2.json") for name in STUDIES}
    studies["residual"] = with_shared_rows(studies["residual"], studies["paper"])
    lines = [HEADER, "", "# Results: Table 1, Table 2 and Fig. 5 on the synthetic benchmark", ""]
    lines += table1_section(table1, _load(folder, "table1_paper_head.json"))
    for name, title in STUDIES.items():
        table2 = studies[name]
        lines += table2_section(table2, title, residual=name == "residual")
        if table2 is None:
            continue
        lines += _study_intro(table2) + inputs_section(table1, table2)
        lines += runs_section(table2) + curves_section(_load(folder / name, "curves.json"), name)
    lines += fig5_section(_load(folder, "fig5.json"))
    notes = folder / "notes.md"
    if notes.is_file():
        lines += ["## Notes", "", notes.read_text().strip(), ""]
    lines += reproduce_section(studies)
    return "\n".join(lines)


def write_curves(folder, name: str, study_dir) -> list[str]:
    """Collect study `name`'s held-out PSNR series from its run folders in `study_dir` into
    FOLDER/NAME/curves.json and draw FOLDER/NAME/curves.png (`hafmat results --curves`).

    Raises:
        InputError: FOLDER/NAME/table2.json is missing, or a row's run has no metrics file.
    """
    folder = pathlib.Path(folder)
    table2 = _load(folder / name, "table2.json")
    if table2 is None:
        raise InputError(f"--curves needs {folder / name / 'table2.json'}")
    try:
        curves = collect_curves(study_dir, table2)
    except InputError as e:
        raise InputError(f"--curves {name}={study_dir}: {e}") from None
    atomic_write(folder / name / "curves.json", json.dumps(curves, indent=1) + "\n")
    draw_curves(curves, folder / name / "curves.png")
    return [str(folder / name / "curves.json"), str(folder / name / "curves.png")]


def write_page(folder, out) -> str:
    """docs/results.md (`out`) from the JSON in `folder`; returns the path written."""
    atomic_write(out, build(folder) + "\n")
    return str(out)
