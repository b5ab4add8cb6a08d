"""`generate`: a whole synthetic dataset, checked first, built in a staging folder, then moved in.

The steps: check every argument and the output folder (nothing is written before they pass), write
the relighting environment maps, split the subjects, then per subject build the body once and
compute its views (`view.make_view`) while two threads write the previous views' PNGs, and last
meta.json (`writer` moves the finished dataset into OUT).

Reproducibility: the random streams are keyed by (seed, subject, view) only, so the same seed gives
the same bytes, and a subject does not change when more subjects are asked for (the split does).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import numbers
import pathlib
from dataclasses import asdict

import numpy as np

import bsdf
from hafmat_jax import config, relight
from hafmat_jax.errors import InputError
from hafmat_jax.schema import DATASET_FORMAT, SPLITS
from train.console import Console
from train.synth import envmaps, view, writer
from train.synth.subjects import sample_subject

VERSION = "3"
TEST_FRACTION = 0.25
"""Default fraction of subjects held out for the test split."""
MAX_RESOLUTION = 4096


def _check_count(flag: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise InputError(f"{flag} must be an integer >= {low}, got {value!r}")


def presets_for(resolution: int) -> list[str]:
    """The model presets (hafmat_jax.config.PRESETS) that can train and predict at `resolution`²."""
    usable = []
    for name in config.PRESETS:
        try:
            dataclasses.replace(config.preset(name), resolution=resolution)
        except InputError:
            continue
        usable.append(name)
    return usable


def check_arguments(
    subjects: int, views: int, resolution: int, seed: int, test_fraction: float
) -> None:
    """Raise InputError (one line naming the flag) for any argument `generate` cannot use."""
    _check_count("--subjects", subjects, 1)
    _check_count("--views", views, 1)
    _check_count("--seed", seed, 0)
    _check_count("--resolution", resolution, 1)
    if resolution > MAX_RESOLUTION:
        raise InputError(f"--resolution must be at most {MAX_RESOLUTION}, got {resolution}")
    if not presets_for(resolution):
        natives = ", ".join(f"{config.preset(p).resolution} ({p})" for p in config.PRESETS)
        raise InputError(
            f"--resolution {resolution}: no preset ({', '.join(config.PRESETS)}) can use it; "
            f"the model needs sides that are multiples of {config.RESOLUTION_MULTIPLE}, e.g. "
            f"{natives}"
        )
    if (
        isinstance(test_fraction, bool)
        or not isinstance(test_fraction, numbers.Real)
        or not 0 < test_fraction < 1
    ):
        raise InputError(f"--test-fraction must be a number in (0, 1), got {test_fraction!r}")


def split_subjects(names: list[str], seed: int, test_fraction: float) -> dict[str, list[str]]:
    """Disjoint train/test subject lists (at least one test subject when there are two or more).

    round(count x test_fraction) subjects, at least 1 and at most count - 1, drawn by the seed.
    """
    count = len(names)
    test_count = min(max(round(count * test_fraction), 1 if test_fraction > 0 else 0), count - 1)
    order = np.random.default_rng([seed, 2]).permutation(count)
    test = sorted(names[i] for i in order[:test_count])
    return {"train": [n for n in names if n not in test], "test": test}


def describe_split(splits: dict[str, list[str]]) -> str:
    """ "split: N train subjects, M test subjects" (the line `generate` reports)."""
    return "split: " + ", ".join(f"{len(splits[s])} {s} subjects" for s in SPLITS)


def generate(
    out_dir,
    *,
    subjects: int = 8,
    views: int = 2,
    resolution: int = 256,
    seed: int = 0,
    test_fraction: float = TEST_FRACTION,
    overwrite: bool = False,
    progress: bool = True,
    console: Console | None = None,
) -> pathlib.Path:
    """Write a whole synthetic dataset in the layout of docs/data.md#dataset-layout.

    Every argument and the folder are checked before anything is written or removed. The split
    (`split_subjects`) is recorded in meta.json "splits" and, with `progress`, reported on stderr
    as "split: N train subjects, M test subjects".

    Args:
        out_dir: the dataset folder: new, empty, or (with `overwrite`) holding a dataset to replace.
        subjects: number of subjects (>= 1).
        views: views per subject (>= 1).
        resolution: image side (square), a multiple of 128 so that every preset can use it.
        seed: the random seed (>= 0); the same seed gives the same bytes.
        test_fraction: fraction of subjects in the test split, in (0, 1); at least one test
            subject when there are two or more, none when there is one.
        overwrite: replace a hafmat dataset already in `out_dir` (other non-empty folders are
            always refused). The old dataset stays whole until the new one is complete.
        progress: show a progress bar (plain lines into a log) and the split line on stderr.
        console: where they go.

    Returns:
        out_dir as a pathlib.Path.

    Raises:
        InputError: a bad argument, a non-empty `out_dir` without `overwrite`, or a non-empty
            `out_dir` that is not a dataset. Nothing was written or removed.
    """
    check_arguments(subjects, views, resolution, seed, test_fraction)
    out_dir = pathlib.Path(out_dir)
    writer.check_output(out_dir, overwrite)
    created = not out_dir.exists()
    staging = writer.start(out_dir)
    try:
        _write_dataset(
            staging,
            subjects,
            views,
            resolution,
            seed,
            test_fraction,
            progress,
            console or Console(),
        )
        writer.finish(out_dir, staging)
    except BaseException:
        writer.abandon(out_dir, staging, created)
        raise
    return out_dir


def _write_dataset(
    root, subject_count, views, resolution, seed, test_fraction, progress, console: Console
) -> None:
    """Everything of `generate` after the checks, written under `root` (meta.json last)."""
    point = bsdf.eval_point_light()
    meta = {
        "format": DATASET_FORMAT,
        "resolution": resolution,
        "envmaps": envmaps.write_envmaps(root),
        "point_light": {
            "position": [float(v) for v in np.asarray(point.position)[0]],
            "intensity": [float(v) for v in np.asarray(point.intensity)[0]],
        },
    }
    relit_lights = relight.lights_from_meta(root, meta)
    names = [f"subject_{i:04d}" for i in range(subject_count)]
    meta["splits"] = split_subjects(names, seed, test_fraction)
    split_of = {name: split for split, members in meta["splits"].items() for name in members}
    for split in SPLITS:
        (root / split).mkdir(exist_ok=True)

    if progress:
        console.say(describe_split(meta["splits"]))
    bar = console.progress(subject_count * views, "hafmat synth", "sample", progress)
    subject_info = {}
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        pending = []
        for index, name in enumerate(names):
            subject = sample_subject(seed, index)
            built = view.build_subject(subject)
            view_info = {}
            for v in range(views):
                maps, info = view.make_view(subject, built, seed, v, resolution, relit_lights)
                view_dir = root / split_of[name] / name / f"view_{v:02d}"
                pending.append(pool.submit(writer.write_maps, view_dir, maps))
                view_info[f"view_{v:02d}"] = info
                bar.update(1)
            subject_info[name] = {
                "shape": {k: round(v, 6) for k, v in asdict(subject.shape).items()},
                "melanin": round(subject.melanin, 6),
                "pose_deg": {k: round(v, 4) for k, v in subject.pose.items()},
                "views": view_info,
            }
            while len(pending) > 4:
                pending.pop(0).result()
        for job in pending:
            job.result()
    bar.close()
    meta["generator"] = {
        "name": "hafmat synth",
        "version": VERSION,
        "seed": seed,
        "subjects": subject_count,
        "views": views,
        "test_fraction": float(test_fraction),
        "image_samples": envmaps.ENV_SAMPLES,
        "body": "MakeHuman hm08 base mesh (skin + eyeballs), macro targets, default rig, weights",
        "subject_info": subject_info,
    }
    writer.write_meta(root, meta)
