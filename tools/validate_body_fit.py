"""How well a photo's guidance works: the body fit on synthetic views, where the truth is known.

    python -m tools.validate_body_fit DATA [--split test] [--limit N] [--json FILE]
        [--figure PNG] [--docs docs/predict.md]

For every view of a `hafmat synth` split: `find_person` on the photo, `body_fit.fit_body`, and
`body_fit.guidance_maps` at the view's size, scored against the view's truth:

- mask IoU: `find_person`'s mask (> 0.5) and the fitted body's silhouette against `mask.png`;
- P-Nor: mean angle between the fitted P-Nor and the view's `guidance/pnor.png` (the generator's
  simulated fit, itself a jittered body), over the pixels of the true mask where both have a
  normal; also against the true body's P-Nor (the generator's pose and camera without the jitter,
  rebuilt from meta.json's seed, drawn by the same `body_guidance.pnor_map`) and, for scale, the
  generator's P-Nor against that truth;
- DensePose: the share of the true mask's pixels where the fitted part index (I) equals
  `guidance/densepose.png`'s (the GT body's; a pixel the fit leaves empty counts as wrong);
- times: `find_person`, the fit (the first photo's includes the one compile), the maps.

With --docs, the table between the `body_fit` markers of that markdown file is rewritten from the
results; --figure draws photo, generator's P-Nor, fitted P-Nor, DensePose both ways and the two
silhouettes for the first four views.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import subprocess
import sys
import time
from typing import Any

import numpy as np

from hafmat_jax import body, body_fit, body_guidance, figures, io
from hafmat_jax.errors import InputError
from hafmat_jax.person import find_person
from hafmat_jax.schema import decode_normal
from train.synth import subjects, view

MARKERS = ("<!-- body_fit:begin -->", "<!-- body_fit:end -->")
FIGURE_VIEWS = 4


def angles(a: np.ndarray, b: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Angles in degrees between two [H, W, 3] stored normal maps at the `inside` pixels."""
    x, y = np.asarray(decode_normal(a))[inside], np.asarray(decode_normal(b))[inside]
    cos = np.sum(x * y, -1) / np.maximum(
        np.linalg.norm(x, axis=-1) * np.linalg.norm(y, axis=-1), 1e-12
    )
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def has_normal(pnor: np.ndarray) -> np.ndarray:
    """[H, W] where a stored P-Nor holds a normal: it is 0 outside its body (a stored 0 would be
    the normal -(1, 1, 1)/sqrt(3), which faces away from the camera and is never seen)."""
    return np.any(pnor > 0, axis=-1)


def part_agreement(truth: np.ndarray, fitted: np.ndarray, inside: np.ndarray) -> float:
    """Share of the `inside` pixels where two [H, W, 3] DensePose maps name the same part."""
    return float(
        np.mean(np.rint(truth[..., 0] * 24)[inside] == np.rint(fitted[..., 0] * 24)[inside])
    )


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two [H, W] bool masks."""
    return float(np.logical_and(a, b).sum() / max(np.logical_or(a, b).sum(), 1))


def true_pnor(seed: int, subject_index: int, view_index: int, size: int) -> np.ndarray:
    """The P-Nor of a view's true body (no fit jitter): [size, size, 3] stored normals."""
    subject = subjects.sample_subject(seed, subject_index)
    _, _, posed = subjects.posed_body(subject.shape, subject.pose)
    _, _, camera = view.view_camera(posed, seed, subject_index, view_index)
    normals = camera.directions(body.vertex_normals(posed, body.load_assets().triangles))
    return body_guidance.pnor_map(camera.points(posed), normals, size, size)


