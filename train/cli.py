"""The `hafmat` command line (README.md, "Commands"): every argparse definition, thin handlers over
the layers.

Each sub-command is a `(name, add_arguments, run)` triple in `COMMANDS`. Only the chosen command's
flags are built, and handlers import what they call when they run, so `hafmat --help` starts fast.
`hafmat train` turns its flags into a `train.TrainConfig` (`train_config`) and calls `train.run`,
the same entry point `ablate`, `demo` and Python users call. Nothing imports this module except
the console entry point and `python -m train`.

Error convention: bad input or usage prints one line starting `error:` and exits 2; an internal
fault prints a traceback and exits 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable, Sequence

from hafmat_jax import __version__
from hafmat_jax.errors import InputError
from train.training.config import PAPER_EPOCHS, SCHEDULES, TrainConfig


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one `error:` line (exit 2) instead of usage + message."""

    def error(self, message: str):  # type: ignore[override]
        raise InputError(f"{message} (see '{self.prog} --help')")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each flag's help ends with its default, except flags that are off or unset by default."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        # `is`, not `in (None, False)`: 0 == False, and a default of 0 is worth showing.
        if action.default is None or action.default is False or action.required:
            return action.help
        return super()._get_help_string(action)


def _count(low: int) -> Callable[[str], int]:
    """An argparse type: an integer >= `low` (a bad one is an `error:` line naming the flag)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value}")
        return value

    return parse


_POSITIVE = _count(1)
_NON_NEGATIVE = _count(0)


Command = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]

#: `hafmat train`'s defaults are TrainConfig's (one definition).
_TRAIN_DEFAULTS = {field.name: field.default for field in dataclasses.fields(TrainConfig)}


# --- demo, synth, train ---------------------------------------------------------------------------


def _demo_args(p: argparse.ArgumentParser) -> None:
    from train.demo import DEFAULTS

    p.add_argument("--out", default="demo_out", help="output folder")
    p.add_argument("--steps", type=_POSITIVE, default=DEFAULTS["steps"], help="training steps")
    p.add_argument("--subjects", type=_POSITIVE, default=DEFAULTS["subjects"], help="subjects")
    p.add_argument("--views", type=_POSITIVE, default=DEFAULTS["views"], help="views per subject")
    p.add_argument(
        "--resolution", type=_POSITIVE, default=DEFAULTS["resolution"], help="image size (x128)"
    )
    p.add_argument("--seed", type=_NON_NEGATIVE, default=DEFAULTS["seed"], help="random seed")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _demo(args: argparse.Namespace) -> int:
    from train import demo

    demo.demo(
        args.out,
        steps=args.steps,
        subjects=args.subjects,
        views=args.views,
        resolution=args.resolution,
        seed=args.seed,
        progress=not args.no_progress,
    )
    return 0


def _synth_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", metavar="OUT", help="dataset folder to write (new or empty)")
    p.add_argument("--subjects", type=_POSITIVE, default=8, help="number of subjects")
    p.add_argument("--views", type=_POSITIVE, default=2, help="views per subject")
    p.add_argument(
        "--resolution", type=_POSITIVE, default=256, help="image size (a multiple of 128)"
    )
    p.add_argument("--seed", type=_NON_NEGATIVE, default=0, help="random seed")
    p.add_argument(
        "--test-fraction",
        type=float,
        default=0.25,
        metavar="F",
        help="fraction of the subjects held out as the test split",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a dataset in OUT (else OUT must be new or empty)",
    )
    p.add_argument("--preview", metavar="PNG", help="also write a contact sheet of samples")
    p.add_argument(
        "--preview-count",
        type=_POSITIVE,
        default=4,
        metavar="N",
        help="samples on the --preview sheet",
    )
    p.add_argument(
        "--preview-split",
        default="train",
        choices=("train", "test"),
        help="split the --preview samples come from",
    )


def _synth(args: argparse.Namespace) -> int:
    from train import synth

    out = synth.generate(
        args.out,
        subjects=args.subjects,
        views=args.views,
        resolution=args.resolution,
        seed=args.seed,
        test_fraction=args.test_fraction,
        overwrite=args.overwrite,
    )
    print(f"wrote {args.subjects * args.views} samples to {out}")
    if args.preview:
        sheet = synth.preview_sheet(
            out, args.preview, count=args.preview_count, split=args.preview_split
        )
        print(f"wrote {sheet}")
    return 0


def _train_args(p: argparse.ArgumentParser | _TrainFlags) -> None:
    """The `hafmat train` flags (README.md "Commands" and the training extras): one per TrainConfig
    field."""
    d = _TRAIN_DEFAULTS
    p.add_argument("--data", required=True, help="dataset folder (layout: docs/data.md)")
    p.add_argument("--out", required=True, help="run folder for checkpoints and logs")
    p.add_argument("--preset", default=d["preset"], help="model preset: paper, small or tiny")
    p.add_argument(
        "--ablation",
        default=d["ablation"],
        help="a Table 2 ablation: wo_guid, wo_pguid, wo_maffm, wo_dino, wo_hm or wo_afhr; or "
        "eq8_residual, wo_mprior (rows beyond the paper)",
    )
    length = p.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, default=d["steps"], help="total optimiser steps")
    length.add_argument(
        "--epochs",
        type=int,
        default=d["epochs"],
        help=f"total epochs (neither --steps nor --epochs: {PAPER_EPOCHS} epochs)",
    )
    p.add_argument(
        "--devices",
        type=int,
        default=d["devices"],
        help="devices per process (default: all local devices)",
    )
    p.add_argument(
        "--batch-per-device", type=int, default=d["batch_per_device"], help="samples per device"
    )
    p.add_argument("--seed", type=int, default=d["seed"], help="init, data order and loss seed")
    p.add_argument("--resume", action="store_true", help="continue from RUN's latest checkpoint")
    p.add_argument("--lr", type=float, default=d["lr"], help="AdamW learning rate")
    p.add_argument(
        "--weight-decay", type=float, default=d["weight_decay"], help="AdamW weight decay"
    )
    p.add_argument(
        "--schedule",
        default=d["schedule"],
        choices=SCHEDULES,
        help="learning-rate schedule: constant (paper) or cosine (to lr/10 at the last step)",
    )
    p.add_argument(
        "--warmup", type=int, default=d["warmup"], help="steps of linear lr warm-up (0: none)"
    )
    p.add_argument(
        "--prior-head",
        default=d["prior_head"],
        help="paper (the paper's heads) or residual: a correction on a blend of the priors "
        "(a deviation from the paper, docs/model.md)",
    )
    p.add_argument("--remat", action="store_true", help="rematerialise per block (less memory)")
    p.add_argument("--dino", default=d["dino"], help="converted DinoV2 weights (.safetensors)")
    p.add_argument(
        "--init",
        default=d["init"],
        help="start from these model params (a checkpoint's params file)",
    )
    p.add_argument(
        "--vgg",
        default=d["vgg"],
        help="converted VGG16 weights (hafmat convert-vgg); without them: no VGG term",
    )
    p.add_argument(
        "--relit-lights",
        type=int,
        default=d["relit_lights"],
        help="M of eq. 11: rig lights of L_relit",
    )
    p.add_argument(
        "--vgg-lights", type=int, default=d["vgg_lights"], help="rig lights the VGG term renders"
    )
    p.add_argument(
        "--vgg-weight", type=float, default=d["vgg_weight"], help="weight of the VGG term"
    )
    p.add_argument(
        "--log-every", type=int, default=d["log_every"], help="steps between metrics lines"
    )
    p.add_argument(
        "--checkpoint-every", type=int, default=d["checkpoint_every"], help="steps between saves"
    )
    p.add_argument("--keep", type=int, default=d["keep"], help="checkpoints kept (newest)")
    p.add_argument(
        "--eval-every",
        type=int,
        default=d["eval_every"],
        help="steps between held-out PSNR (0: never)",
    )
    p.add_argument(
        "--eval-samples",
        type=int,
        default=d["eval_samples"],
        help="held-out samples per evaluation",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--coordinator",
        default=d["coordinator"],
        help="multi-host: HOST:PORT of process 0 (jax.distributed)",
    )
    p.add_argument(
        "--num-processes", type=int, default=d["num_processes"], help="multi-host: processes"
    )
    p.add_argument(
        "--process-id", type=int, default=d["process_id"], help="multi-host: this process"
    )


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The TrainConfig of parsed `hafmat train` flags (validated: an InputError names the flag)."""
    values = {
        field.name: getattr(args, field.name)
        for field in dataclasses.fields(TrainConfig)
        if field.name != "progress"
    }
    return TrainConfig(**values, progress=not args.no_progress)


