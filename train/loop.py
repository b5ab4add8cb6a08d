"""The training loop behind `hafmat train` / `python -m train`: data, steps, logs, checkpoints.

A run folder RUN holds ``metrics.jsonl`` (one JSON object per logged step, and one per held-out
evaluation) and ``checkpoints/step_NNNNNNNN/`` with ``params.safetensors`` (the full model params,
DinoV2 included, paths joined by "/"), ``opt_state.safetensors`` and ``meta.json`` (config, step,
data order position, seed, PRNG key). A checkpoint is written into a temporary folder, every file
fsync'ed, then renamed into place; ``checkpoints/latest`` (a one-line text file) then names it. A
crash mid-write therefore leaves the previous checkpoint as the latest loadable one.

``--resume`` restores params, optimiser state, PRNG key and the position in the data order, so the
resumed run is bit-identical to one that never stopped. A NaN/inf loss stops the run (exit 1) with a
message naming the step, leaving the last good checkpoint in place; Ctrl-C finishes the step in
flight, saves and exits (130).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
import pathlib
import shutil
import signal
import sys
import time
from typing import Any

from hafmat_jax.errors import InputError
from hafmat_jax.weights import fsync_dir

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "hafmat-checkpoint/1"
CHECKPOINTS = "checkpoints"
LATEST = "latest"
METRICS_FILE = "metrics.jsonl"
PAPER_EPOCHS = 100


# --- command line ---------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `hafmat train` flags (DESIGN §9 and the training extras)."""
    parser.add_argument("--data", required=True, help="dataset folder (DESIGN §6 layout)")
    parser.add_argument("--out", required=True, help="run folder for checkpoints and logs")
    parser.add_argument("--preset", default="small", help="model preset: paper, small or tiny")
    parser.add_argument(
        "--ablation",
        default=None,
        help="a Table 2 ablation: wo_guid, wo_pguid, wo_maffm, wo_dino, wo_hm or wo_afhr",
    )
    length = parser.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, default=None, help="total optimiser steps")
    length.add_argument(
        "--epochs", type=int, default=None, help=f"total epochs (default {PAPER_EPOCHS})"
    )
    parser.add_argument(
        "--devices", type=int, default=None, help="devices per process (default: all local)"
    )
    parser.add_argument("--batch-per-device", type=int, default=1, help="samples per device")
    parser.add_argument("--seed", type=int, default=0, help="init, data order and loss seed")
    parser.add_argument(
        "--resume", action="store_true", help="continue from RUN's latest checkpoint"
    )
    parser.add_argument("--lr", type=float, default=1e-4, help="AdamW learning rate")
    parser.add_argument("--weight-decay", type=float, default=1e-2, help="AdamW weight decay")
    parser.add_argument(
        "--remat", action="store_true", help="rematerialise per block (less memory)"
    )
    parser.add_argument("--dino", default=None, help="converted DinoV2 weights (.safetensors)")
    parser.add_argument(
        "--init", default=None, help="start from these model params (a checkpoint's params file)"
    )
    parser.add_argument(
        "--vgg",
        default=None,
        help="converted VGG16 weights (hafmat convert-vgg); none: no VGG term",
    )
    parser.add_argument(
        "--relit-lights", type=int, default=37, help="M of eq. 11: rig lights of L_relit"
    )
    parser.add_argument("--vgg-lights", type=int, default=4, help="rig lights the VGG term renders")
    parser.add_argument("--vgg-weight", type=float, default=1.0, help="weight of the VGG term")
    parser.add_argument("--log-every", type=int, default=10, help="steps between metrics lines")
    parser.add_argument("--checkpoint-every", type=int, default=1000, help="steps between saves")
    parser.add_argument("--keep", type=int, default=3, help="checkpoints kept (newest)")
    parser.add_argument(
        "--eval-every", type=int, default=1000, help="steps between held-out PSNR (0: never)"
    )
    parser.add_argument(
        "--eval-samples", type=int, default=8, help="held-out samples per evaluation"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--coordinator", default=None, help="multi-host: HOST:PORT of process 0 (jax.distributed)"
    )
    parser.add_argument("--num-processes", type=int, default=None, help="multi-host: processes")
    parser.add_argument("--process-id", type=int, default=None, help="multi-host: this process")