def measure_view(folder: pathlib.Path, seed: int) -> tuple[dict, dict]:
    """One view's scores and maps (see the module doc)."""
    photo = io.read_image(folder / "image.png", channels=3)
    mask = io.read_image(folder / "mask.png")[..., 0] > 0.5
    pnor = io.read_image(folder / "guidance" / "pnor.png", channels=3)
    densepose = io.read_image(folder / "guidance" / "densepose.png", channels=3)
    row: dict[str, Any] = {"view": f"{folder.parent.name}/{folder.name}"}
    start = time.perf_counter()
    person = find_person(photo, name=row["view"])
    row["find_person_s"] = time.perf_counter() - start
    start, cpu = time.perf_counter(), time.process_time()
    fit = body_fit.fit_body(photo, person)
    row["fit_s"], row["fit_cpu_s"] = time.perf_counter() - start, time.process_time() - cpu
    start = time.perf_counter()
    maps = body_fit.guidance_maps(fit)
    row["maps_s"] = time.perf_counter() - start
    fitted = maps["mask"][..., 0] > 0.5
    truth = true_pnor(
        seed, int(folder.parent.name.split("_")[-1]), int(folder.name[-2:]), mask.shape[0]
    )
    both = mask & fitted & has_normal(pnor)
    true_both = mask & fitted & has_normal(truth)
    row.update(
        person_iou=iou(person.mask > 0.5, mask),
        fit_iou=iou(fitted, mask),
        fit_coverage=float(fitted[mask].mean()),
        pnor_deg=float(angles(maps["pnor"], pnor, both).mean()),
        pnor_vs_truth_deg=float(angles(maps["pnor"], truth, true_both).mean()),
        generator_pnor_vs_truth_deg=float(angles(pnor, truth, mask & has_normal(pnor)).mean()),
        true_silhouette_iou=iou(has_normal(truth), mask),
        part_agreement=part_agreement(densepose, maps["densepose"], mask),
        keypoint_error_px=float(np.nanmedian(fit.keypoint_error_px)),
        fitted_keypoints=int(np.isfinite(fit.keypoint_error_px).sum()),
        steps=list(fit.num_steps),
        success=bool(fit.success),
    )
    masks = np.stack([mask, fitted, np.zeros_like(mask)], -1).astype(np.float32)
    shown = {"photo": photo, "pnor": pnor, "fit_pnor": maps["pnor"], "densepose": densepose}
    shown.update(fit_densepose=maps["densepose"], masks=masks)
    return row, shown


SUMMARY = (
    "person_iou",
    "fit_iou",
    "pnor_deg",
    "pnor_vs_truth_deg",
    "generator_pnor_vs_truth_deg",
    "part_agreement",
    "keypoint_error_px",
)


def machine() -> dict:
    """Where the numbers were measured: CPU model, cores, load, date, versions."""
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        model = next(
            (
                line.split(":", 1)[1].strip()
                for line in lscpu.splitlines()
                if line.startswith("Model name")
            ),
            platform.processor(),
        )
    except OSError:
        model = platform.processor()
    import jax
    import mediapipe

    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "jax": jax.__version__,
        "mediapipe": mediapipe.__version__,
    }


def measure(root: pathlib.Path, split: str, limit: int | None) -> tuple[dict, list]:
    """Every view of `split` (the first `limit`): rows, failures, summary; and figure maps."""
    meta_path = root / "meta.json"
    if not meta_path.is_file():
        raise InputError(f"{root}: not a hafmat synth dataset (no meta.json)")
    meta = json.loads(meta_path.read_text())
    seed = int(meta["generator"]["seed"])
    folders = sorted((root / split).glob("subject_*/view_*"))[:limit]
    if not folders:
        raise InputError(f"{root}: split {split!r} has no views")
    rows: list[dict] = []
    failures: list[dict[str, str]] = []
    shown: list[dict[str, np.ndarray]] = []
    for folder in folders:
        try:
            row, maps = measure_view(folder, seed)
        except InputError as error:  # the photo gave no usable person: say which and why
            failures.append({"view": f"{folder.parent.name}/{folder.name}", "error": str(error)})
            continue
        rows.append(row)
        if len(shown) < FIGURE_VIEWS:
            shown.append(maps)
        print(
            " ".join(
                f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
            ),
            flush=True,
        )
    summary = {}
    for key in SUMMARY:
        values = np.asarray([row[key] for row in rows])
        summary[key] = (
            {"mean": float(values.mean()), "min": float(values.min()), "max": float(values.max())}
            if len(values)
            else None
        )

    def median(key, chosen):
        return float(np.median([row[key] for row in chosen])) if chosen else None

    summary["first_fit_s"] = rows[0]["fit_s"] if rows else None
    summary["fit_s_median"] = median("fit_s", rows[1:])  # after the compile
    summary["fit_cpu_s_median"] = median("fit_cpu_s", rows[1:])
    summary["find_person_s_median"] = median("find_person_s", rows)
    summary["maps_s_median"] = median("maps_s", rows)
    report = {
        "dataset": str(root),
        "split": split,
        "resolution": meta.get("resolution"),
        "seed": seed,
        "views": len(folders),
        "fitted": len(rows),
        "failures": failures,
        "summary": summary,
        "rows": rows,
        "machine": machine(),
    }
    return report, shown


