"""Checkpoints of a run folder (docs/training.md#run-folder): what a checkpoint records, save,
find the latest, read, verify, load (also as a model: `load_model`), prune.

``RUN/checkpoints/step_NNNNNNNN/`` holds ``params.safetensors`` (the full model params, DinoV2
included, paths joined by "/"), ``opt_state.safetensors`` and ``meta.json`` (config, step, data
order position, seed, PRNG key, flags). A checkpoint is written into a temporary folder, every
file fsync'ed, then renamed into place; ``checkpoints/latest`` (a one-line text file) then names
it. A crash mid-write therefore leaves the previous checkpoint as the latest loadable one.

Integrity: meta.json's ``files`` entry records the size and SHA-256 of ``params.safetensors`` and
``opt_state.safetensors``; `verify_checkpoint` checks them (``--resume``, ``--init``, ``eval`` and
``predict`` call it) and `resume_checkpoint` falls back to the newest intact checkpoint when the
latest is damaged. A write that fails (a full disk above all) raises `CheckpointWriteError` after
removing the temporary folder, so the previous checkpoint stays ``latest`` and loadable.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import os
import pathlib
import shutil
import time
from typing import TYPE_CHECKING, Any

from hafmat_jax.errors import InputError
from train.console import Console

if TYPE_CHECKING:
    from train.training.session import Session

# hafmat_jax.weights (and so jax) is imported where it is used, so `import train` stays fast.

CHECKPOINT_FORMAT = "hafmat-checkpoint/1"
CHECKPOINTS = "checkpoints"
"""The folder of a run that holds its checkpoints."""
LATEST = "latest"
"""The file in CHECKPOINTS naming the newest complete checkpoint."""
PARAMS_FILE = "params.safetensors"
OPT_STATE_FILE = "opt_state.safetensors"
META_FILE = "meta.json"
CHECKPOINT_FILES = (PARAMS_FILE, OPT_STATE_FILE, META_FILE)
HASHED_FILES = (PARAMS_FILE, OPT_STATE_FILE)
"""The files whose size and SHA-256 meta.json records (under "files")."""
_HASH_CHUNK = 1 << 22


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (e.g. the disk is full); the previous one is intact."""


class DamagedCheckpointError(InputError):
    """A checkpoint file is missing, truncated or altered: its size or SHA-256 is not meta.json's.

    Attributes:
        file: the damaged file.
    """

    def __init__(self, message: str, file: pathlib.Path):
        super().__init__(message)
        self.file = file


def file_digest(path) -> dict[str, Any]:
    """{"size": bytes, "sha256": hex digest} of a file, read in chunks."""
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as file:
        while chunk := file.read(_HASH_CHUNK):
            digest.update(chunk)
            size += len(chunk)
    return {"size": size, "sha256": digest.hexdigest()}


def checkpoint_name(step: int) -> str:
    """The folder name of the checkpoint after `step` steps: step_NNNNNNNN."""
    return f"step_{step:08d}"


def to_host(leaf) -> Any:
    """A replicated global array (or PRNG key) as a host numpy array, on any process."""
    import jax
    import numpy as np

    if isinstance(leaf, jax.Array) and jax.numpy.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
        leaf = leaf.addressable_data(0)
    return np.asarray(leaf)