def _train(args: argparse.Namespace) -> int:
    import train

    return train.run(train_config(args)).exit_code


def _check_data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DIR", help="dataset folder (layout: docs/data.md)")
    p.add_argument(
        "--every",
        type=_POSITIVE,
        default=500,
        metavar="N",
        help="without a terminal: a progress line every N files",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar or lines")


def _check_data(args: argparse.Namespace) -> int:
    from train.console import Console
    from train.data import check

    console = Console()
    checked, problems = check.check_dataset(
        args.data, console=console, progress=not args.no_progress, every=args.every
    )
    for problem in problems:
        console.error(problem)
    if problems:
        count = f"{len(problems)} problem{'s' * (len(problems) != 1)}"
        console.say(f"{args.data}: {count} ({checked} files decoded)")
        return 2
    print(f"{args.data}: all {checked} files decode and check out")
    return 0


# --- eval, ablate ---------------------------------------------------------------------------------


def _eval_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder (layout: docs/data.md)")
    p.add_argument(
        "--checkpoint", default=None, help="run folder (or one checkpoint folder) to score"
    )
    p.add_argument(
        "--priors",
        action="store_true",
        help="also print the HM and AFHR prior rows (the dataset's priors scored as predictions) "
        "and their best fixed blend (weights fitted on the train split: no learning)",
    )
    p.add_argument("--split", default="test", help="dataset split")
    p.add_argument("--json", default=None, help="also write the table as JSON (and CSV beside it)")
    p.add_argument("--batch", type=_POSITIVE, default=1, help="images per forward pass")
    p.add_argument(
        "--refine",
        type=_NON_NEGATIVE,
        default=0,
        metavar="N",
        help="also score test-time refined maps (N solver steps under each photo's fitted light)",
    )
    p.add_argument(
        "--figures",
        default=None,
        metavar="DIR",
        help="write DIR/per_sample.csv (every column, one row per view) and sheets of prediction, "
        "ground truth and error for the first --figures-count views",
    )
    p.add_argument(
        "--figures-count", type=_NON_NEGATIVE, default=4, metavar="N", help="views with a sheet"
    )
    _light_steps_arg(p, "with --refine: ")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _eval(args: argparse.Namespace) -> int:
    from train.experiments import evaluate, table1
    from train.experiments.eval_figures import CSV_FILE

    table = table1.table1(
        args.data,
        args.split,
        checkpoint_path=args.checkpoint,
        priors=args.priors,
        batch_size=args.batch,
        refine_steps=args.refine,
        light_steps=args.light_steps,
        figures_dir=args.figures,
        figures_count=args.figures_count,
        progress=not args.no_progress,
    )
    for figures in table.figures:
        print(f"wrote {figures.out_dir / CSV_FILE} and {len(figures.kept)} sheets there")
    print(evaluate.format_table(table.rows, table.title))
    if args.json:
        print(
            "wrote " + ", ".join(evaluate.write_results(args.json, table.rows, meta=table.record))
        )
    return 0


class _TrainFlags:
    """Lets `_train_args` add its flags to another parser, leaving some out or changing them.

    `hafmat ablate` takes `hafmat train`'s flags from their one definition this way.
    """

    def __init__(self, target, leave_out=(), changes=None):
        self.target, self.leave_out, self.changes = target, set(leave_out), changes or {}

    def add_argument(self, *names, **options):
        dest = options.get("dest") or names[0].lstrip("-").replace("-", "_")
        if dest in self.leave_out:
            return None
        return self.target.add_argument(*names, **{**options, **self.changes.get(dest, {})})

    def add_mutually_exclusive_group(self, **options):
        group = self.target.add_mutually_exclusive_group(**options)
        return _TrainFlags(group, self.leave_out, self.changes)


#: `hafmat train` flags `ablate` sets per row itself.
_ABLATE_OWN = ("ablation", "seed", "resume")
_ABLATE_STEPS = 1000


def _ablate_args(p: argparse.ArgumentParser) -> None:
    from train.experiments.study import SPREAD_ROWS, STUDY_ROWS

    _train_args(
        _TrainFlags(
            p,
            leave_out=(*_ABLATE_OWN, "init"),  # --init: one params file cannot fit every row
            changes={
                "out": {"help": "study folder: one run per row and seed (OUT/ROW/seedN)"},
                "steps": {"default": _ABLATE_STEPS, "help": "training steps per config"},
                "epochs": {"help": "total epochs per config (instead of --steps)"},
            },
        )
    )
    p.add_argument(
        "--rows",
        default=",".join(STUDY_ROWS),
        help="comma-separated Table 2 rows (Full is always trained)",
    )
    p.add_argument(
        "--seeds",
        "--seed",
        default=str(_TRAIN_DEFAULTS["seed"]),
        help="comma-separated seeds: every row runs with the first; --seed-rows with all",
    )
    p.add_argument(
        "--seed-rows",
        default=",".join(SPREAD_ROWS),
        help="rows trained with every --seeds seed (their seed spread is reported)",
    )
    p.add_argument(
        "--json", default=None, help="Table 2 as JSON, and CSV (default: OUT/table2.json)"
    )
    p.add_argument(
        "--workers",
        type=_count(1),
        default=None,
        help="ablate processes sharing the rows, each pinned to one CPU core (default: one per "
        "core on a CPU-only machine, 1 with an accelerator)",
    )


def _command_line(command: str, args: argparse.Namespace) -> str:
    """A command line that repeats `args` (every flag that is set), for the study's record."""
    import shlex

    words = ["hafmat", command]
    for name, value in vars(args).items():
        if name in ("command", "run") or value is None or value is False:
            continue
        words.append("--" + name.replace("_", "-"))
        if value is not True:
            words.append(str(value))
    return shlex.join(words)


def _parse_list(text: str, flag: str, kind=str) -> tuple:
    """A comma-separated flag value as a tuple (`kind` converts each item).

    Raises:
        InputError: an empty or unconvertible item, naming the flag.
    """
    items = tuple(item.strip() for item in str(text).split(","))
    if not all(items):
        raise InputError(f"{flag}: empty item in {text!r}")
    try:
        return tuple(kind(item) for item in items)
    except ValueError:
        raise InputError(
            f"{flag}: expected comma-separated {kind.__name__}s, got {text!r}"
        ) from None


def _ablate(args: argparse.Namespace) -> int:
    import shlex

    from train.console import Console
    from train.experiments import study, workers

    console = Console()
    options = {
        field.name: getattr(args, field.name)
        for field in dataclasses.fields(TrainConfig)
        if hasattr(args, field.name) and field.name not in ("data", "out", "steps", "preset")
    }
    steps = None if args.epochs is not None else args.steps
    # Bad flags fail here, before any worker process is started or this one is pinned.
    TrainConfig(data=args.data, out=args.out, steps=steps, preset=args.preset, **options)
    seeds = _parse_list(args.seeds, "--seeds", int)
    names = _parse_list(args.rows, "--rows")
    spread_rows = _parse_list(args.seed_rows, "--seed-rows")
    worker_argv = shlex.split(_command_line("ablate", args))[1:]
    started = workers.start_workers(args.workers, worker_argv, args.out, console)
    json_path = args.json or f"{args.out}/table2.json"
    result = study.ablate(
        args.data,
        args.out,
        steps=steps,
        preset=args.preset,
        seeds=seeds,
        names=names,
        spread_rows=spread_rows,
        progress=not args.no_progress,
        command=_command_line("ablate", args),
        json_path=json_path,
        console=console,
        **options,
    )
    workers.join_workers(started, console)
    print(study.format_study(result))
    print("wrote " + ", ".join(study.write_study(json_path, result)))
    return 0


# --- predict, relight -----------------------------------------------------------------------------


def _light_steps_arg(p: argparse.ArgumentParser, when: str) -> None:
    """--light-steps: the light fit's solver step limit (hafmat_jax.lighting.estimate)."""
    from hafmat_jax.lighting import DEFAULT_MAX_STEPS

    p.add_argument(
        "--light-steps",
        type=_POSITIVE,
        default=DEFAULT_MAX_STEPS,
        metavar="N",
        help=f"{when}most solver steps of the light fit (raise it when the fit does not converge)",
    )


def _light_fit_warning(estimate, light_steps: int) -> str:
    """The `warning:` text of a light fit that did not converge, naming the flag to raise."""
    from hafmat_jax import lighting

    if lighting.ran_out_of_steps(estimate):
        return f"{estimate.message}; try --light-steps {4 * light_steps}"
    return estimate.message


def _predict_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("image", help="a photo (PNG or JPEG, any size)")
    p.add_argument(
        "--checkpoint",
        default=None,
        help="run folder, checkpoint folder or packaged model (default: the model the "
        "repository ships, assets/models/hafmat_small_body)",
    )
    p.add_argument("--out", required=True, help="folder for the maps, EXRs and the sheet")
    p.add_argument(
        "--mask",
        default=None,
        help="foreground mask (default: the photo's alpha, else the person found in the photo; "
        "with --guidance DIR: DIR/mask.png, else the whole frame)",
    )
    p.add_argument(
        "--guidance",
        default="auto",
        metavar="auto|none|DIR",
        help="auto (default): find the person and fit the body to make the mask, P-Nor and "
        "DensePose; DIR: a folder of guidance maps (NAME.png, e.g. a dataset view); none: make "
        "nothing (a model that needs no guidance maps; mediapipe not needed)",
    )
    p.add_argument(
        "--resolution",
        type=_POSITIVE,
        default=None,
        help="model-side size, a multiple of 128 (default: the checkpoint's training size)",
    )
    p.add_argument(
        "--output-size",
        default="model",
        choices=("model", "original"),
        help="size of the written maps: the model's resolution for the photo, or the photo's own "
        "(bilinear upsampling: no detail beyond the model's)",
    )
    p.add_argument(
        "--estimate-light",
        action="store_true",
        help="fit the photo's lighting to the prediction; write light.json/.exr and a re-render",
    )
    p.add_argument(
        "--refine",
        type=_NON_NEGATIVE,
        default=0,
        metavar="N",
        help="with --estimate-light: N solver steps of test-time map refinement",
    )
    p.add_argument("--light-model", default="sh9", choices=("sh9", "dirs"), help="light model")
    _light_steps_arg(p, "with --estimate-light: ")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a previous prediction in OUT (else OUT must be new or empty)",
    )
    p.add_argument(
        "--viewer",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="write OUT/viewer.html, the interactive relighting page (`hafmat view OUT`)",
    )