def _check_args(args: argparse.Namespace) -> None:
    positive = (
        "steps",
        "epochs",
        "devices",
        "batch_per_device",
        "log_every",
        "checkpoint_every",
        "relit_lights",
    )
    for name in positive:
        value = getattr(args, name)
        if value is not None and value < 1:
            raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    for name in ("keep", "eval_every", "eval_samples", "vgg_lights", "seed"):
        if getattr(args, name) < 0:
            raise InputError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.keep < 1:
        raise InputError(f"--keep must be >= 1, got {args.keep}")
    if not (args.lr > 0 and math.isfinite(args.lr)):
        raise InputError(f"--lr must be a positive number, got {args.lr}")
    if not (args.weight_decay >= 0 and math.isfinite(args.weight_decay)):
        raise InputError(f"--weight-decay must be >= 0, got {args.weight_decay}")
    if not (args.vgg_weight >= 0 and math.isfinite(args.vgg_weight)):
        raise InputError(f"--vgg-weight must be >= 0, got {args.vgg_weight}")
    multi = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in multi) and any(v is None for v in multi):
        raise InputError("--coordinator, --num-processes and --process-id go together")
    if args.vgg_lights > args.relit_lights:
        raise InputError(
            f"--vgg-lights {args.vgg_lights} exceeds --relit-lights {args.relit_lights}"
        )
    for path, flag in ((args.dino, "--dino"), (args.vgg, "--vgg"), (args.init, "--init")):
        if path is not None and not os.path.isfile(path):
            raise InputError(f"{flag} {path}: no such file")


def start_jax(devices: int | None, coordinator=None, num_processes=None, process_id=None) -> None:
    """Configure JAX before it initialises: host devices on CPU, and the multi-host runtime.

    On a CPU-only machine XLA makes one host device unless asked for more, so ``--devices K`` asks
    for K before the first JAX operation. Must run before anything touches a JAX backend.

    Args:
        devices: devices wanted per process, or None.
        coordinator: "HOST:PORT" of process 0 for jax.distributed, or None (one process).
        num_processes: the number of processes (with coordinator).
        process_id: this process's index (with coordinator).
    """
    import jax

    platforms = os.environ.get("JAX_PLATFORMS", "") or jax.config.jax_platforms or ""
    if devices is not None and (platforms in ("", "cpu") or platforms.startswith("cpu")):
        # RuntimeError: the backends are already up. Then the devices that exist are used, and
        # select_devices reports a --devices count larger than that as an InputError.
        with contextlib.suppress(RuntimeError):
            # Only raises the count: a test harness may already have asked for more.
            if devices > jax.config.jax_num_cpu_devices:
                jax.config.update("jax_num_cpu_devices", devices)
    if coordinator is not None:
        jax.distributed.initialize(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
        )


def select_devices(devices: int | None) -> list:
    """The mesh's devices: the first `devices` local devices of every process (default: all)."""
    import jax

    local = jax.local_devices()
    if devices is None:
        devices = len(local)
    if devices > len(local):
        raise InputError(
            f"--devices {devices}: only {len(local)} {local[0].platform} device(s) available"
        )
    chosen = []
    for process in range(jax.process_count()):
        mine = [d for d in jax.devices() if d.process_index == process]
        chosen.extend(sorted(mine, key=lambda d: d.id)[:devices])
    return chosen


def run(args: argparse.Namespace) -> int:
    """`hafmat train`: train, checkpoint, log; returns the exit code (0, 1 NaN, 130 Ctrl-C)."""
    _check_args(args)
    start_jax(args.devices, args.coordinator, args.num_processes, args.process_id)
    return Trainer(args).train()


# --- checkpoints ----------------------------------------------------------------------------------


def _write_text(path: pathlib.Path, text: str) -> None:
    """Write a small text file atomically (temp file, fsync, rename)."""
    temporary = path.with_name(f".{path.name}.tmp")
    with open(temporary, "w") as file:
        file.write(text)
        file.flush()
        os.fsync(file.fileno())
    os.replace(temporary, path)
    fsync_dir(path.parent)


