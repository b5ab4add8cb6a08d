"""A run ready to step: `init_or_resume` builds the `Session` (data, model, mesh, jitted step and
state, fresh or from the run folder's latest checkpoint) and says what it is about to train.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any

from hafmat_jax.errors import InputError
from train.console import Console
from train.training import checkpoint as ckpt
from train.training.config import PAPER_EPOCHS, TrainConfig, flag

DINO_RANDOM = (
    "DinoV2 runs with random weights (no --dino): its bottleneck features are a frozen random "
    "network's, not DinoV2's (convert real ones with hafmat convert-dinov2)"
)
"""The warning whenever a DinoV2 branch runs without pretrained weights (train, ablate, predict)."""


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
        train_step: the jitted step (train.training.step.make_train_step).
        state: the current TrainState (replicated over the mesh).
        is_main: True on process 0 (the one that writes).
        console: where the run reports (its notes and summary only on process 0).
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
    console: Console

    @property
    def run_dir(self) -> pathlib.Path:
        return self.config.out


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


def init_or_resume(config: TrainConfig, console: Console | None = None) -> Session:
    """Everything a run needs before its first step: data, model, mesh, step and state.

    The state is fresh (from `config.seed`, `config.init`, `config.dino`) or, with
    `config.resume` and a checkpoint in `config.out`, the latest checkpoint's. Once it is built
    (nothing is said about a run that fails to set up) the run's summary, notes and warnings go
    to `console`, each line once per console.

    Raises:
        InputError: a missing weights file, unusable data, too few samples for one batch, an
            existing run without `resume`, or a checkpoint made with other settings.
    """
    import jax

    from hafmat_jax import model
    from train import data
    from train.training import vgg

    for name in ("dino", "vgg", "init"):
        path = getattr(config, name)
        if path is not None and not path.is_file():
            raise InputError(f"{flag(name)} {path}: no such file")
    is_main = jax.process_index() == 0
    console = console or Console()
    cfg = model_config_for(config)
    components = model.guidance_inputs(cfg)
    train_set = data.Dataset(config.data, "train", components=components, console=console)
    cfg, notes = _at_data_resolution(cfg, config, train_set.resolution)
    test_set = None
    if config.eval_every and "test" in train_set.meta["splits"]:
        test_set = data.Dataset(config.data, "test", components=components, console=console)
    vgg_params = vgg.load_file(config.vgg) if config.vgg else None
    if vgg_params is None:
        notes.append("no --vgg weights: the VGG term of L_relit (eq. 11) is off")
    dino_random = cfg.use_dino and config.dino is None and config.init is None
    session = _new_session(config, cfg, train_set, test_set, is_main, console)
    session.state = _initial_state(session, vgg_params)
    if is_main:
        for line in summary_lines(session, vgg_params is not None, dino_random):
            console.once(line)
        for note in notes:
            console.note(note, once=True)
        if dino_random:
            console.warn(DINO_RANDOM, once=True)
    return session


def _at_data_resolution(cfg, config: TrainConfig, resolution: int) -> tuple[Any, list[str]]:
    """The ModelConfig at the data's resolution (what is trained, and the size `predict` uses by
    default: it is recorded in the checkpoint), and the note saying so when it is not the
    preset's."""
    from hafmat_jax import config as config_lib

    if resolution % config_lib.RESOLUTION_MULTIPLE:
        raise InputError(
            f"{config.data}: resolution {resolution} is not a multiple of "
            f"{config_lib.RESOLUTION_MULTIPLE}"
        )
    if resolution == cfg.resolution:
        return cfg, []
    note = (
        f"training at the data's resolution {resolution}x{resolution} (the {config.preset} "
        f"preset is meant for {cfg.resolution}x{cfg.resolution})"
    )
    return dataclasses.replace(cfg, resolution=resolution), [note]