def _predict(args: argparse.Namespace) -> int:
    import pathlib
    import time

    from hafmat_jax import interrupts
    from hafmat_jax.predict import PREDICTION_FILE

    started = time.time()

    def note() -> str:  # what a signal leaves: the folder is swapped in whole or not at all
        record = pathlib.Path(args.out) / PREDICTION_FILE
        if record.is_file() and record.stat().st_mtime >= started:
            return f"{args.out} holds the new prediction"
        return f"nothing was written to {args.out}"

    with interrupts.noting(note):
        return _predict_photo(args)


def _predict_photo(args: argparse.Namespace) -> int:
    import pathlib

    from hafmat_jax import guidance, packaged, photo_guidance, predict
    from train.console import Console
    from train.training import checkpoint as checkpoint_lib

    console = Console()
    if args.refine and not args.estimate_light:
        raise InputError("--refine needs --estimate-light (it refines under the estimated light)")
    predict.check_output_folder(args.out, args.overwrite)  # refuse before the slow work
    checkpoint = args.checkpoint or packaged.DEFAULT_MODEL
    params, cfg, meta = checkpoint_lib.load_model(checkpoint)
    print(f"model: {predict.model_note(cfg, checkpoint, default=args.checkpoint is None)}")
    resolution = args.resolution or cfg.resolution
    image, mask = predict.read_photo(args.image, args.mask)
    if args.guidance == "auto":
        photo_guidance.check_components(guidance.components_for(cfg))  # before the slow work
    height, width = image.shape[:2]
    layout = predict.plan_layout(height, width, resolution)
    model_size = predict.model_size(layout)  # what the model sees; written maps default to it
    record = {"model": predict.model_record(checkpoint, meta)}
    mask, guidance_maps, record["guidance"] = _photo_guidance(
        args, cfg, image, mask, model_size, console
    )
    if predict.dino_is_random(cfg, meta):  # said once the inputs are known to be good
        console.warn(predict.DINO_RANDOM_AT_INFERENCE)
    maps = predict.predict_photo(params, cfg, image, mask, guidance_maps, resolution)
    # Guidance is written beside the maps at the model's size (what the model saw).
    guidance_maps = {
        name: predict.resample(array, model_size, order=0) for name, array in guidance_maps.items()
    }
    # Everything runs at the model's resolution; --output-size original resamples at the end.
    small_image, small_mask = predict.at_size(image, mask, model_size)
    light_fit = None
    if args.estimate_light:
        light_fit = predict.fit_light(
            maps,
            small_image,
            small_mask,
            refine_steps=args.refine,
            model=args.light_model,
            light_steps=args.light_steps,
        )
    if args.output_size == "model":
        image, mask = small_image, small_mask  # the full-size photo is not needed any more
    else:
        maps = {name: predict.resample(array, image.shape[:2]) for name, array in maps.items()}
        maps["normal"] = predict.unit_normals(maps["normal"])
        if light_fit is not None and light_fit.refinement is not None:
            refined = predict.refined_maps(maps, light_fit.refinement)
            light_fit = light_fit._replace(refined=refined)
    del small_image, small_mask
    written = predict.write_prediction(
        args.out,
        image,
        mask,
        maps,
        light_fit=light_fit,
        overwrite=args.overwrite,
        layout=layout,
        guidance_maps=guidance_maps,
        record=record,
    )
    print(predict.size_note(layout, maps["normal"].shape[:2]))
    print(f"wrote {len(written)} files to {args.out} (sheet: {args.out}/sheet.png)")
    if args.viewer:
        page, _ = _write_viewer_page(args.out, pathlib.Path(args.out) / "viewer.html")
        print(f"relight it interactively: open {page.resolve().as_uri()}")
    else:
        print(f"relight it interactively: hafmat view {args.out}")
    if light_fit is not None:
        _print_light_report(args, light_fit, console)
    return 0


