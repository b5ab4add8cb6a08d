"""Packaged models: a trained network in one small folder, for inference only.

A run folder keeps everything training needs (optimiser state, every checkpoint, the data order).
A packaged model keeps what `hafmat predict` and `hafmat eval` need, compactly:

    MODEL/params.safetensors   the params, float16 for every tensor of at least
                               `HALF_MIN_SIZE` values (the convolutions), float32 for the rest
                               (norms, biases, the frozen prior blend); the config as metadata
    MODEL/model.json           format, config, the params file's size and SHA-256, and `record`:
                               where it came from (run, step, data, command) and its scores

`hafmat_jax.packaged.load_model` restores float32 params; `train.training.checkpoint.load_model`
(what `--checkpoint` goes through) accepts a model folder as well as a run or checkpoint folder.
`DEFAULT_MODEL` is the model the repository ships (its card: `assets/models/README.md`), used by
`hafmat predict` when no `--checkpoint` is given; `tools/package_model.py` makes one from a run.
"""

from __future__ import annotations

import hashlib
import json
import pathlib

import jax
import numpy as np

from hafmat_jax import config as config_lib
from hafmat_jax import model, weights
from hafmat_jax.errors import InputError

MODEL_FORMAT = "hafmat-model/1"
MODEL_FILE = "model.json"
PARAMS_FILE = "params.safetensors"
HALF_MIN_SIZE = 1024
"""Tensors with at least this many values are stored as float16 (the rest stay float32)."""

MODEL_DIR = pathlib.Path(__file__).resolve().parents[1] / "assets" / "models"
DEFAULT_MODEL = MODEL_DIR / "hafmat_small_body"
"""The shipped model: small preset, image + P-Nor + DensePose (w/o material priors), residual
head; the guidance a photo gets by itself (`hafmat_jax.photo_guidance`) is all it needs."""


def is_model_folder(path) -> bool:
    """Whether `path` is a packaged model folder (holds `MODEL_FILE`)."""
    return (pathlib.Path(path) / MODEL_FILE).is_file()


def _digest(path: pathlib.Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def compact(params):
    """The params as stored: float16 for float tensors of at least `HALF_MIN_SIZE` values."""

    def leaf(array):
        array = np.asarray(array)
        if np.issubdtype(array.dtype, np.floating) and array.size >= HALF_MIN_SIZE:
            return array.astype(np.float16)
        return array

    return jax.tree_util.tree_map(leaf, params)


def save_model(folder, params, cfg: config_lib.ModelConfig, record: dict) -> pathlib.Path:
    """Write a packaged model (`compact` params + model.json) into `folder` (made if needed).

    Args:
        folder: the model folder.
        params: the network's full params (host arrays).
        cfg: its ModelConfig.
        record: JSON-serialisable: provenance and scores, kept under "record" in model.json.

    Returns:
        The folder.
    """
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    config = config_lib.to_dict(cfg)
    weights.save_params(folder / PARAMS_FILE, compact(params), config=config)
    text = json.dumps(
        {
            "format": MODEL_FORMAT,
            "config": config,
            "params": {
                "bytes": (folder / PARAMS_FILE).stat().st_size,
                "sha256": _digest(folder / PARAMS_FILE),
                "float16_min_size": HALF_MIN_SIZE,
            },
            "record": record,
        },
        indent=1,
        sort_keys=True,
    )
    weights.atomic_write(folder / MODEL_FILE, text + "\n")
    return folder


def read_record(folder) -> dict:
    """model.json of a packaged model, checked.

    Raises:
        InputError: not a model folder, unreadable JSON, or another format.
    """
    path = pathlib.Path(folder) / MODEL_FILE
    if not path.is_file():
        raise InputError(f"{folder}: not a packaged model (no {MODEL_FILE})")
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: not readable JSON ({error})") from None
    if not isinstance(data, dict) or data.get("format") != MODEL_FORMAT:
        raise InputError(f"{path}: not a {MODEL_FORMAT} file")
    return data


def load_model(folder) -> tuple[dict, config_lib.ModelConfig, dict]:
    """A packaged model's float32 params, config and record (model.json's "record").

    Raises:
        InputError: as `read_record`; the params file is missing, does not match its recorded
            size and SHA-256 (damaged or replaced), or does not match the config.
    """
    folder = pathlib.Path(folder)
    data = read_record(folder)
    path = folder / PARAMS_FILE
    if not path.is_file():
        raise InputError(f"{path}: missing (the packaged model is incomplete)")
    expected = data.get("params", {})
    if path.stat().st_size != expected.get("bytes") or _digest(path) != expected.get("sha256"):
        raise InputError(f"{path}: size or SHA-256 differs from {MODEL_FILE} (damaged file?)")
    cfg = config_lib.from_dict(data["config"])
    template = jax.eval_shape(lambda key: model.init_params(key, cfg), jax.random.key(0))
    return weights.load_params(path, like=template), cfg, data.get("record", {})