def save_checkpoint(run_dir, model_params, opt_state, meta: dict) -> pathlib.Path:
    """Write RUN/checkpoints/step_NNNNNNNN atomically and point RUN/checkpoints/latest at it.

    Files go to a temporary folder first (each fsync'ed), the folder is renamed into place and only
    then does `latest` change, so an interrupted save leaves the previous checkpoint current.

    Args:
        run_dir: the run folder.
        model_params: the model's full params (host or replicated arrays).
        opt_state: the optimiser state.
        meta: JSON-serialisable; must hold "step" (and "format": CHECKPOINT_FORMAT to be readable
            by `read_meta`).

    Returns:
        The checkpoint folder.
    """
    import jax

    from hafmat_jax import weights

    root = pathlib.Path(run_dir) / CHECKPOINTS
    name = checkpoint_name(int(meta["step"]))
    final = root / name
    temporary = root / f".tmp-{name}-{os.getpid()}"
    writing = temporary
    try:
        root.mkdir(parents=True, exist_ok=True)
        if temporary.exists():
            shutil.rmtree(temporary)
        temporary.mkdir()
        writing = temporary / PARAMS_FILE
        weights.save_params(
            writing, jax.tree_util.tree_map(to_host, model_params), config=meta.get("config")
        )
        writing = temporary / OPT_STATE_FILE
        weights.save_params(writing, jax.tree_util.tree_map(to_host, opt_state))
        files = {file: file_digest(temporary / file) for file in HASHED_FILES}
        writing = temporary / META_FILE
        text = json.dumps({**meta, "files": files}, indent=1, sort_keys=True) + "\n"
        weights.atomic_write(writing, text)
        weights.fsync_dir(temporary)
        writing = final
        if final.exists():  # the same step saved again (e.g. Ctrl-C right after a periodic save)
            shutil.rmtree(final)
        os.rename(temporary, final)
        weights.fsync_dir(root)
        writing = root / LATEST
        weights.atomic_write(writing, name + "\n")
    except BaseException as error:
        # Nothing half-written stays visible; `latest` still names the previous checkpoint.
        shutil.rmtree(temporary, ignore_errors=True)
        if isinstance(error, OSError) and not isinstance(error, CheckpointWriteError):
            what = "disk full" if error.errno == errno.ENOSPC else (error.strerror or str(error))
            previous = _named_by_latest(root)
            kept = f"; {previous} is still the latest checkpoint" if previous else ""
            shown = final / writing.name if writing.parent == temporary else writing
            failure = CheckpointWriteError(f"{what} while writing {shown}{kept}")
            failure.errno = error.errno
            raise failure from error
        raise
    return final


def _named_by_latest(root: pathlib.Path) -> pathlib.Path | None:
    try:
        return root / (root / LATEST).read_text().strip()
    except OSError:
        return None


def latest_checkpoint(run_dir) -> pathlib.Path | None:
    """The newest complete checkpoint of a run (what `latest` names), or None if there is none.

    Args:
        run_dir: the run folder, or a checkpoint folder itself.

    Raises:
        InputError: `latest` names a folder that is missing or incomplete.
    """
    path = pathlib.Path(run_dir)
    if (path / META_FILE).is_file():
        return path
    root = path / CHECKPOINTS
    pointer = root / LATEST
    if not pointer.is_file():
        return None
    folder = root / pointer.read_text().strip()
    for file in CHECKPOINT_FILES:
        if not (folder / file).is_file():
            raise InputError(f"{pointer} names {folder.name}, which lacks {file}")
    return folder


def read_meta(checkpoint) -> dict:
    """meta.json of a checkpoint folder.

    Raises:
        InputError: it is missing, not JSON, or not a CHECKPOINT_FORMAT checkpoint.
    """
    path = pathlib.Path(checkpoint) / META_FILE
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: unreadable checkpoint metadata ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    return meta


def verify_checkpoint(checkpoint, files: tuple[str, ...] = HASHED_FILES) -> bool:
    """Check a checkpoint's files against the sizes and SHA-256 digests its meta.json records.

    Args:
        checkpoint: a checkpoint folder.
        files: which of HASHED_FILES to check (e.g. only PARAMS_FILE when the optimiser state is
            not needed).

    Returns:
        True when every file matched, False for a checkpoint written before digests were recorded
        (it is loaded unchecked).

    Raises:
        DamagedCheckpointError: meta.json is missing or unreadable, or a file is missing or its
            size or digest differs (the message names the file).
    """
    checkpoint = pathlib.Path(checkpoint)
    try:
        meta = read_meta(checkpoint)
    except InputError as e:
        raise DamagedCheckpointError(str(e), checkpoint / META_FILE) from None
    recorded = meta.get("files")
    if recorded is None:
        return False
    for file in files:
        path = checkpoint / file
        entry = recorded.get(file) if isinstance(recorded, dict) else None
        if not isinstance(entry, dict):
            raise DamagedCheckpointError(f"{checkpoint / META_FILE}: no digest of {file}", path)
        if not path.is_file():
            raise DamagedCheckpointError(f"{path}: missing", path)
        size = path.stat().st_size
        if size != entry.get("size"):
            raise DamagedCheckpointError(
                f"{path}: {size} bytes, meta.json records {entry.get('size')} (truncated or "
                "altered)",
                path,
            )
        if file_digest(path)["sha256"] != entry.get("sha256"):
            raise DamagedCheckpointError(f"{path}: SHA-256 differs from meta.json's", path)
    return True