def _photo_guidance(args: argparse.Namespace, cfg, image, mask, model_size, console):
    """`--guidance`'s mask and maps for the photo, and its record for prediction.json: made from
    the photo (auto), read from a folder, or none (the mask then defaults to the whole frame)."""
    import numpy as np

    from hafmat_jax import guidance, photo_guidance, predict

    if args.guidance == "auto":
        made = photo_guidance.make_guidance(
            image, guidance.components_for(cfg), model_size, mask, name=args.image
        )
        for line in made.notes:
            print(line)
        for line in made.warnings:
            console.warn(line)
        return made.mask, made.maps, {"source": "auto", **made.record}
    folder = None if args.guidance == "none" else args.guidance
    if mask is None and folder is not None:
        mask = predict.guidance_mask(folder, image.shape[:2], model_size)
    if mask is None:
        console.warn(f"{args.image}: no --mask and no alpha channel; the whole frame is the person")
        mask = np.ones((*image.shape[:2], 1), np.float32)
    guidance_maps = predict.load_guidance(folder, cfg, image.shape[:2], model_size)
    return mask, guidance_maps, {"source": str(args.guidance), "components": sorted(guidance_maps)}


def _print_light_report(args: argparse.Namespace, light_fit, console) -> None:
    """How well the fitted light re-renders the photo (and what refinement gained), its files."""
    from hafmat_jax import predict

    report = predict.light_report(light_fit)
    if not report["success"]:
        console.warn(_light_fit_warning(light_fit.estimate, args.light_steps))
    print(f"self-consistency PSNR (re-render vs photo): {report['psnr']:.2f} dB")
    if report["psnr_refined"] is not None:
        print(
            f"after {args.refine} refinement steps: {report['psnr_before_refinement']:.2f} dB "
            f"-> {report['psnr_refined']:.2f} dB (maps in {args.out}/refined)"
        )
    print(f"wrote {args.out}/light.json, {args.out}/light.exr, {args.out}/rerender.png")