def _host(leaf):
    """A replicated global array (or PRNG key) as a host numpy array, on any process."""
    import jax
    import numpy as np

    if isinstance(leaf, jax.Array) and jax.numpy.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
        leaf = leaf.addressable_data(0)
    return np.asarray(leaf)


def checkpoint_name(step: int) -> str:
    """The folder name of the checkpoint after `step` steps: step_NNNNNNNN."""
    return f"step_{step:08d}"


def save_checkpoint(run_dir, model_params, opt_state, meta: dict) -> pathlib.Path:
    """Write RUN/checkpoints/step_NNNNNNNN atomically and point RUN/checkpoints/latest at it.

    Files go to a temporary folder first (each fsync'ed), the folder is renamed into place and only
    then does `latest` change, so an interrupted save leaves the previous checkpoint current.

    Args:
        run_dir: the run folder.
        model_params: the model's full params (host or replicated arrays).
        opt_state: the optimiser state.
        meta: JSON-serialisable; must hold "step".

    Returns:
        The checkpoint folder.
    """
    import jax

    from hafmat_jax import weights

    root = pathlib.Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    name = checkpoint_name(int(meta["step"]))
    final = root / name
    temporary = root / f".tmp-{name}-{os.getpid()}"
    if temporary.exists():
        shutil.rmtree(temporary)
    temporary.mkdir()
    weights.save_params(
        temporary / "params.safetensors",
        jax.tree_util.tree_map(_host, model_params),
        config=meta.get("config"),
    )
    weights.save_params(
        temporary / "opt_state.safetensors", jax.tree_util.tree_map(_host, opt_state)
    )
    _write_text(temporary / "meta.json", json.dumps(meta, indent=1, sort_keys=True) + "\n")
    fsync_dir(temporary)
    if final.exists():  # the same step saved again (e.g. Ctrl-C right after a periodic save)
        shutil.rmtree(final)
    os.rename(temporary, final)
    fsync_dir(root)
    _write_text(root / LATEST, name + "\n")
    return final


def latest_checkpoint(run_dir) -> pathlib.Path | None:
    """The newest complete checkpoint of a run (what `latest` names), or None if there is none.

    Args:
        run_dir: the run folder, or a checkpoint folder itself.

    Raises:
        InputError: `latest` names a folder that is missing or incomplete.
    """
    path = pathlib.Path(run_dir)
    if (path / "meta.json").is_file():
        return path
    root = path / CHECKPOINTS
    pointer = root / LATEST
    if not pointer.is_file():
        return None
    folder = root / pointer.read_text().strip()
    for file in ("params.safetensors", "opt_state.safetensors", "meta.json"):
        if not (folder / file).is_file():
            raise InputError(f"{pointer} names {folder.name}, which lacks {file}")
    return folder


def read_meta(checkpoint) -> dict:
    """meta.json of a checkpoint folder."""
    path = pathlib.Path(checkpoint) / "meta.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: unreadable checkpoint metadata ({e})") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    return meta


def _prune(run_dir, keep: int) -> None:
    """Delete all but the newest `keep` checkpoints (never the one `latest` names)."""
    root = pathlib.Path(run_dir) / CHECKPOINTS
    current = latest_checkpoint(run_dir)
    folders = sorted(p for p in root.glob("step_*") if p.is_dir())
    for folder in folders[:-keep]:
        if current is None or folder.resolve() != current.resolve():
            shutil.rmtree(folder, ignore_errors=True)
    for stale in root.glob(".tmp-step_*"):  # left by an interrupted save
        shutil.rmtree(stale, ignore_errors=True)


# --- the loop -------------------------------------------------------------------------------------