def markdown(report: dict) -> str:
    """The docs table of a report."""
    s, m = report["summary"], report["machine"]

    def cell(key, digits, scale=1.0):
        v = s[key]
        low, high = v["min"] * scale, v["max"] * scale
        return f"{v['mean'] * scale:.{digits}f} ({low:.{digits}f}-{high:.{digits}f})"

    lines = [
        f"Measured on `{report['split']}` of `{report['dataset']}` ({report['resolution']}², seed "
        f"{report['seed']}: {report['views']} views, {report['fitted']} fitted); mean (min-max) "
        "over the views.",
        "",
        "| measure | value |",
        "|---|---|",
        f"| mask IoU, `find_person` vs `mask.png` | {cell('person_iou', 3)} |",
        f"| mask IoU, fitted body vs `mask.png` | {cell('fit_iou', 3)} |",
        f"| P-Nor error vs the view's `guidance/pnor.png`, degrees | {cell('pnor_deg', 1)} |",
        f"| P-Nor error vs the true body's P-Nor, degrees | {cell('pnor_vs_truth_deg', 1)} |",
        "| for scale: the generator's own P-Nor vs the true body's, degrees | "
        f"{cell('generator_pnor_vs_truth_deg', 1)} |",
        f"| DensePose part agreement vs `guidance/densepose.png` | {cell('part_agreement', 3)} |",
        "| fitted keypoints' median distance from mediapipe's, px | "
        f"{cell('keypoint_error_px', 1)} |",
        f"| time: first fit (includes the compile) | {s['first_fit_s']:.0f} s |",
        f"| time: each later fit, median (CPU time) | {s['fit_s_median']:.1f} s "
        f"({s['fit_cpu_s_median']:.1f} s) |",
        f"| time: `find_person`, `guidance_maps`, median | {s['find_person_s_median']:.2f} s, "
        f"{s['maps_s_median']:.2f} s |",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores (load average {m['load_average'][0]} at the "
        f"end), {m['date']}, jax {m['jax']}, mediapipe {m['mediapipe']}.",
    ]
    for failure in report["failures"]:
        lines.append(f"Not fitted: `{failure['view']}`: {failure['error']}")
    return "\n".join(lines)


def figure(shown: list, out: pathlib.Path) -> pathlib.Path:
    """One row per view: photo, P-Nor (generator, fit), DensePose (truth, fit), masks."""
    columns = ("photo", "pnor", "fit_pnor", "densepose", "fit_densepose", "masks")
    labels = (
        "PHOTO",
        "P-NOR (DATA)",
        "P-NOR (FIT)",
        "DENSEPOSE (GT)",
        "DENSEPOSE (FIT)",
        "MASK R, FIT G",
    )
    rows = [[maps[c] for c in columns] for maps in shown]
    io.write_png(out, figures.contact_sheet(rows, labels))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("data", type=pathlib.Path, help="a hafmat synth dataset")
    parser.add_argument("--split", default="test")
    parser.add_argument("--limit", type=int, default=None, help="only the first N views")
    parser.add_argument("--json", type=pathlib.Path, help="write the report here")
    parser.add_argument("--figure", type=pathlib.Path, help="draw the first views here (PNG)")
    parser.add_argument("--docs", type=pathlib.Path, help="rewrite the body_fit table here")
    args = parser.parse_args(argv)
    try:
        report, shown = measure(args.data, args.split, args.limit)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(report, indent=1) + "\n")
        if args.figure and shown:
            figure(shown, args.figure)
        if args.docs:
            text = args.docs.read_text()
            begin, end = MARKERS
            if begin not in text or end not in text:
                raise InputError(f"{args.docs}: no {begin} ... {end} markers to rewrite")
            head, rest = text.split(begin, 1)
            _, tail = rest.split(end, 1)
            args.docs.write_text(f"{head}{begin}\n{markdown(report)}\n{end}{tail}")
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
