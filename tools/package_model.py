"""Package a trained run as a compact model folder (`hafmat_jax.packaged`), scored on a dataset.

    python -m tools.package_model RUN --out assets/models/hafmat_small_body \
        --data data/bench128 [--split test] [--json docs/results/shipped_model.json]

Writes MODEL/params.safetensors (float16 convolutions) and MODEL/model.json, whose record holds
the run, its step, training settings, the data's generator and the Table 1 row of the packaged
(float16) params on `--split`, beside the float32 checkpoint's and the dataset's learning-free
rows (HM, AFHR, the prior blend), so the model card can quote them. `--json` writes the same
record to a second file (committed with the docs).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax
import numpy as np

from hafmat_jax import guidance, packaged
from hafmat_jax.errors import InputError
from hafmat_jax.relight import lights_from_meta
from train import data
from train.experiments import convergence, evaluate, table1
from train.training import checkpoint

GENERATOR_KEYS = ("name", "version", "seed", "subjects", "views", "test_fraction")
"""What the record keeps of a synthetic dataset's generator entry (not its per-subject draws)."""

BASELINE_ROW = "P-Nor + training means"
"""The learning-free row of a model without material priors: P-Nor as the normal map, and each
other map the training split's mean value inside the mask."""


def _batches(dataset):
    return dataset.batches(1, seed=0, drop_last=False, prefetch=2, shard=(0, 1))


def pnor_baseline(data_dir, split) -> dict:
    """`BASELINE_ROW` scored on `split` (the means taken on the training split)."""
    names = tuple(evaluate.MATERIAL_COLUMNS.values())
    sums = {name: 0.0 for name in names if name != "normal"}
    count = 0
    with data.Dataset(data_dir, "train") as train:
        for batch in _batches(train):
            inside = np.asarray(batch["mask"][0, ..., 0]) > 0.5
            for name in sums:
                sums[name] = sums[name] + np.asarray(batch[name][0])[inside].sum(axis=0)
            count += int(inside.sum())
    means = {name: total / count for name, total in sums.items()}
    flat = np.asarray([0.5, 0.5, 1.0], np.float32)  # (0, 0, 1) stored: facing the camera

    def predict(batch):
        pnor = np.asarray(batch["pnor"])
        on_body = pnor.any(axis=-1, keepdims=True)  # stored 0 off the body
        maps = {"normal": np.where(on_body, pnor, flat)}
        for name, mean in means.items():
            maps[name] = np.broadcast_to(mean, batch[name].shape).astype(np.float32)
        return maps

    dataset = data.Dataset(data_dir, split, components=("pnor",), with_relit=True)
    lights = lights_from_meta(data_dir, dataset.meta)
    with dataset:
        summary, _ = evaluate.evaluate(predict, _batches(dataset), lights)
    return dict(summary)


def package(run, out, data_dir, split="test", progress=True) -> dict:
    """Package `run` into `out` and score both precisions on `data_dir`/`split`; the record."""
    found = checkpoint.latest_checkpoint(run)
    if found is None:
        raise InputError(f"{run}: no checkpoint found")
    params, cfg, meta = checkpoint.load_model(run)
    data_meta = data.read_meta(data_dir)
    generator = {
        key: value for key, value in data_meta.get("generator", {}).items() if key in GENERATOR_KEYS
    }
    settings = {key: meta.get(key) for key in ("preset", "ablation", "seed", "optimizer", "loss")}
    record = {
        "run": str(run),
        "checkpoint": found.name,
        "step": meta.get("step"),
        "trained": meta.get("time"),
        "settings": settings,
        "prior_blend": meta.get("prior_blend"),
        "convergence": convergence.convergence(run),
        "data": {
            "folder": str(data_dir),
            "resolution": data_meta.get("resolution"),
            "generator": generator,
            "split": split,
        },
    }
    host = jax.device_get(params)
    packaged.save_model(out, host, cfg, record)  # scored as it is read back
    started = time.perf_counter()
    half_params, half_cfg, _ = packaged.load_model(out)
    rows = {
        "packaged (float16)": table1.evaluate_model(
            half_params, half_cfg, data_dir, split, progress=progress
        ),
        "checkpoint (float32)": table1.evaluate_model(
            params, cfg, data_dir, split, progress=progress
        ),
    }
    if "pnor" in guidance.components_for(cfg):
        rows[BASELINE_ROW] = pnor_baseline(data_dir, split)
    rows.update(table1.evaluate_priors(data_dir, split, progress=progress, with_blend=True))
    record["table1"] = {name: dict(row) for name, row in rows.items()}
    record["eval_s"] = time.perf_counter() - started
    packaged.save_model(out, host, cfg, record)  # the same params file, the record with scores
    print(evaluate.format_table(rows, title=f"Table 1 ({split} split of {data_dir})"))
    return record


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=pathlib.Path, help="run folder (its latest checkpoint)")
    parser.add_argument("--out", type=pathlib.Path, required=True, help="model folder to write")
    parser.add_argument("--data", type=pathlib.Path, required=True, help="dataset to score on")
    parser.add_argument("--split", default="test")
    parser.add_argument("--json", type=pathlib.Path, default=None, help="record copy")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        record = package(args.run, args.out, args.data, args.split, not args.no_progress)
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    size = (args.out / packaged.PARAMS_FILE).stat().st_size
    print(f"wrote {args.out} ({size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