def verify_params_file(path) -> bool:
    """Verify a params file given on its own (``--init``) when it sits in a checkpoint folder.

    Returns:
        True when it was checked against its checkpoint's meta.json, False when there is no such
        record (a params file outside a checkpoint, or an old checkpoint).

    Raises:
        DamagedCheckpointError: its size or digest differs from the record.
    """
    path = pathlib.Path(path)
    if path.name != PARAMS_FILE or not (path.parent / META_FILE).is_file():
        return False
    return verify_checkpoint(path.parent, files=(PARAMS_FILE,))


def checkpoints_newest_first(run_dir) -> list[pathlib.Path]:
    """The run's checkpoint folders, newest (highest step) first; temporary folders excluded."""
    root = pathlib.Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    return sorted((p for p in root.glob("step_*") if p.is_dir()), reverse=True)


def resume_checkpoint(run_dir, console: Console | None = None) -> pathlib.Path | None:
    """The newest intact checkpoint of a run, for ``--resume``.

    The checkpoint `latest` names is tried first, then the others newest first; each damaged one
    is reported (one `warning:` line naming the file) and skipped.

    Args:
        run_dir: the run folder.
        console: where the damaged checkpoints are reported.

    Returns:
        The checkpoint folder, or None when the run has no checkpoints at all.

    Raises:
        DamagedCheckpointError: there are checkpoints, but none is intact.
    """
    console = console or Console()
    root = pathlib.Path(run_dir) / CHECKPOINTS
    candidates = checkpoints_newest_first(run_dir)
    named = _named_by_latest(root)
    if named is not None:
        candidates = [named] + [c for c in candidates if c.name != named.name]
    if not candidates:
        return None
    damaged = []
    for folder in candidates:
        try:
            verify_checkpoint(folder)
        except DamagedCheckpointError as e:
            damaged.append(e)
            console.warn(f"skipping damaged checkpoint {folder.name}: {e}")
            continue
        return folder
    raise DamagedCheckpointError(
        f"--resume: no intact checkpoint in {root} ({len(damaged)} damaged; first: {damaged[0]})",
        damaged[0].file,
    )


def set_latest(run_dir, folder) -> None:
    """Point RUN/checkpoints/latest at `folder` (e.g. the intact one a resume fell back to)."""
    from hafmat_jax import weights

    pointer = pathlib.Path(run_dir) / CHECKPOINTS / LATEST
    weights.atomic_write(pointer, pathlib.Path(folder).name + "\n")


def repair_latest(run_dir, folder) -> None:
    """Point RUN/checkpoints/latest at `folder` unless it does already (a resume that fell back
    past a damaged checkpoint makes the intact one the latest again)."""
    latest = pathlib.Path(run_dir) / CHECKPOINTS / LATEST
    if not latest.is_file() or latest.read_text().strip() != pathlib.Path(folder).name:
        set_latest(run_dir, folder)


def load_checkpoint(checkpoint, params_like, opt_state_like=None) -> tuple[Any, Any, dict]:
    """A checkpoint's model params, optimiser state and metadata.

    Args:
        checkpoint: a checkpoint folder (e.g. from `latest_checkpoint`).
        params_like: the params pytree (or its `jax.eval_shape`) the file must match.
        opt_state_like: the optimiser state's pytree, or None to skip loading it.

    Returns:
        (params, opt_state or None, meta).

    Raises:
        InputError: a file is missing, unreadable or does not match the templates.
        DamagedCheckpointError: a file's size or SHA-256 differs from meta.json's record.
    """
    from hafmat_jax import weights

    checkpoint = pathlib.Path(checkpoint)
    meta = read_meta(checkpoint)
    verify_checkpoint(checkpoint, (PARAMS_FILE,) if opt_state_like is None else HASHED_FILES)
    params = weights.load_params(checkpoint / PARAMS_FILE, like=params_like)
    opt_state = None
    if opt_state_like is not None:
        opt_state = weights.load_params(checkpoint / OPT_STATE_FILE, like=opt_state_like)
    return params, opt_state, meta