def _relight_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("materials", metavar="MATERIALS_DIR", help="maps as predict or a dataset writes")
    p.add_argument("--out", required=True, help="output PNG (an EXR of the same name is written)")
    light = p.add_mutually_exclusive_group(required=True)
    light.add_argument("--envmap", default=None, help="equirect environment map (.exr)")
    light.add_argument("--point", action="store_true", help="the Table 1 point light")
    p.add_argument("--yaw", type=float, default=0.0, help="environment rotation, degrees")
    p.add_argument(
        "--exposure",
        type=float,
        default=1.0,
        help="radiance scale of the environment (or the point light's intensity): the vendored "
        "HDRIs want 2-4, a fitted light.exr 1",
    )
    p.add_argument("--samples", type=_POSITIVE, default=1024, help="environment light samples")
    p.add_argument(
        "--turntable",
        type=_NON_NEGATIVE,
        default=0,
        metavar="N",
        help="write N frames turning the envmap (OUT_NNN.png/.exr), OUT_strip.png and OUT.gif",
    )


def _relight(args: argparse.Namespace) -> int:
    import os

    from train.training import devices

    # One CPU device per core before JAX starts: relight.render_frames splits its tiles between
    # them (one XLA program runs on one core at a time).
    devices.start_jax(len(os.sched_getaffinity(0)))
    from hafmat_jax import predict
    from hafmat_jax.relight import relight_files

    if args.turntable and args.point:
        raise InputError("--turntable turns an --envmap; it has no meaning with --point")
    if not 0 < args.exposure < float("inf"):
        raise InputError(f"--exposure must be a positive number, got {args.exposure}")
    maps, mask = predict.read_material_maps(args.materials)
    written = relight_files(
        predict.materials_of({k: v[None] for k, v in maps.items()}),
        mask,
        args.out,
        envmap=args.envmap,
        yaw=args.yaw,
        exposure=args.exposure,
        samples=args.samples,
        turntable=args.turntable,
    )
    if args.turntable:
        frames = written[: args.turntable]
        print(
            f"wrote {len(frames)} frames {frames[0]} .. {frames[-1].name} (and .exr), the strip "
            f"{written[-2]} and the animation {written[-1]}"
        )
    else:
        print(f"wrote {written[0]} and {written[0].with_suffix('.exr')}")
    return 0


