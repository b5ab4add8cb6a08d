"""`TrainConfig`: every setting of a training run, typed and checked in one place.

`hafmat train` builds one from its flags (`train.cli.train_config`), `hafmat ablate` and
`hafmat demo` build theirs in Python, and all of them hand it to `train.run`. Each field is the
`hafmat train` flag of the same name (underscores for dashes) with the same default; the one
exception is `progress`, the inverse of `--no-progress`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib

from hafmat_jax.errors import InputError

PAPER_EPOCHS = 100
"""Training length when neither `steps` nor `epochs` is given (paper §4)."""

#: Counts that must be >= 1 when given (None means "not given" for the optional ones).
_POSITIVE = (
    "steps",
    "epochs",
    "devices",
    "batch_per_device",
    "relit_lights",
    "vgg_lights",
    "log_every",
    "checkpoint_every",
    "keep",
    "eval_samples",
    "num_processes",
)
#: The integers that may be None ("not given").
_OPTIONAL = ("steps", "epochs", "devices", "num_processes", "process_id")
#: Integers where 0 has a meaning: a seed, "never evaluate", the first process.
_NON_NEGATIVE = ("seed", "eval_every", "process_id", "warmup")
SCHEDULES: tuple[str, ...] = ("constant", "cosine")
"""The learning-rate schedules (`--schedule`)."""


def flag(field: str) -> str:
    """The `hafmat train` flag of a TrainConfig field, e.g. "--batch-per-device"."""
    return "--no-progress" if field == "progress" else "--" + field.replace("_", "-")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run (the `hafmat train` flags as typed fields).

    Attributes:
        data: the dataset folder (layout of docs/data.md#dataset-layout).
        out: the run folder for checkpoints and metrics.jsonl.
        preset: model preset: "paper", "small" or "tiny".
        ablation: a variant name (hafmat_jax.config.VARIANTS), or None for the full model.
        steps: total optimiser steps (exclusive with `epochs`).
        epochs: total epochs (exclusive with `steps`); neither: PAPER_EPOCHS epochs.
        devices: devices per process; None: all local devices.
        batch_per_device: samples per device per step (global batch = this x devices).
        seed: the seed of the initial params, the data order and the loss's randomness.
        resume: continue from the run folder's latest checkpoint.
        lr: AdamW learning rate.
        weight_decay: AdamW decoupled weight decay.
        schedule: the learning-rate schedule: "constant" (the paper's) or "cosine" (decay to
            `lr / 10` at the last step).
        warmup: steps of linear warm-up from 0 to `lr` (0: none).
        prior_head: "paper" (the paper's heads) or "residual" (a labelled deviation: each map a
            zero-initialised correction on a blend of its priors fitted on the training split;
            `hafmat_jax.prior_head`).
        remat: rematerialise every encoder/decoder block (less memory, more compute).
        dino: converted DinoV2 weights (.safetensors), or None.
        init: start from these model params (a checkpoint's params.safetensors), or None.
        vgg: converted VGG16 weights for the perceptual term, or None (the term is off).
        relit_lights: M of eq. 11, the rig lights of L_relit.
        vgg_lights: rig lights the VGG term renders per step (at most `relit_lights`).
        vgg_weight: weight of the VGG term.
        log_every: steps between metrics.jsonl lines.
        checkpoint_every: steps between checkpoints (one is always written at the end).
        keep: checkpoints kept (the newest).
        eval_every: steps between held-out PSNR evaluations; 0: never.
        eval_samples: held-out samples per evaluation.
        progress: show a progress bar (`--no-progress` sets it False).
        coordinator: multi-host: "HOST:PORT" of process 0 (jax.distributed), or None.
        num_processes: multi-host: the number of processes (with `coordinator`).
        process_id: multi-host: this process's index (with `coordinator`).

    Raises:
        InputError: on construction, for any value that cannot work; the message names the flag.
    """

    data: pathlib.Path
    out: pathlib.Path
    preset: str = "small"
    ablation: str | None = None
    steps: int | None = None
    epochs: int | None = None
    devices: int | None = None
    batch_per_device: int = 1
    seed: int = 0
    resume: bool = False
    lr: float = 1e-4
    weight_decay: float = 1e-2
    schedule: str = "constant"
    warmup: int = 0
    prior_head: str = "paper"
    remat: bool = False
    dino: pathlib.Path | None = None
    init: pathlib.Path | None = None
    vgg: pathlib.Path | None = None
    relit_lights: int = 37
    vgg_lights: int = 4
    vgg_weight: float = 1.0
    log_every: int = 10
    checkpoint_every: int = 1000
    keep: int = 3
    eval_every: int = 1000
    eval_samples: int = 8
    progress: bool = True
    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None

    def __post_init__(self):
        for name in ("data", "out", "dino", "init", "vgg"):
            value = getattr(self, name)
            if value is not None:
                if not isinstance(value, (str, os.PathLike)) or not str(value):
                    raise InputError(f"{flag(name)}: must be a path, got {value!r}")
                object.__setattr__(self, name, pathlib.Path(value))
        self.validate()

    def validate(self) -> None:
        """Checks every field (run on construction; files are checked when the run opens them).

        Raises:
            InputError: one line naming the flag and the bad value.
        """
        from hafmat_jax import config as model_config

        for name in _POSITIVE + _NON_NEGATIVE:
            value = getattr(self, name)
            if value is None and name in _OPTIONAL:
                continue
            lowest = 1 if name in _POSITIVE else 0
            if isinstance(value, bool) or not isinstance(value, int) or value < lowest:
                kind = "a positive integer" if lowest else "a non-negative integer"
                raise InputError(f"{flag(name)}: must be {kind}, got {value!r}")
        for name, zero_allowed in (("lr", False), ("weight_decay", True), ("vgg_weight", True)):
            value = getattr(self, name)
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (
                number and math.isfinite(value) and (value > 0 or (zero_allowed and value == 0))
            ):
                kind = "a non-negative number" if zero_allowed else "a positive number"
                raise InputError(f"{flag(name)}: must be {kind}, got {value!r}")
        for name in ("resume", "remat", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(
                    f"{flag(name)}: must be True or False, got {getattr(self, name)!r}"
                )
        if self.schedule not in SCHEDULES:
            raise InputError(
                f"--schedule: unknown schedule {self.schedule!r} (valid: {', '.join(SCHEDULES)})"
            )
        if self.prior_head not in model_config.PRIOR_HEADS:
            raise InputError(
                f"--prior-head: unknown head {self.prior_head!r} (valid: "
                f"{', '.join(model_config.PRIOR_HEADS)})"
            )
        if self.steps is not None and self.warmup >= self.steps:
            raise InputError(f"--warmup: {self.warmup} is not below --steps {self.steps}")
        if self.steps is not None and self.epochs is not None:
            raise InputError("--steps and --epochs: give one of them, not both")
        if self.preset not in model_config.PRESETS:
            raise InputError(
                f"--preset: unknown preset {self.preset!r} (valid: "
                f"{', '.join(model_config.PRESETS)})"
            )
        if self.ablation is not None and self.ablation not in model_config.VARIANTS:
            raise InputError(
                f"--ablation: unknown ablation {self.ablation!r} (valid: "
                f"{', '.join(model_config.VARIANTS)})"
            )
        if self.vgg_lights > self.relit_lights:
            raise InputError(
                f"--vgg-lights: {self.vgg_lights} exceeds --relit-lights {self.relit_lights}"
            )
        multi = (self.coordinator, self.num_processes, self.process_id)
        if any(v is not None for v in multi) and any(v is None for v in multi):
            raise InputError("--coordinator, --num-processes and --process-id: give all or none")
        if (
            self.process_id is not None
            and self.num_processes is not None  # given with process_id: checked just above
            and self.process_id >= self.num_processes
        ):
            raise InputError(
                f"--process-id: must be below --num-processes {self.num_processes}, got "
                f"{self.process_id}"
            )

    def replace(self, **changes) -> TrainConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)