def prune_checkpoints(run_dir, keep: int) -> None:
    """Delete all but the newest `keep` checkpoints (never the one `latest` names), and debris."""
    root = pathlib.Path(run_dir) / CHECKPOINTS
    current = latest_checkpoint(run_dir)
    folders = sorted(p for p in root.glob("step_*") if p.is_dir())
    for folder in folders[:-keep]:
        if current is None or folder.resolve() != current.resolve():
            shutil.rmtree(folder, ignore_errors=True)
    for stale in root.glob(".tmp-step_*"):  # left by an interrupted save
        shutil.rmtree(stale, ignore_errors=True)


def load_model(path) -> tuple[dict, Any, dict]:
    """Params, ModelConfig and metadata of a run folder's latest checkpoint, a checkpoint folder or
    a packaged model folder (`hafmat_jax.packaged`; its metadata is model.json's record).

    Raises:
      InputError: no checkpoint or model there, or its files do not match its config.
    """
    import jax

    from hafmat_jax import config as config_lib
    from hafmat_jax import model, packaged

    if packaged.is_model_folder(path):
        return packaged.load_model(path)
    found = latest_checkpoint(path)
    if found is None:
        raise InputError(
            f"--checkpoint {path}: no checkpoint found (expected RUN/checkpoints/ or a packaged "
            f"model's {packaged.MODEL_FILE})"
        )
    cfg = config_lib.from_dict(read_meta(found)["config"])
    template = jax.eval_shape(lambda key: model.init_params(key, cfg), jax.random.key(0))
    params, _, meta = load_checkpoint(found, template)
    return params, cfg, meta


# --- what a checkpoint records (meta.json) --------------------------------------------------------


def checkpoint_meta(session: Session, step: int) -> dict:
    """The meta.json of the checkpoint after `step` steps (docs/training.md#run-folder)."""
    import jax

    config = session.config
    rng = session.state.rng
    optional_path = lambda path: None if path is None else str(path)  # noqa: E731
    return {
        "format": CHECKPOINT_FORMAT,
        "step": step,
        "seed": config.seed,
        "preset": config.preset,
        "ablation": config.ablation,
        "config": config_record(session.model_config),
        "loss": dataclasses.asdict(session.step_config.loss),
        "optimizer": {
            "name": "adamw",
            "learning_rate": session.step_config.learning_rate,
            "weight_decay": session.step_config.weight_decay,
            **schedule_record(session.step_config),
            "total_steps": session.total_steps,
        },
        "prior_blend": prior_blend_record(session.state.frozen, session.model_config),
        "data": {
            "epoch": step // session.steps_per_epoch,
            "position": step % session.steps_per_epoch,
            "steps_per_epoch": session.steps_per_epoch,
            "global_batch": session.global_batch,
            "samples_seen": step * session.global_batch,
        },
        "rng": [int(v) for v in to_host(rng).reshape(-1)],
        "rng_impl": str(jax.random.key_impl(rng)),
        "dino": optional_path(config.dino),
        "init": optional_path(config.init),
        "vgg": optional_path(config.vgg),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def config_record(cfg) -> dict:
    """A ModelConfig as meta.json holds it (plain JSON values)."""
    from hafmat_jax import config as config_lib

    return json.loads(json.dumps(config_lib.to_dict(cfg)))


def schedule_record(step_config) -> dict:
    """The schedule's name and warm-up (what a resumed run must share)."""
    return {"schedule": step_config.schedule, "warmup": step_config.warmup}


def schedule_record_of_meta(meta: dict) -> dict:
    """`schedule_record` of a checkpoint (runs from before schedules: constant, no warm-up)."""
    optimizer = meta.get("optimizer", {})
    return {"schedule": optimizer.get("schedule", "constant"), "warmup": optimizer.get("warmup", 0)}


def prior_blend_record(params: dict, cfg) -> dict | None:
    """meta.json's record of the blend: {map: {component: weight, ..., "scale": s}}, or None."""
    from hafmat_jax import prior_head

    blend = params.get(prior_head.BLEND_KEY)
    if not blend:
        return None
    sources = prior_head.blend_sources(cfg)
    record = {}
    for name, values in blend["weights"].items():
        weights = to_host(values)
        record[name] = {c: round(float(w), 6) for c, w in zip(sources[name], weights, strict=True)}
        record[name]["scale"] = round(float(to_host(blend["scale"][name])), 6)
    return record