def _plot_args(p: argparse.ArgumentParser) -> None:
    # dest run_dir: `run` is the attribute holding the chosen command.
    p.add_argument("run_dir", metavar="RUN", help="training run folder (holds metrics.jsonl)")
    p.add_argument("--out", default=None, help="the PNG to write (default: RUN/curves.png)")


def _plot(args: argparse.Namespace) -> int:
    from train.experiments import plot

    print(f"wrote {plot.plot_run(args.run_dir, args.out)}")
    return 0


def _fig5_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="run folder (its latest checkpoint)")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="folder for fig5.png and fig5.json")
    p.add_argument("--views", type=_POSITIVE, default=4, help="test views in the figure")
    p.add_argument("--split", default="test", help="dataset split")


def _fig5(args: argparse.Namespace) -> int:
    from train.experiments import fig5

    result = fig5.run(args.checkpoint, args.data, args.out, views=args.views, split=args.split)
    for claim in result["claims"]:
        print(f"{claim['claim']}: per-component {claim['agrees']}, raw w_g {claim['raw_agrees']}")
    print(f"wrote {args.out}/fig5.png, {args.out}/fig5.json")
    return 0


def _results_args(p: argparse.ArgumentParser) -> None:
    from train.experiments.results import STUDIES

    p.add_argument("--results", default="docs/results", help="folder of the study JSON")
    p.add_argument("--out", default="docs/results.md", help="the Markdown page to write")
    p.add_argument(
        "--curves",
        action="append",
        default=None,
        metavar="STUDY=DIR",
        help="first collect every row's held-out PSNR series of study STUDY "
        f"({', '.join(STUDIES)}) from its folder DIR into RESULTS/STUDY/curves.json and draw "
        "RESULTS/STUDY/curves.png",
    )