def _new_session(
    config: TrainConfig, cfg, train_set, test_set, is_main: bool, console: Console
) -> Session:
    """The Session of a run without its state: mesh, batch sizes, length and the jitted step."""
    import jax

    from train.training import devices, losses, step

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
    return Session(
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
        console=console,
    )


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
    trainable = sum(
        int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(session.state.params)
    )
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
    """The run's first TrainState, replicated over the mesh: the latest intact checkpoint's with
    `resume` (when there is one), else a fresh one."""
    from train.training import step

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
        console = session.console if session.is_main else Console(muted=True)
        checkpoint = ckpt.resume_checkpoint(config.out, console)
        if checkpoint is not None and session.is_main:
            ckpt.repair_latest(config.out, checkpoint)
    if checkpoint is not None:
        state = _resumed_state(session, checkpoint, vgg_params)
    else:
        state = _fresh_state(session, vgg_params)
    return step.replicate(state, session.mesh)


def _template(session: Session):
    """The shapes of the model's params (`jax.eval_shape`: nothing is computed)."""
    import jax

    from hafmat_jax import model

    return jax.eval_shape(
        lambda key: model.init_params(key, session.model_config), jax.random.key(0)
    )


def _resumed_state(session: Session, checkpoint: pathlib.Path, vgg_params):
    """The TrainState of a checkpoint: params, optimiser state, PRNG key and step."""
    import jax

    from hafmat_jax import weights
    from train.training import step

    meta = ckpt.read_meta(checkpoint)
    _check_resumable(session, meta, checkpoint)
    params = weights.load_params(checkpoint / ckpt.PARAMS_FILE, like=_template(session))
    state = step.init_state(params, session.step_config, jax.random.key(0), vgg_params)
    opt_state = weights.load_params(checkpoint / ckpt.OPT_STATE_FILE, like=state.opt_state)
    rng = jax.random.wrap_key_data(
        jax.numpy.asarray(meta["rng"], jax.numpy.uint32), impl=meta["rng_impl"]
    )
    state = state._replace(
        step=jax.numpy.asarray(meta["step"], jax.numpy.int32), opt_state=opt_state, rng=rng
    )
    if session.is_main:
        session.console.say(f"resuming from {checkpoint} (step {meta['step']})")
    return state


def _fresh_state(session: Session, vgg_params):
    """A new TrainState from the seed (or `--init`'s params), with `--dino`'s weights and, for the
    residual head, the prior blend fitted on the training split."""
    import jax

    from hafmat_jax import model, prior_head, weights
    from train.training import step

    config = session.config
    template = _template(session)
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
    return step.init_state(params, session.step_config, rng, vgg_params)


def _fitted_blend(session: Session) -> dict:
    """The residual head's prior blend, fitted on the training split (said on stderr)."""
    import jax.numpy as jnp

    from train.training import blend

    fitted = blend.fit_for_config(
        session.config.data, session.model_config, console=session.console
    )
    if session.is_main:
        session.console.once(
            "residual prior head (not the paper's): blend of the priors fitted on the train "
            f"split: {blend.describe(fitted, session.model_config)}"
        )
    return {
        "weights": {k: jnp.asarray(w, jnp.float32) for k, w in fitted["weights"].items()},
        "scale": {k: jnp.asarray(v, jnp.float32) for k, v in fitted["scale"].items()},
    }


def _check_resumable(session: Session, meta: dict, checkpoint: pathlib.Path) -> None:
    mine: dict[str, Any] = {
        "config": ckpt.config_record(session.model_config),
        "global_batch": session.global_batch,
        "seed": session.config.seed,
        "loss": dataclasses.asdict(session.step_config.loss),
        "schedule": ckpt.schedule_record(session.step_config),
    }
    theirs = {
        "config": meta.get("config"),
        "global_batch": meta.get("data", {}).get("global_batch"),
        "seed": meta.get("seed"),
        "loss": meta.get("loss"),
        "schedule": ckpt.schedule_record_of_meta(meta),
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