class _StopRequest:
    """Turns the first Ctrl-C into a flag the loop checks between steps (a second one raises)."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc_info):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _config_dict(cfg) -> dict:
    from hafmat_jax import config as config_lib

    return json.loads(json.dumps(config_lib.to_dict(cfg)))


class Trainer:
    """One training run: set-up from the parsed flags, then `train()`.

    Attributes:
        model_config, step_config: the ModelConfig and StepConfig.
        mesh: the ('data',) device mesh.
        state: the current TrainState (replicated over the mesh).
    """

    def __init__(self, args: argparse.Namespace):
        import jax

        from hafmat_jax import config as config_lib
        from hafmat_jax import guidance
        from train import data, losses, step, vgg

        self.args = args
        self.run_dir = pathlib.Path(args.out)
        self.is_main = jax.process_index() == 0
        # The small preset has no DinoV2 unless weights are given (DESIGN §5).
        cfg = config_lib.preset(args.preset, with_dino=True if args.dino else None)
        if args.ablation:
            cfg = config_lib.ablation(cfg, args.ablation)
        if args.remat:
            cfg = dataclasses.replace(cfg, remat=True)
        self.model_config = cfg
        vgg_params = vgg.load_file(args.vgg) if args.vgg else None
        if vgg_params is None and self.is_main:
            print(
                "note: no --vgg weights: the VGG term of L_relit (eq. 11) is off", file=sys.stderr
            )
        self.step_config = step.StepConfig(
            model=cfg,
            loss=losses.LossConfig(
                num_lights=args.relit_lights,
                vgg_lights=args.vgg_lights,
                vgg_weight=args.vgg_weight,
            ),
            learning_rate=args.lr,
            weight_decay=args.weight_decay,
        )
        components = tuple(c for c in guidance.components_for(cfg) if c != "image")
        self.train_set = data.Dataset(args.data, "train", components=components)
        if self.train_set.resolution % 128:
            raise InputError(
                f"{args.data}: resolution {self.train_set.resolution} is not a multiple of 128"
            )
        self.test_set = None
        if args.eval_every and "test" in self.train_set.meta["splits"]:
            self.test_set = data.Dataset(args.data, "test", components=components)

        self.mesh = step.make_mesh(select_devices(args.devices))
        local_devices = sum(d.process_index == jax.process_index() for d in self.mesh.devices.flat)
        self.local_batch = args.batch_per_device * local_devices
        self.global_batch = args.batch_per_device * self.mesh.devices.size
        self.shard = (jax.process_index(), jax.process_count())
        self.steps_per_epoch = self.train_set.epoch_batches(self.local_batch, shard=self.shard)
        if self.steps_per_epoch == 0:
            raise InputError(
                f"{args.data}: {len(self.train_set)} training samples, fewer than one global "
                f"batch of {self.global_batch}"
            )
        if args.steps is not None:
            self.total_steps = args.steps
        else:
            self.total_steps = (args.epochs or PAPER_EPOCHS) * self.steps_per_epoch

        self.train_step = step.make_train_step(self.step_config, self.mesh)
        self.state = self._initial_state(vgg_params)

    def _initial_state(self, vgg_params):
        import jax

        from hafmat_jax import model, weights
        from train import step

        args = self.args
        checkpoint = latest_checkpoint(self.run_dir)
        if checkpoint is not None and not args.resume:
            raise InputError(
                f"{self.run_dir} already holds checkpoints; pass --resume or choose a new --out"
            )
        template = jax.eval_shape(
            lambda key: model.init_params(key, self.model_config), jax.random.key(0)
        )
        if args.resume and checkpoint is not None:
            meta = read_meta(checkpoint)
            self._check_resumable(meta, checkpoint)
            params = weights.load_params(checkpoint / "params.safetensors", like=template)
            state = step.init_state(params, self.step_config, jax.random.key(0), vgg_params)
            opt_state = weights.load_params(
                checkpoint / "opt_state.safetensors", like=state.opt_state
            )
            rng = jax.random.wrap_key_data(
                jax.numpy.asarray(meta["rng"], jax.numpy.uint32), impl=meta["rng_impl"]
            )
            state = state._replace(
                step=jax.numpy.asarray(meta["step"], jax.numpy.int32), opt_state=opt_state, rng=rng
            )
            if self.is_main:
                print(f"resuming from {checkpoint} (step {meta['step']})", file=sys.stderr)
        else:
            init_key, rng = jax.random.split(jax.random.key(args.seed))
            if args.init:
                params = weights.load_params(args.init, like=template)
            else:
                params = model.init_params(init_key, self.model_config)
            if args.dino:
                params = {**params, "dino": _load_dino(args.dino, self.model_config, template)}
            state = step.init_state(params, self.step_config, rng, vgg_params)
        return step.replicate(state, self.mesh)

    def _check_resumable(self, meta: dict, checkpoint: pathlib.Path) -> None:
        mine = {
            "config": _config_dict(self.model_config),
            "global_batch": self.global_batch,
            "seed": self.args.seed,
            "loss": dataclasses.asdict(self.step_config.loss),
        }
        theirs = {
            "config": meta.get("config"),
            "global_batch": meta.get("data", {}).get("global_batch"),
            "seed": meta.get("seed"),
            "loss": meta.get("loss"),
        }
        for key in mine:
            if mine[key] != theirs[key]:
                raise InputError(
                    f"--resume: {checkpoint} was trained with a different {key} "
                    f"({theirs[key]!r}, now {mine[key]!r})"
                )

    def _meta(self, step: int) -> dict:
        import jax

        rng = self.state.rng
        return {
            "format": CHECKPOINT_FORMAT,
            "step": step,
            "seed": self.args.seed,
            "preset": self.args.preset,
            "ablation": self.args.ablation,
            "config": _config_dict(self.model_config),
            "loss": dataclasses.asdict(self.step_config.loss),
            "optimizer": {
                "name": "adamw",
                "learning_rate": self.step_config.learning_rate,
                "weight_decay": self.step_config.weight_decay,
            },
            "data": {
                "epoch": step // self.steps_per_epoch,
                "position": step % self.steps_per_epoch,
                "steps_per_epoch": self.steps_per_epoch,
                "global_batch": self.global_batch,
                "samples_seen": step * self.global_batch,
            },
            "rng": [int(v) for v in _host(rng).reshape(-1)],
            "rng_impl": str(jax.random.key_impl(rng)),
            "dino": self.args.dino,
            "init": self.args.init,
            "vgg": self.args.vgg,
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def save(self, step: int) -> pathlib.Path | None:
        """Checkpoint the current state (process 0 writes; every process waits for it)."""
        import jax
        from jax.experimental import multihost_utils

        from train import step as step_lib

        path = None
        if self.is_main:
            params = step_lib.model_params(self.state.params, self.state.frozen)
            path = save_checkpoint(self.run_dir, params, self.state.opt_state, self._meta(step))
            _prune(self.run_dir, self.args.keep)
        if jax.process_count() > 1:
            multihost_utils.sync_global_devices(f"checkpoint {step}")
        return path

    def log(self, record: dict) -> None:
        """Append one JSON line to RUN/metrics.jsonl (process 0)."""
        if self.is_main:
            with open(self.run_dir / METRICS_FILE, "a") as file:
                file.write(json.dumps(record, sort_keys=True) + "\n")

    def evaluate(self) -> dict[str, float]:
        """Masked PSNR (DESIGN §8) of the five maps on the first --eval-samples held-out samples."""
        import numpy as np

        from train import evaluate, losses, step

        predict = step.make_predict(self.model_config, self.mesh)
        scores: dict[str, list[float]] = {name: [] for name in losses.MAP_NAMES}
        wanted = min(self.args.eval_samples, len(self.test_set))
        batches = self.test_set.batches(
            self.local_batch, seed=0, drop_last=False, prefetch=0, shard=self.shard
        )
        seen = 0
        try:
            for batch in batches:
                if seen >= wanted:
                    break
                sharded = step.shard_batch(batch, self.mesh, self.model_config)
                inputs = {k: v for k, v in sharded.items() if k not in losses.MAP_NAMES}
                maps = predict(self.state.params, self.state.frozen, inputs)
                maps = {k: _gather(v) for k, v in maps.items()}
                truth = {k: _gather(sharded[k]) for k in (*losses.MAP_NAMES, "mask")}
                valid = _gather_valid(batch["valid"], self.mesh)
                for b in range(truth["mask"].shape[0]):
                    if seen >= wanted or not valid[b] or not truth["mask"][b].any():
                        continue
                    for name in losses.MAP_NAMES:
                        psnr = evaluate.masked_psnr(truth[name][b], maps[name][b], truth["mask"][b])
                        scores[name].append(psnr)
                    seen += 1
        finally:
            batches.close()
        result = {f"psnr_{k}": float(np.mean(v)) for k, v in scores.items() if v}
        if result:
            result["psnr_material"] = float(np.mean(list(result.values())))
        return result

    def train(self) -> int:
        """Run to --steps / --epochs; returns 0, 1 (non-finite loss) or 130 (Ctrl-C)."""
        import jax
        import numpy as np
        from tqdm import tqdm

        from train import data, step

        self.run_dir.mkdir(parents=True, exist_ok=True)
        start = int(_host(self.state.step))
        if start >= self.total_steps:
            if self.is_main:
                print(f"nothing to do: already at step {start} of {self.total_steps}")
            return 0
        batches = data.iterate(
            self.train_set,
            self.local_batch,
            self.args.seed,
            start // self.steps_per_epoch,
            start % self.steps_per_epoch,
            shard=self.shard,
        )
        bar = tqdm(
            total=self.total_steps,
            initial=start,
            unit="step",
            disable=self.args.no_progress or not self.is_main,
            dynamic_ncols=True,
        )
        current = start
        last_saved = start if latest_checkpoint(self.run_dir) is not None else None
        window_start, window_steps = time.perf_counter(), 0
        try:
            with _StopRequest() as stop:
                for epoch, position, batch in batches:
                    if current >= self.total_steps:
                        break
                    sharded = step.shard_batch(batch, self.mesh, self.model_config)
                    self.state, metrics = self.train_step(self.state, sharded)
                    loss = float(_host(metrics["loss"]))
                    current += 1
                    window_steps += 1
                    if not math.isfinite(loss):
                        kept = latest_checkpoint(self.run_dir)
                        print(
                            f"error: loss is {loss} at step {current} (epoch {epoch}, batch "
                            f"{position}); stopping. Last good checkpoint: {kept or 'none'}",
                            file=sys.stderr,
                        )
                        return 1
                    elapsed = time.perf_counter() - window_start
                    images_per_s = window_steps * self.global_batch / max(elapsed, 1e-9)
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss:.4f}", img_s=f"{images_per_s:.2f}")
                    if current % self.args.log_every == 0 or current == self.total_steps:
                        record = {k: float(np.asarray(_host(v))) for k, v in metrics.items()}
                        record.update(
                            step=current, epoch=epoch, images_per_s=images_per_s, time=time.time()
                        )
                        self.log(record)
                        window_start, window_steps = time.perf_counter(), 0
                    if current % self.args.checkpoint_every == 0 or current == self.total_steps:
                        self.save(current)
                        last_saved = current
                    if self.test_set is not None and (
                        current % self.args.eval_every == 0 or current == self.total_steps
                    ):
                        self.log({"step": current, "eval": self.evaluate()})
                    if stop.requested:
                        if last_saved != current:
                            self.save(current)
                        saved = latest_checkpoint(self.run_dir)
                        print(f"interrupted: saved step {current} to {saved}", file=sys.stderr)
                        return 130
        finally:
            bar.close()
            batches.close()
        jax.block_until_ready(self.state)
        if self.is_main:
            print(f"done: step {current}, checkpoint {latest_checkpoint(self.run_dir)}")
        return 0


def _gather(array) -> Any:
    """A batch-sharded global array as one host array (all processes' rows)."""
    import numpy as np
    from jax.experimental import multihost_utils

    if array.is_fully_addressable:
        return np.asarray(array)
    return np.asarray(multihost_utils.process_allgather(array, tiled=True))


def _gather_valid(valid, mesh) -> Any:
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    if jax.process_count() == 1:
        return np.asarray(valid)
    return np.asarray(multihost_utils.process_allgather(np.asarray(valid), tiled=True))


def _load_dino(path: str, cfg, template) -> Any:
    """Converted DinoV2 weights for params["dino"], checked against the model's DinoV2 shape."""
    from hafmat_jax import dinov2, weights

    if not cfg.use_dino or "dino" not in template:
        raise InputError(f"--dino {path}: this model configuration has no DinoV2 backbone")
    params, dino_cfg = dinov2.load_converted(path)
    if dino_cfg != cfg.dino:
        raise InputError(f"--dino {path}: holds {dino_cfg}, the model needs {cfg.dino}")
    # Re-read with the model's template: names and shapes must match params["dino"] exactly.
    del params
    return weights.load_params(path, like=template["dino"])
