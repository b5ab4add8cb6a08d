"""The training loop behind `train.run`: set up or resume a run, then step, log and checkpoint.

``run(TrainConfig) -> RunResult`` is the one entry point: `hafmat train`, `hafmat ablate`,
`hafmat demo` and the tests all call it. It is `init_or_resume(config)` (data, model, mesh, the
jitted step and the state, fresh or from the run folder's latest checkpoint) followed by
`train_steps(session)`.

A run folder RUN holds ``metrics.jsonl`` (one JSON object per logged step, and one per held-out
evaluation) and ``checkpoints/`` (see `train.checkpoint`). With ``resume=True`` the params,
optimiser state, PRNG key and the position in the data order are restored, so the resumed run is
bit-identical to one that never stopped. A NaN/inf loss stops the run (exit code 1) with a message
naming the step, leaving the last good checkpoint in place; SIGINT (Ctrl-C) or SIGTERM (cluster
preemption) finishes the step in flight, saves and stops (exit code 130 or 143), naming the
command that continues the run; before the first step has finished (start-up, XLA compiling the
step) there is nothing to save and it ends the process at once (`hafmat_jax.interrupts`); a file
that fails to decode stops the run after saving the last finished step (exit code 2); a checkpoint
that cannot be written (a full disk) stops it with exit code 3, the previous checkpoint intact.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import math
import pathlib
import shlex
import signal
import sys
import time
from typing import Any, NamedTuple

from hafmat_jax import interrupts
from hafmat_jax.errors import InputError
from train import checkpoint as ckpt
from train.config import PAPER_EPOCHS, TrainConfig, flag

METRICS_FILE = "metrics.jsonl"

#: When set (inside `notes_once`), the notes and summary lines already printed: each is shown once.
_shown: set[str] | None = None


@contextlib.contextmanager
def notes_once():
    """Within this block, every note, warning and summary line of `run` is printed only once
    (`hafmat ablate` trains many configs on the same data: the shared lines appear once)."""
    global _shown
    previous, _shown = _shown, set()
    try:
        yield
    finally:
        _shown = previous


def say(line: str) -> None:
    """Print one line for the user on stderr, once per `notes_once` block."""
    if _shown is not None:
        if line in _shown:
            return
        _shown.add(line)
    print(line, file=sys.stderr, flush=True)


DINO_RANDOM = (
    "DinoV2 runs with random weights (no --dino): its bottleneck features are a frozen random "
    "network's, not DinoV2's (convert real ones with hafmat convert-dinov2)"
)
"""The warning whenever a DinoV2 branch runs without pretrained weights (train, ablate, predict)."""


class Progress:
    """Progress of a loop: a tqdm bar on a terminal, else a plain line every `every` units.

    A log file (stderr not a terminal) thus gets whole lines, never `\\r` frames. Disabled
    (`--no-progress`), it prints nothing; the commands print their own final line.

    Args:
        total: units expected.
        desc: what is counted (printed first on each line).
        unit: the unit's name ("step", "sample").
        enabled: report at all.
        every: units between plain lines (default: a 20th of `total`).
        initial: units already done (a resumed run).
    """

    def __init__(self, total: int, desc: str, unit: str, enabled: bool = True, every=None,
                 initial: int = 0):  # fmt: skip
        self.total, self.desc, self.unit, self.enabled = total, desc, unit, enabled
        self.every = max(1, every or -(-total // 20))
        self.done, self.postfix, self._printed = initial, "", initial
        self._bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit,
                             dynamic_ncols=True)  # fmt: skip

    def update(self, count: int = 1, **postfix) -> None:
        """Count `count` more units; `postfix` values are shown beside the count."""
        self.done += count
        if postfix:
            self.postfix = "  ".join(f"{k} {v}" for k, v in postfix.items())
        if self._bar is not None:
            self._bar.update(count)
            if postfix:
                self._bar.set_postfix(postfix)
        elif self.enabled and (self.done - self._printed >= self.every or self.done >= self.total):
            self._line()

    def advance(self, item, count: int = 1):
        """`update(count)`, returning `item` (to count inside a generator expression)."""
        self.update(count)
        return item

    def _line(self) -> None:
        self._printed = self.done
        tail = f"  {self.postfix}" if self.postfix else ""
        print(f"{self.desc}: {self.done}/{self.total} {self.unit}s{tail}", file=sys.stderr,
              flush=True)  # fmt: skip

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.enabled and self._printed != self.done:
            self._line()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


EXIT_DONE = 0
EXIT_NONFINITE_LOSS = 1
EXIT_BAD_DATA = 2
EXIT_WRITE_FAILED = 3
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
_EXIT_FOR_SIGNAL = {signal.SIGINT: EXIT_INTERRUPTED, signal.SIGTERM: EXIT_TERMINATED}


class RunResult(NamedTuple):
    """What `run` did.

    Attributes:
        run_dir: the run folder.
        step: the step the run stopped at.
        checkpoint: the latest checkpoint folder (None only if none was ever written).
        metrics: the last logged training metrics ({"loss", "material", ...}; empty if no step
            ran).
        evaluation: the last held-out PSNR ({"psnr_normal", ..., "psnr_material"}; empty if none).
        exit_code: 0 finished (or nothing to do), 1 stopped at a non-finite loss, 2 stopped at a
            file that failed to decode (after saving), 3 a checkpoint could not be written (disk
            full), 130 stopped by SIGINT (Ctrl-C) and 143 by SIGTERM after saving.
    """

    run_dir: pathlib.Path
    step: int
    checkpoint: pathlib.Path | None
    metrics: dict[str, float]
    evaluation: dict[str, float]
    exit_code: int


@dataclasses.dataclass
class Session:
    """A run ready to step (what `init_or_resume` builds).

    Attributes:
        config: the TrainConfig.
        model_config: the ModelConfig (preset, ablation, remat, DinoV2; the data's resolution).
        step_config: the StepConfig of the jitted step.
        train_set, test_set: the Datasets (test_set None when not evaluating).
        mesh: the ('data',) device mesh.
        local_batch, global_batch: samples per step on this process / on all of them.
        shard: (process index, process count) for the data order.
        steps_per_epoch, total_steps: the run's length.
        train_step: the jitted step (train.step.make_train_step).
        state: the current TrainState (replicated over the mesh).
        is_main: True on process 0 (the one that writes).
    """

    config: TrainConfig
    model_config: Any
    step_config: Any
    train_set: Any
    test_set: Any
    mesh: Any
    local_batch: int
    global_batch: int
    shard: tuple[int, int]
    steps_per_epoch: int
    total_steps: int
    train_step: Any
    state: Any
    is_main: bool

    @property
    def run_dir(self) -> pathlib.Path:
        return self.config.out


def run(config: TrainConfig) -> RunResult:
    """Train as `config` says: set up (or resume), step, log, checkpoint.

    Args:
        config: the TrainConfig.

    Returns:
        The RunResult (its exit_code says whether the run finished).

    Raises:
        InputError: bad data, files or flags (before anything is written).
    """
    from train import devices

    # A signal during set-up (data, model, state) ends the process at once, saying so.
    with interrupts.noting(lambda: _nothing_saved("during set-up", config.out)):
        devices.start_jax(
            config.devices, config.coordinator, config.num_processes, config.process_id
        )
        session = init_or_resume(config)
    return train_steps(session)


def model_config_for(config: TrainConfig):
    """The ModelConfig of a run: preset, ablation, remat; DinoV2 when weights are given."""
    from hafmat_jax import config as config_lib

    # The small preset has no DinoV2 unless weights are given (docs/model.md#the-network).
    cfg = config_lib.preset(config.preset, with_dino=True if config.dino else None)
    if config.ablation:
        cfg = config_lib.ablation(cfg, config.ablation)
    if config.remat:
        cfg = dataclasses.replace(cfg, remat=True)
    if config.prior_head != cfg.prior_head:
        cfg = dataclasses.replace(cfg, prior_head=config.prior_head)
    return cfg


def init_or_resume(config: TrainConfig) -> Session:
    """Everything a run needs before its first step: data, model, mesh, step and state.

    The state is fresh (from `config.seed`, `config.init`, `config.dino`) or, with
    `config.resume` and a checkpoint in `config.out`, the latest checkpoint's.

    Raises:
        InputError: a missing weights file, unusable data, too few samples for one batch, an
            existing run without `resume`, or a checkpoint made with other settings.
    """
    import jax

    from hafmat_jax import config as config_lib
    from hafmat_jax import model
    from train import data, devices, losses, step, vgg

    for name in ("dino", "vgg", "init"):
        path = getattr(config, name)
        if path is not None and not path.is_file():
            raise InputError(f"{flag(name)} {path}: no such file")
    is_main = jax.process_index() == 0
    notes = []
    cfg = model_config_for(config)
    components = model.guidance_inputs(cfg)
    train_set = data.Dataset(config.data, "train", components=components)
    resolution = train_set.resolution
    if resolution % config_lib.RESOLUTION_MULTIPLE:
        raise InputError(
            f"{config.data}: resolution {resolution} is not a multiple of "
            f"{config_lib.RESOLUTION_MULTIPLE}"
        )
    if resolution != cfg.resolution:
        notes.append(
            f"training at the data's resolution {resolution}x{resolution} (the {config.preset} "
            f"preset is meant for {cfg.resolution}x{cfg.resolution})"
        )
        # Recorded in the checkpoint: what was trained, and the default size `predict` uses.
        cfg = dataclasses.replace(cfg, resolution=resolution)
    test_set = None
    if config.eval_every and "test" in train_set.meta["splits"]:
        test_set = data.Dataset(config.data, "test", components=components)
    vgg_params = vgg.load_file(config.vgg) if config.vgg else None
    if vgg_params is None:
        notes.append("no --vgg weights: the VGG term of L_relit (eq. 11) is off")
    dino_random = cfg.use_dino and config.dino is None and config.init is None

    mesh = step.make_mesh(devices.select_devices(config.devices))
    local_devices = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
    local_batch = config.batch_per_device * local_devices
    global_batch = config.batch_per_device * mesh.devices.size
    shard = (jax.process_index(), jax.process_count())
    steps_per_epoch = train_set.epoch_batches(local_batch, shard=shard)
    if steps_per_epoch == 0:
        raise InputError(
            f"{config.data}: {len(train_set)} training samples, fewer than one global batch of "
            f"{global_batch}"
        )
    if config.steps is not None:
        total_steps = config.steps
    else:
        total_steps = (config.epochs or PAPER_EPOCHS) * steps_per_epoch
    if config.warmup >= total_steps:
        raise InputError(f"--warmup: {config.warmup} is not below the run's {total_steps} steps")
    step_config = step.StepConfig(
        model=cfg,
        loss=losses.LossConfig(
            num_lights=config.relit_lights,
            vgg_lights=config.vgg_lights,
            vgg_weight=config.vgg_weight,
        ),
        learning_rate=config.lr,
        weight_decay=config.weight_decay,
        schedule=config.schedule,
        warmup=config.warmup,
        # Only the cosine schedule depends on the length (a constant run keeps one compiled step).
        total_steps=total_steps if config.schedule == "cosine" else 0,
    )

    session = Session(
        config=config,
        model_config=cfg,
        step_config=step_config,
        train_set=train_set,
        test_set=test_set,
        mesh=mesh,
        local_batch=local_batch,
        global_batch=global_batch,
        shard=shard,
        steps_per_epoch=steps_per_epoch,
        total_steps=total_steps,
        train_step=step.make_train_step(step_config, mesh),
        state=None,
        is_main=is_main,
    )
    session.state = _initial_state(session, vgg_params)
    if is_main:  # only now: nothing is said about a run that fails to set up
        for line in summary_lines(session, vgg_params is not None, dino_random):
            say(line)
        for note in notes:
            say(f"note: {note}")
        if dino_random:
            say(f"warning: {DINO_RANDOM}")
    return session


def summary_lines(session: Session, vgg_on: bool, dino_random: bool) -> list[str]:
    """The start-of-run summary (issue 17): data, model, devices and batch, length, what is off."""
    import jax
    import numpy as np

    config, cfg = session.config, session.model_config
    splits = session.train_set.meta.get("splits", {})
    counts = [f"train {len(session.train_set)} samples ({len(splits.get('train', ()))} subjects)"]
    if session.test_set is not None:
        counts.append(f"test {len(session.test_set)} samples")
    else:  # not evaluating: the held-out split is not opened, only its subjects are counted
        counts += [f"{n} {len(v)} subjects" for n, v in splits.items() if n != "train"]
    resolution = session.train_set.resolution
    trainable = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(
        session.state.params))  # fmt: skip
    ablation = config.ablation or "none (full model)"
    dino = (
        "off" if not cfg.use_dino else ("random, frozen" if dino_random else "pretrained, frozen")
    )
    kind = session.mesh.devices.flat[0].device_kind
    off = [] if vgg_on else ["VGG term (no --vgg)"]
    if dino_random:
        off.append("pretrained DinoV2 (random weights, no --dino)")
    epochs = session.total_steps / session.steps_per_epoch
    return [
        f"data: {config.data} ({', '.join(counts)}; {resolution}x{resolution})",
        f"model: preset {config.preset}, ablation {ablation}; {trainable:,} trainable parameters; "
        f"DinoV2 {dino}",
        f"devices: {session.mesh.devices.size} x {kind}, {config.batch_per_device} per device: "
        f"global batch {session.global_batch}",
        f"length: {session.total_steps} steps = {epochs:.3g} epochs of "
        f"{session.steps_per_epoch} steps",
        "off: " + (", ".join(off) if off else "nothing"),
    ]


def _initial_state(session: Session, vgg_params):
    import jax

    from hafmat_jax import model, prior_head, weights
    from train import step

    config = session.config
    if not config.resume:
        if (
            ckpt.checkpoints_newest_first(config.out)
            or (config.out / ckpt.CHECKPOINTS / ckpt.LATEST).exists()
        ):
            raise InputError(
                f"{config.out} already holds checkpoints; pass --resume or choose a new --out"
            )
        checkpoint = None
    else:
        warn = (
            (lambda line: print(f"warning: {line}", file=sys.stderr))
            if session.is_main
            else (lambda line: None)
        )
        checkpoint = ckpt.resume_checkpoint(config.out, warn=warn)
        if checkpoint is not None and session.is_main:
            latest = config.out / ckpt.CHECKPOINTS / ckpt.LATEST
            if not latest.is_file() or latest.read_text().strip() != checkpoint.name:
                ckpt.set_latest(config.out, checkpoint)  # fell back past a damaged one
    template = jax.eval_shape(
        lambda key: model.init_params(key, session.model_config), jax.random.key(0)
    )
    if config.resume and checkpoint is not None:
        meta = ckpt.read_meta(checkpoint)
        _check_resumable(session, meta, checkpoint)
        params = weights.load_params(checkpoint / ckpt.PARAMS_FILE, like=template)
        state = step.init_state(params, session.step_config, jax.random.key(0), vgg_params)
        opt_state = weights.load_params(checkpoint / ckpt.OPT_STATE_FILE, like=state.opt_state)
        rng = jax.random.wrap_key_data(
            jax.numpy.asarray(meta["rng"], jax.numpy.uint32), impl=meta["rng_impl"]
        )
        state = state._replace(
            step=jax.numpy.asarray(meta["step"], jax.numpy.int32), opt_state=opt_state, rng=rng
        )
        if session.is_main:
            print(f"resuming from {checkpoint} (step {meta['step']})", file=sys.stderr)
    else:
        init_key, rng = jax.random.split(jax.random.key(config.seed))
        if config.init:
            try:
                ckpt.verify_params_file(config.init)
            except ckpt.DamagedCheckpointError as e:
                raise InputError(f"--init {config.init}: {e}") from None
            params = weights.load_params(config.init, like=template)
        else:
            params = model.init_params(init_key, session.model_config)
        if config.dino:
            params = {**params, "dino": _load_dino(config.dino, session.model_config, template)}
        if prior_head.BLEND_KEY in params and not config.init:
            params = {**params, prior_head.BLEND_KEY: _fitted_blend(session)}
        state = step.init_state(params, session.step_config, rng, vgg_params)
    return step.replicate(state, session.mesh)


def _fitted_blend(session: Session) -> dict:
    """The residual head's prior blend, fitted on the training split (said on stderr)."""
    import jax.numpy as jnp

    from train import blend

    fitted = blend.fit_for_config(session.config.data, session.model_config)
    if session.is_main:
        say(
            "residual prior head (not the paper's): blend of the priors fitted on the train "
            f"split: {blend.describe(fitted, session.model_config)}"
        )
    return {
        "weights": {k: jnp.asarray(w, jnp.float32) for k, w in fitted["weights"].items()},
        "scale": {k: jnp.asarray(v, jnp.float32) for k, v in fitted["scale"].items()},
    }


def prior_blend_record(params: dict, cfg) -> dict | None:
    """meta.json's record of the blend: {map: {component: weight, ..., "scale": s}}, or None."""
    from hafmat_jax import prior_head

    blend = params.get(prior_head.BLEND_KEY)
    if not blend:
        return None
    sources = prior_head.blend_sources(cfg)
    record = {}
    for name, values in blend["weights"].items():
        weights = ckpt.to_host(values)
        record[name] = {c: round(float(w), 6) for c, w in zip(sources[name], weights, strict=True)}
        record[name]["scale"] = round(float(ckpt.to_host(blend["scale"][name])), 6)
    return record


def _config_dict(cfg) -> dict:
    from hafmat_jax import config as config_lib

    return json.loads(json.dumps(config_lib.to_dict(cfg)))


def _check_resumable(session: Session, meta: dict, checkpoint: pathlib.Path) -> None:
    mine = {
        "config": _config_dict(session.model_config),
        "global_batch": session.global_batch,
        "seed": session.config.seed,
        "loss": dataclasses.asdict(session.step_config.loss),
        "schedule": _schedule_record(session.step_config),
    }
    theirs = {
        "config": meta.get("config"),
        "global_batch": meta.get("data", {}).get("global_batch"),
        "seed": meta.get("seed"),
        "loss": meta.get("loss"),
        "schedule": _schedule_record_of_meta(meta),
    }
    if isinstance(theirs["config"], dict):
        # Checkpoints written before the prior head existed had the paper's.
        theirs["config"] = {"prior_head": "paper", **theirs["config"]}
        # Checkpoints written before the trained resolution was recorded hold the preset's.
        preset_resolution = model_config_for(session.config).resolution
        trained = {**theirs["config"], "resolution": mine["config"]["resolution"]}
        if theirs["config"].get("resolution") == preset_resolution and trained == mine["config"]:
            theirs["config"] = trained
    for key in mine:
        if mine[key] != theirs[key]:
            raise InputError(
                f"--resume: {checkpoint} was trained with a different {key} "
                f"({theirs[key]!r}, now {mine[key]!r})"
            )


def _schedule_record(step_config) -> dict:
    """The schedule's name and warm-up (what a resumed run must share)."""
    return {"schedule": step_config.schedule, "warmup": step_config.warmup}


def _schedule_record_of_meta(meta: dict) -> dict:
    """`_schedule_record` of a checkpoint (runs from before schedules: constant, no warm-up)."""
    optimizer = meta.get("optimizer", {})
    return {"schedule": optimizer.get("schedule", "constant"), "warmup": optimizer.get("warmup", 0)}


def checkpoint_meta(session: Session, step: int) -> dict:
    """The meta.json of the checkpoint after `step` steps (docs/training.md#run-folder)."""
    import jax

    config = session.config
    rng = session.state.rng
    optional_path = lambda path: None if path is None else str(path)  # noqa: E731
    return {
        "format": ckpt.CHECKPOINT_FORMAT,
        "step": step,
        "seed": config.seed,
        "preset": config.preset,
        "ablation": config.ablation,
        "config": _config_dict(session.model_config),
        "loss": dataclasses.asdict(session.step_config.loss),
        "optimizer": {
            "name": "adamw",
            "learning_rate": session.step_config.learning_rate,
            "weight_decay": session.step_config.weight_decay,
            **_schedule_record(session.step_config),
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
        "rng": [int(v) for v in ckpt.to_host(rng).reshape(-1)],
        "rng_impl": str(jax.random.key_impl(rng)),
        "dino": optional_path(config.dino),
        "init": optional_path(config.init),
        "vgg": optional_path(config.vgg),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def save(session: Session, step: int) -> pathlib.Path | None:
    """Checkpoint the current state (process 0 writes and prunes; every process waits for it)."""
    import jax
    from jax.experimental import multihost_utils

    from train import step as step_lib

    path = None
    if session.is_main:
        state = session.state
        params = step_lib.model_params(state.params, state.frozen)
        meta = checkpoint_meta(session, step)
        path = ckpt.save_checkpoint(session.run_dir, params, state.opt_state, meta)
        ckpt.prune_checkpoints(session.run_dir, session.config.keep)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(f"checkpoint {step}")
    return path


def _log(session: Session, record: dict) -> None:
    """Append one JSON line to RUN/metrics.jsonl (process 0)."""
    if session.is_main:
        path = session.run_dir / METRICS_FILE
        try:
            with open(path, "a") as file:
                file.write(json.dumps(record, sort_keys=True) + "\n")
        except OSError as e:
            what = "disk full" if e.errno == errno.ENOSPC else (e.strerror or str(e))
            failure = ckpt.CheckpointWriteError(f"{what} while writing {path}")
            failure.errno = e.errno
            raise failure from e


def evaluate_held_out(session: Session) -> dict[str, float]:
    """Masked PSNR (docs/training.md#metrics) of the five maps on the first `eval_samples` held-out
    samples."""
    import numpy as np

    from hafmat_jax.schema import MAP_NAMES, MASK
    from train import evaluate, step

    predict = step.make_predict(session.model_config, session.mesh)
    scores: dict[str, list[float]] = {name: [] for name in MAP_NAMES}
    wanted = min(session.config.eval_samples, len(session.test_set))
    batches = session.test_set.batches(
        session.local_batch, seed=0, drop_last=False, prefetch=0, shard=session.shard
    )
    seen = 0
    try:
        for batch in batches:
            if seen >= wanted:
                break
            sharded = step.shard_batch(batch, session.mesh, session.model_config)
            inputs = {k: v for k, v in sharded.items() if k not in MAP_NAMES}
            maps = predict(session.state.params, session.state.frozen, inputs)
            maps = {k: _gather(v) for k, v in maps.items()}
            truth = {k: _gather(sharded[k]) for k in (*MAP_NAMES, MASK)}
            valid = _gather_valid(batch["valid"])
            for b in range(truth[MASK].shape[0]):
                if seen >= wanted or not valid[b] or not truth[MASK][b].any():
                    continue
                for name in MAP_NAMES:
                    psnr = evaluate.masked_psnr(truth[name][b], maps[name][b], truth[MASK][b])
                    scores[name].append(psnr)
                seen += 1
    finally:
        batches.close()
    result = {f"psnr_{k}": float(np.mean(v)) for k, v in scores.items() if v}
    if result:
        result["psnr_material"] = float(np.mean(list(result.values())))
    return result


def resume_hint(run_dir) -> str:
    """How to continue a stopped run, in the terms of the command that started it."""
    argv = interrupts.command()
    if argv and len(argv) > 1 and argv[1] == "train":
        return "continue with: " + shlex.join(argv if "--resume" in argv else [*argv, "--resume"])
    if argv and len(argv) > 1 and argv[1] in ("ablate", "demo"):
        return "continue by running the same command again (it resumes): " + shlex.join(argv)
    return f"continue with train.run(config.replace(resume=True)) (run folder {run_dir})"


def _saved_state(run_dir) -> str:
    """The latest checkpoint of a run folder, in words."""
    latest = ckpt.latest_checkpoint(run_dir)
    return f"the latest checkpoint is {latest}" if latest else "no checkpoint was written yet"


def _nothing_saved(when: str, run_dir) -> str:
    """What a signal that ends a run with no unsaved step says after `stopped by SIGTERM: `."""
    return f"{when}, nothing to save; {_saved_state(run_dir)}; {resume_hint(run_dir)}"


class _StopRequest:
    """The run's SIGINT and SIGTERM (`hafmat_jax.interrupts`).

    Until `arm()` (the loop calls it once a step has finished: there is work to save) a signal
    ends the process at once, saying there was nothing to save; this is what stops a run while
    XLA compiles its first step, which does not return to Python for tens of seconds. Once armed,
    the first signal is a flag the loop checks between steps (it saves and stops); a second
    ends the process at once, the last checkpoint intact (checkpoints are written atomically).
    """

    SIGNALS = interrupts.SIGNALS

    def __init__(self, run_dir=None, first_step: int = 1):
        self._run_dir = run_dir
        self._first_step = first_step
        self._deferral = interrupts.Deferral(note=self._abort_note)
        self._stack = contextlib.ExitStack()

    @property
    def signal(self) -> int | None:
        return self._deferral.signal

    @property
    def requested(self) -> bool:
        """Whether a signal asked the loop to stop (after the watcher has seen every signal)."""
        interrupts.settle()
        return self._deferral.requested

    def arm(self) -> None:
        self._deferral.armed = True

    def _start_up_note(self) -> str:
        return _nothing_saved(f"before step {self._first_step} finished", self._run_dir)

    def _abort_note(self) -> str:
        return f"the step in flight is lost; {_saved_state(self._run_dir)}; " + resume_hint(
            self._run_dir
        )

    def __enter__(self):
        self._stack.enter_context(interrupts.deferring(self._deferral))
        self._stack.enter_context(interrupts.noting(self._start_up_note))
        return self

    def __exit__(self, *exc_info):
        self._stack.close()


def train_steps(session: Session) -> RunResult:
    """Step a session to its `total_steps`, logging and checkpointing on the way.

    Returns:
        The RunResult: exit_code 0 (finished or nothing to do), 1 (non-finite loss), 2 (a file
        failed to decode; the last finished step was saved), 3 (a checkpoint or log could not be
        written, e.g. disk full; the previous checkpoint is intact), 130 (SIGINT) or 143 (SIGTERM;
        the step in flight was finished and saved).
    """
    import jax
    import numpy as np

    from train import data, step

    config = session.config
    run_dir = session.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    start = int(ckpt.to_host(session.state.step))
    metrics_record: dict[str, float] = {}
    evaluation: dict[str, float] = {}

    def result(current: int, code: int) -> RunResult:
        latest = ckpt.latest_checkpoint(run_dir)
        return RunResult(run_dir, current, latest, metrics_record, evaluation, code)

    if start >= session.total_steps:
        if session.is_main:
            print(f"nothing to do: already at step {start} of {session.total_steps}")
        return result(start, EXIT_DONE)
    batches = data.iterate(
        session.train_set,
        session.local_batch,
        config.seed,
        start // session.steps_per_epoch,
        start % session.steps_per_epoch,
        shard=session.shard,
    )
    bar = Progress(
        session.total_steps, "train", "step", config.progress and session.is_main,
        every=max(config.log_every, -(-session.total_steps // 100)), initial=start,
    )  # fmt: skip
    current = start
    last_saved = start if ckpt.latest_checkpoint(run_dir) is not None else None
    window_start, window_steps = time.perf_counter(), 0

    def save_unsaved() -> str:
        """Save the current step unless it is saved already; where it is, for a message."""
        if last_saved != current:
            save(session, current)
        return str(ckpt.latest_checkpoint(run_dir))

    try:
        with _StopRequest(run_dir, start + 1) as stop:
            while current < session.total_steps:
                try:
                    epoch, position, batch = next(batches)
                except data.BadSampleError as e:
                    where = (
                        f"step {current + 1} (epoch {current // session.steps_per_epoch}, batch "
                        f"{current % session.steps_per_epoch})"
                    )
                    kept = f"saved step {current} to {save_unsaved()}" if current else "no step ran"
                    print(f"error: bad data at {where}: {e}; {kept}", file=sys.stderr)
                    return result(current, EXIT_BAD_DATA)
                sharded = step.shard_batch(batch, session.mesh, session.model_config)
                session.state, metrics = session.train_step(session.state, sharded)
                loss = float(ckpt.to_host(metrics["loss"]))
                current += 1
                window_steps += 1
                stop.arm()  # from here on there is a step to save
                if not math.isfinite(loss):
                    kept = ckpt.latest_checkpoint(run_dir)
                    print(
                        f"error: loss is {loss} at step {current} (epoch {epoch}, batch "
                        f"{position}); stopping. Last good checkpoint: {kept or 'none'}",
                        file=sys.stderr,
                    )
                    return result(current, EXIT_NONFINITE_LOSS)
                elapsed = time.perf_counter() - window_start
                images_per_s = window_steps * session.global_batch / max(elapsed, 1e-9)
                bar.update(1, loss=f"{loss:.4f}", img_s=f"{images_per_s:.2f}")
                if current % config.log_every == 0 or current == session.total_steps:
                    metrics_record = {
                        k: float(np.asarray(ckpt.to_host(v))) for k, v in metrics.items()
                    }
                    record = dict(metrics_record)
                    record.update(
                        step=current, epoch=epoch, images_per_s=images_per_s, time=time.time()
                    )
                    _log(session, record)
                    window_start, window_steps = time.perf_counter(), 0
                if current % config.checkpoint_every == 0 or current == session.total_steps:
                    save(session, current)
                    last_saved = current
                if session.test_set is not None and (
                    current % config.eval_every == 0 or current == session.total_steps
                ):
                    evaluation = evaluate_held_out(session)
                    _log(session, {"step": current, "eval": evaluation})
                if stop.requested:
                    saved = save_unsaved()
                    name = signal.Signals(stop.signal).name
                    print(
                        f"stopped by {name}: saved step {current} to {saved}; "
                        + resume_hint(run_dir),
                        file=sys.stderr,
                    )
                    return result(current, _EXIT_FOR_SIGNAL[stop.signal])
    except ckpt.CheckpointWriteError as e:
        print(f"error: {e}; stopping at step {current}", file=sys.stderr)
        return result(current, EXIT_WRITE_FAILED)
    finally:
        bar.close()
        batches.close()
    jax.block_until_ready(session.state)
    if session.is_main:
        print(f"done: step {current}, checkpoint {ckpt.latest_checkpoint(run_dir)}")
    return result(current, EXIT_DONE)


def _gather(array) -> Any:
    """A batch-sharded global array as one host array (all processes' rows)."""
    import numpy as np
    from jax.experimental import multihost_utils

    if array.is_fully_addressable:
        return np.asarray(array)
    return np.asarray(multihost_utils.process_allgather(array, tiled=True))


def _gather_valid(valid) -> Any:
    """The batch's `valid` flags of every process, in global batch order."""
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    if jax.process_count() == 1:
        return np.asarray(valid)
    return np.asarray(multihost_utils.process_allgather(np.asarray(valid), tiled=True))


def _load_dino(path, cfg, template) -> Any:
    """Converted DinoV2 weights for params["dino"], checked against the model's DinoV2 shape."""
    from hafmat_jax import convert, weights

    if not cfg.use_dino or "dino" not in template:
        raise InputError(f"--dino {path}: this model configuration has no DinoV2 backbone")
    params, dino_cfg = convert.load_converted(path)
    if dino_cfg != cfg.dino:
        raise InputError(f"--dino {path}: holds {dino_cfg}, the model needs {cfg.dino}")
    # Re-read with the model's template: names and shapes must match params["dino"] exactly.
    del params
    return weights.load_params(path, like=template["dino"])
