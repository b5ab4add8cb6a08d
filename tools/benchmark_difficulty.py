"""How hard is the synthetic benchmark: prior rows, learning-free combinations, the renderer gap.

    python -m tools.benchmark_difficulty DATA [--split test] [--json docs/results/benchmark_R.json]
        [--figure docs/images/benchmark.png] [--docs docs/data.md]

Measures on a dataset split (made by `hafmat synth`):
- the HM and AFHR rows of Table 1 (`hafmat eval --priors`: the prior maps scored as predictions);
- three learning-free combinations of the two priors (SSS, which AFHR lacks, is HM's in each):
  "AFHR fit to HM", per view and channel the least-squares affine map of the AFHR map onto the HM
  map (AFHR's detail at HM's level); "50/50 average"; and "best fixed blend", the per-map weight
  of `w HM + (1 - w) AFHR` with the best mean PSNR on the *training* split
  (`train.training.blend`, the residual head's starting point), scored on this split. Normals are
  renormalised after blending;
- "GT, no shadows": the ground-truth maps rendered by `bsdf` (shadowless, as training and scoring
  are) against the shadowed relit ground truth: the relit PSNR no prediction can exceed;
and draws one figure (photo, GT, HM and AFHR maps, the shadowed relit image under real_1 next to a
shadowless re-render of the GT maps, and their difference times 4). With --docs, the tables
between the `benchmark` markers of that markdown file are rewritten from the JSON.

The benchmark's targets (docs/data.md): every prior map within 1.5 dB of the paper's Table 1 row,
and no learning-free combination more than 1 dB above the better prior on any map.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from hafmat_jax import figures, io, schema
from hafmat_jax.errors import InputError
from hafmat_jax.relight import lights_from_meta
from train import data
from train.experiments import evaluate, table1
from train.training import blend

ROOT = pathlib.Path(__file__).resolve().parents[1]


def markers(tag: str = "") -> tuple[str, str]:
    """The markers between which --docs rewrites the tables (`<!-- benchmark[:TAG]:begin -->`)."""
    name = f"benchmark:{tag}" if tag else "benchmark"
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def affine_fit(source: np.ndarray, target: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Per channel, `a * source + b` with (a, b) the least-squares fit to `target` on `inside`."""
    out = np.empty_like(source)
    for c in range(source.shape[-1]):
        x, y = source[..., c][inside], target[..., c][inside]
        design = np.stack([x, np.ones_like(x)], axis=1)
        (a, b), *_ = np.linalg.lstsq(design, y, rcond=None)
        out[..., c] = a * source[..., c] + b
    return np.clip(out, 0.0, 1.0)


COMBINATIONS = ("AFHR fit to HM", "50/50 average", "best fixed blend")
"""The learning-free rows, in the order printed."""
BAND_DB = 1.5
"""Each prior map within this of the paper's row."""
FREE_GAIN_DB = 1.0
"""No learning-free row may beat the better prior by more than this on any map."""


def combinations(batch: dict, b: int, weights: dict) -> dict[str, dict[str, np.ndarray]]:
    """The learning-free combinations of one view's priors: {row: {map: stored encoding}}."""
    inside = batch[schema.MASK][b, ..., 0] > 0.5
    rows: dict[str, dict[str, np.ndarray]] = {name: {} for name in COMBINATIONS}
    for name in schema.MAP_NAMES:
        hm = np.asarray(batch[f"hm_{name}"][b], np.float64)
        afhr = batch.get(f"afhr_{name}")
        if afhr is None:
            for row in rows.values():
                row[name] = hm
            continue
        afhr = np.asarray(afhr[b], np.float64)
        affine = affine_fit(afhr, hm, inside)
        rows["AFHR fit to HM"][name] = blend.blend_maps(name, (1.0,), (affine,), inside)
        rows["50/50 average"][name] = blend.blend_maps(name, (0.5, 0.5), (hm, afhr), inside)
        rows["best fixed blend"][name] = blend.blend_maps(name, weights[name], (hm, afhr), inside)
    return rows


def fit_blend(root: pathlib.Path) -> dict[str, tuple[float, ...]]:
    """The best fixed per-map HM/AFHR weights on the training split (`train.training.blend`)."""
    sources = {
        name: tuple(
            f"{p}_{name}"
            for p in schema.PRIOR_SOURCES
            if f"{p}_{name}" in schema.GUIDANCE_COMPONENTS
        )
        for name in schema.MAP_NAMES
    }
    sources = {name: found for name, found in sources.items() if len(found) == 2}
    components = sorted({c for found in sources.values() for c in found})
    return blend.fit_weights(blend.load_views(root, "train", components), sources)