def _results(args: argparse.Namespace) -> int:
    from train.experiments import results

    studies = []
    for given in args.curves or ():  # every value is checked before anything is written
        name, _, study_dir = given.partition("=")
        if name not in results.STUDIES or not study_dir:
            raise InputError(
                f"--curves {given}: expected STUDY=DIR, STUDY one of {', '.join(results.STUDIES)}"
            )
        studies.append((name, study_dir))
    for name, study_dir in studies:
        print("wrote " + ", ".join(results.write_curves(args.results, name, study_dir)))
    print(f"wrote {results.write_page(args.results, args.out)}")
    return 0


# --- converters -----------------------------------------------------------------------------------


def _convert_args(input_help: str, output_help: str) -> Callable[[argparse.ArgumentParser], None]:
    """The flags of a `convert-*` sub-command: IN and OUT paths."""

    def add_arguments(p: argparse.ArgumentParser) -> None:
        p.add_argument("input", help=input_help)
        p.add_argument("output", help=output_help)

    return add_arguments


def _view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("materials", metavar="MATERIALS_DIR", help="maps as predict or a dataset writes")
    p.add_argument("--out", default=None, help="the HTML page (default MATERIALS_DIR/viewer.html)")
    p.add_argument("--photo", default=None, help="photo beside the maps (default: image.png there)")
    p.add_argument(
        "--samples", type=_POSITIVE, default=None, help="lights per environment (default 128)"
    )


def _write_viewer_page(materials, out, photo=None, samples=None):
    """`hafmat view`'s page for a folder of maps (a dataset view's environments, else those synth
    writes); returns the path written and the note on the page's size, or None."""
    import pathlib

    from hafmat_jax import io, viewer
    from train import synth

    root = viewer.dataset_root(materials)
    if root is None:  # not a dataset view
        environments = synth.relighting_environments(samples)
    else:
        environments = viewer.load_environments(root, samples=samples)
    written = viewer.write_viewer(materials, out, photo=photo, environments=environments)
    header = io.read_header(pathlib.Path(materials) / "normal.png")
    height, width = header.height, header.width
    shown = viewer.page_size(height, width)
    note = None
    if shown != (height, width):
        note = (
            f"the page shows the maps at {shown[0]}x{shown[1]} (the folder's are {height}x{width}; "
            f"a page embeds at most {viewer.MAX_PAGE_SIDE} px a side)"
        )
    return written, note