def measure(root: pathlib.Path, split: str) -> dict:
    """Every row of the report, plus the split's size and the fitted blend weights."""
    rows = table1.evaluate_priors(root, split, progress=True)
    weights = fit_blend(root)
    components = (*schema.HM_COMPONENTS, *schema.AFHR_COMPONENTS)
    dataset = data.Dataset(root, split, components=components, with_relit=True)
    lights = lights_from_meta(root, dataset.meta)
    scored = [n for n in schema.MAP_NAMES if n != "sss"]
    combined: dict[str, list] = {name: [] for name in COMBINATIONS}
    ceiling = []
    with dataset:
        for batch in dataset.batches(4, seed=0, drop_last=False, shard=(0, 1)):
            batch = {k: v for k, v in batch.items() if k != "path"}
            for b in range(len(batch[schema.MASK])):
                one = {k: np.asarray(v[b : b + 1]) for k, v in batch.items() if k != "valid"}
                if not batch["valid"][b]:
                    continue
                for row, fit in combinations(one, 0, weights).items():
                    predicted = {k: v[None] for k, v in fit.items()}
                    combined[row].extend(evaluate.score_batch(predicted, one, lights, scored))
                truth = {name: one[name] for name in schema.MAP_NAMES}
                ceiling.extend(evaluate.score_batch(truth, one, lights, scored=()))
    for row, scores in combined.items():
        summary = evaluate.summarise(scores)
        rows[row] = {k: v for k, v in summary.items() if k in evaluate.MATERIAL_COLUMNS}
    gap = evaluate.summarise(ceiling)
    rows["GT, no shadows"] = {k: v for k, v in gap.items() if k in evaluate.RELIT_COLUMNS}
    return {
        "dataset": str(root),
        "split": split,
        "views": len(ceiling),
        "resolution": dataset.resolution,
        "generator": dataset.meta.get("generator", {}).get("version"),
        "blend_weights": {k: list(v) for k, v in weights.items()},
        "rows": rows,
        "paper": evaluate.PAPER_PRIOR_ROWS,
        "checks": checks(rows),
    }


def checks(rows: dict) -> dict:
    """The two targets: prior maps in the band, combinations' gain over the better prior."""
    band = {}
    for prior in ("HM", "AFHR"):
        for column, value in evaluate.PAPER_PRIOR_ROWS[prior].items():
            if column in evaluate.MATERIAL_COLUMNS and column in rows[prior]:
                band[f"{prior} {column}"] = round(rows[prior][column] - value, 3)
    material = [c for c in evaluate.MATERIAL_COLUMNS if c != "SSS"]
    gains = {
        row: {c: round(rows[row][c] - max(rows["HM"][c], rows["AFHR"][c]), 3) for c in material}
        for row in COMBINATIONS
    }
    return {
        "band": band,
        "in_band": sum(abs(v) <= BAND_DB for v in band.values()),
        "gain_over_better_prior": gains,
        "max_gain": max(v for row in gains.values() for v in row.values()),
    }


def markdown(report: dict) -> str:
    """The report's tables in markdown: ours next to the paper's, and the combination's gain."""
    columns = [c for c in evaluate.COLUMNS if c not in ("Mean Material", "Mean Relit", "Total")]
    lines = [
        f"Measured on `{report['split']}` of a `hafmat synth` dataset (generator version "
        f"{report['generator']}, {report['views']} views); PSNR in dB, per image then averaged "
        '(docs/training.md#metrics). "/": the method has no such map (or the paper gives no '
        "number).",
        "",
        "| row | " + " | ".join(columns) + " |",
        "|---|" + "---|" * len(columns),
    ]

    def cell(row, column):
        value = row.get(column)
        return "/" if value is None else f"{value:.1f}"

    for name, row in report["rows"].items():
        lines.append(f"| {name} (ours) | " + " | ".join(cell(row, c) for c in columns) + " |")
        if name in report["paper"]:
            paper = report["paper"][name]
            lines.append(
                f"| {name} (paper) | " + " | ".join(cell(paper, c) for c in columns) + " |"
            )
    ours = report["rows"]
    found = report["checks"]
    lines += [
        "",
        f"Each learning-free row minus the better prior, per map (dB; the target: at most "
        f"+{FREE_GAIN_DB:.0f}):",
        "",
    ]
    for row, gains in found["gain_over_better_prior"].items():
        lines.append(f"- {row}: " + ", ".join(f"{c} {g:+.2f}" for c, g in gains.items()))
    weights = ", ".join(f"{name} {w[0]:.2f}" for name, w in report["blend_weights"].items())
    band = f"{found['in_band']}/{len(found['band'])}"
    lines += [
        "",
        f"Best fixed blend, the HM weight per map (fitted on the training split): {weights}.",
        f"Prior maps within {BAND_DB} dB of the paper: {band}.",
    ]
    for prior in ("HM", "AFHR"):
        off = [
            f"{c} {ours[prior][c] - report['paper'][prior][c]:+.1f}"
            for c in evaluate.MATERIAL_COLUMNS
            if c in report["paper"][prior] and c in ours[prior]
        ]
        lines.append(f"{prior} minus the paper, material maps (dB): {', '.join(off)}.")
    return "\n".join(lines)


def figure(root: pathlib.Path, split: str, out: pathlib.Path) -> pathlib.Path:
    """Photo, GT / HM / AFHR maps and shadowed vs shadowless relit images of two views."""
    from hafmat_jax.relight import render_srgb

    meta = data.read_meta(root)
    lights = lights_from_meta(root, meta)
    views = sorted((root / split).glob("*/*"))[:2]
    rows: list[list] = []
    labels: list[str] = []
    for view in views:
        read = io.read_image
        mask = read(view / "mask.png")[..., :1]
        truth = {n: read(view / f"{n}.png") for n in schema.MAP_NAMES}
        bare = render_srgb(
            schema.materials_from_maps({k: v[None] for k, v in truth.items()}),
            mask[None],
            lights["real_1"],
        )
        cells = {"PHOTO": read(view / "image.png")}
        for name, short in (("normal", "N"), ("diffuse", "D"), ("roughness", "R")):
            for source, folder, prefix in (
                ("GT", "", ""),
                ("HM", "guidance", "hm_"),
                ("AFHR", "guidance", "afhr_"),
            ):
                cells[f"{source} {short}"] = figures.map_cell(
                    name, read(view / folder / f"{prefix}{name}.png"), mask
                )
        shadowed = read(view / "relit_real_1.png")
        bare = np.asarray(bare)[0]  # render_srgb: already sRGB
        cells["relit real_1"] = shadowed
        cells["real_1 no shadow"] = bare
        # The shadow as the sRGB difference, in viridis over a stated 0..0.25 (not brightened).
        cells["shadow gap"] = figures.ScalarMap(bare - shadowed, 0.0, 0.25, mask)
        labels = list(cells)
        rows.append(list(cells.values()))
    io.write_png(out, figures.contact_sheet(rows, labels))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data", help="a dataset folder made by hafmat synth")
    parser.add_argument("--split", default="test")
    parser.add_argument(
        "--json", default=None, help="default: docs/results/benchmark_RESOLUTION.json"
    )
    parser.add_argument("--figure", default=str(ROOT / "docs/images/benchmark.png"))
    parser.add_argument("--docs", default=None, help="markdown file whose tables to rewrite")
    parser.add_argument(
        "--tag", default="", help="rewrite between <!-- benchmark:TAG:begin/end --> (e.g. 128)"
    )
    args = parser.parse_args(argv)
    try:
        root = pathlib.Path(args.data)
        report = measure(root, args.split)
        out = pathlib.Path(
            args.json or ROOT / f"docs/results/benchmark_{report['resolution']}.json"
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=1) + "\n")
        print(markdown(report))
        pathlib.Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
        print(f"wrote {out}, {figure(root, args.split, pathlib.Path(args.figure))}")
        if args.docs:
            path = pathlib.Path(args.docs)
            text = path.read_text()
            begin, end = markers(args.tag)
            if begin not in text or end not in text:
                raise InputError(f"{path}: no {begin} ... {end} markers to rewrite")
            head, rest = text.split(begin, 1)
            _, tail = rest.split(end, 1)
            path.write_text(f"{head}{begin}\n{markdown(report)}\n{end}{tail}")
            print(f"rewrote the tables in {path}")
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