def _view(args: argparse.Namespace) -> int:
    import pathlib

    if not pathlib.Path(args.materials).is_dir():
        raise InputError(f"{args.materials}: no such folder of material maps")
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.materials) / "viewer.html"
    written, note = _write_viewer_page(args.materials, out, args.photo, args.samples)
    if note:
        print(note)
    print(f"wrote {written}; open it in a browser: {written.resolve().as_uri()}")
    return 0


def _convert_dinov2(args: argparse.Namespace) -> int:
    from hafmat_jax import convert

    convert.convert_file(args.input, args.output)
    print(f"wrote {args.output}")
    return 0


def _convert_vgg(args: argparse.Namespace) -> int:
    from train.training import vgg

    vgg.convert_file(args.input, args.output)
    print(f"wrote {args.output}")
    return 0


COMMANDS: list[Command] = [
    ("demo", _demo_args, _demo),
    ("synth", _synth_args, _synth),
    ("train", _train_args, _train),
    ("check-data", _check_data_args, _check_data),
    ("eval", _eval_args, _eval),
    ("ablate", _ablate_args, _ablate),
    ("plot", _plot_args, _plot),
    ("fig5", _fig5_args, _fig5),
    ("results", _results_args, _results),
    ("predict", _predict_args, _predict),
    ("relight", _relight_args, _relight),
    ("view", _view_args, _view),
    (
        "convert-dinov2",
        _convert_args(
            "DinoV2 ViT-B/14 weights (.safetensors, torch hub or HF names)",
            "converted params (.safetensors, hafmat_jax names)",
        ),
        _convert_dinov2,
    ),
    (
        "convert-vgg",
        _convert_args(
            "torchvision vgg16 state dict (.safetensors)",
            "converted VGG16 feature params (.safetensors)",
        ),
        _convert_vgg,
    ),
]

HELP = {
    "demo": "the whole pipeline on a small synthetic set and a real photo, in a few minutes",
    "synth": "write a synthetic human dataset (layout: docs/data.md) from the vendored assets",
    "train": "train HAFMat on a dataset (data parallel over local devices)",
    "check-data": "decode every file of a dataset and list every problem (before a long run)",
    "eval": "print Table 1 (masked PSNR of maps and relit images) of a checkpoint",
    "ablate": "train Full and the Table 2 ablations (resumable), print Table 2",
    "plot": "draw a run's training curves (loss terms, held-out PSNR) from RUN/metrics.jsonl",
    "fig5": "Fig. 5: a checkpoint's MAFFM fusion weights and the per-component reading",
    "results": "write docs/results.md from the committed study JSON (docs/results/)",
    "predict": "estimate the five material maps of a photo",
    "relight": "render material maps under an environment map or the point light",
    "view": "write an interactive relighting viewer (one offline HTML file)",
    "convert-dinov2": "convert DinoV2 ViT-B/14 safetensors weights (torch hub or HF names)",
    "convert-vgg": "convert torchvision VGG16 safetensors weights for the perceptual loss",
}


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only the `selected` sub-command's flags are built (others are listed by name)."""
    parser = _Parser(prog="hafmat", description="HAFMat in pure JAX: human material estimation.")
    parser.add_argument("--version", action="version", version=f"hafmat_jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, add_arguments, run in COMMANDS:
        p = sub.add_parser(
            name, help=HELP.get(name), description=HELP.get(name), formatter_class=_HelpFormatter
        )
        if name == selected:
            add_arguments(p)
        p.set_defaults(run=run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `hafmat`; returns the exit code (0 ok, 2 bad input, 1 internal fault).

    SIGINT (Ctrl-C) and SIGTERM end the process at once with one `stopped by SIGINT` line (exit
    130 / 143), also while XLA compiles, except in a training loop with a step to save
    (`hafmat_jax.interrupts`, `train.training.stop`).
    """
    from hafmat_jax import interrupts
    from train.console import Console

    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    installed = interrupts.install()
    interrupts.set_command(["hafmat", *argv])
    try:
        parser = build_parser(selected)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        from train.training import devices

        devices.use_compilation_cache(Console().note)
        return int(args.run(args) or 0)
    except InputError as e:
        Console().error(str(e))
        return 2
    except (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as e:
        # A path the user gave that the OS refused: still bad input, still one line.
        Console().error(f"{e.filename}: {e.strerror}")
        return 2
    except KeyboardInterrupt:  # only where the watcher could not be installed (not the main thread)
        Console().error("interrupted")
        return 130
    finally:
        interrupts.set_command(None)
        if installed:
            interrupts.uninstall()


if __name__ == "__main__":
    sys.exit(main())
