"""The `hafmat` command line (DESIGN §9): thin handlers over the layers below.

Each sub-command is a `(name, add_arguments, run)` triple in `COMMANDS`. Only the chosen command's
flags are built, and handlers import their dependencies lazily, so `hafmat --help` starts fast.
Error convention: bad input or usage prints one line starting `error:` and exits 2; an internal
fault prints a traceback and exits 1.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from hafmat_jax import __version__
from hafmat_jax.errors import InputError


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one `error:` line (exit 2) instead of usage + message."""

    def error(self, message: str):  # type: ignore[override]
        raise InputError(f"{message} (see '{self.prog} --help')")


Command = tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]


def print_warning(message: str) -> None:
    """A warning for the user: one `warning:` line on stderr."""
    print(f"warning: {message}", file=sys.stderr)


def _converter(module: str, input_help: str, output_help: str) -> tuple[Callable, Callable]:
    """A `convert-*` sub-command: IN and OUT paths, handled by `module.convert_file(IN, OUT)`."""

    def add_arguments(p: argparse.ArgumentParser) -> None:
        p.add_argument("input", help=input_help)
        p.add_argument("output", help=output_help)

    def run(args: argparse.Namespace) -> int:
        importlib.import_module(module).convert_file(args.input, args.output)
        print(f"wrote {args.output}")
        return 0

    return add_arguments, run


def _eval_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder (DESIGN §6 layout)")
    p.add_argument("--checkpoint", required=True, help="run folder (or one checkpoint folder)")
    p.add_argument("--split", default="test", help="dataset split (default test)")
    p.add_argument("--json", default=None, help="also write the table as JSON (and CSV beside it)")
    p.add_argument("--batch", type=int, default=1, help="images per forward pass")
    p.add_argument(
        "--refine", type=int, default=0, metavar="N",
        help="also score test-time refined maps (N solver steps under each photo's fitted light)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _eval(args: argparse.Namespace) -> int:
    from train import evaluate, experiments

    if args.batch < 1 or args.refine < 0:
        raise InputError("--batch must be >= 1 and --refine >= 0")
    params, cfg, meta = experiments.load_model(args.checkpoint)
    name = f"HAFMat {meta.get('preset') or cfg.name}" + (
        f" ({meta['ablation']})" if meta.get("ablation") else ""
    )
    rows = {}
    for steps in (0, args.refine) if args.refine else (0,):
        label = name if not steps else f"{name} + refine {steps}"
        rows[label] = experiments.evaluate_model(
            params, cfg, args.data, args.split, batch_size=args.batch,
            progress=not args.no_progress, refine_steps=steps,
        )  # fmt: skip
    print(evaluate.format_table(rows, f"Table 1 ({args.data}, {args.split})"))
    if args.json:
        print("wrote " + ", ".join(evaluate.write_results(args.json, rows)))
    return 0


def _ablate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder (DESIGN §6 layout)")
    p.add_argument("--out", required=True, help="folder for one run per config")
    p.add_argument("--steps", type=int, default=1000, help="training steps per config")
    p.add_argument("--preset", default="small", help="model preset (default small)")
    p.add_argument("--seed", type=int, default=0, help="the same seed for every config")
    p.add_argument("--json", default=None, help="also write Table 2 as JSON (and CSV)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _ablate(args: argparse.Namespace) -> int:
    from train import evaluate, experiments

    if args.steps < 1:
        raise InputError(f"--steps must be >= 1, got {args.steps}")
    rows = experiments.ablate(
        args.data, args.out, steps=args.steps, preset=args.preset, seed=args.seed,
        progress=not args.no_progress,
    )  # fmt: skip
    print(evaluate.format_table(rows, f"Table 2 ({args.preset}, {args.steps} steps)"))
    json_path = args.json or f"{args.out}/table2.json"
    print("wrote " + ", ".join(evaluate.write_results(json_path, rows)))
    return 0


def _predict_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("image", help="a photo (PNG or JPEG, any size)")
    p.add_argument("--checkpoint", required=True, help="run folder (or one checkpoint folder)")
    p.add_argument("--out", required=True, help="folder for the maps, EXRs and the sheet")
    p.add_argument("--mask", default=None, help="foreground mask (else alpha, else whole frame)")
    p.add_argument("--guidance", default=None, help="folder of guidance maps (NAME.png)")
    p.add_argument("--resolution", type=int, default=None, help="model-side size (x128)")
    p.add_argument(
        "--estimate-light", action="store_true",
        help="fit the photo's lighting to the prediction; write light.json/.exr and a re-render",
    )  # fmt: skip
    p.add_argument(
        "--refine", type=int, default=0, metavar="N",
        help="with --estimate-light: N solver steps of test-time map refinement",
    )  # fmt: skip
    p.add_argument("--light-model", default="sh9", choices=("sh9", "dirs"), help="light model")


def _predict(args: argparse.Namespace) -> int:
    from hafmat_jax import predict
    from train import experiments

    params, cfg, _ = experiments.load_model(args.checkpoint)
    image, mask = predict.photo_and_mask(args.image, args.mask, warn=print_warning)
    guidance_maps = predict.load_guidance(args.guidance, cfg, image.shape[:2])
    maps = predict.predict_photo(params, cfg, image, mask, guidance_maps, args.resolution)
    if args.refine < 0:
        raise InputError(f"--refine must be >= 0, got {args.refine}")
    if args.refine and not args.estimate_light:
        raise InputError("--refine needs --estimate-light (it refines under the estimated light)")
    written = predict.write_prediction(args.out, image, mask, maps)
    print(f"wrote {len(written)} files to {args.out} (sheet: {args.out}/sheet.png)")
    if args.estimate_light:
        report = predict.estimate_light_and_refine(
            args.out, image, mask, maps, refine_steps=args.refine, model=args.light_model
        )
        if not report["success"]:
            print_warning(f"light fit did not converge: {report['message']}")
        print(f"self-consistency PSNR (re-render vs photo): {report['psnr']:.2f} dB")
        if report["psnr_refined"] is not None:
            print(
                f"after {args.refine} refinement steps: {report['psnr_before_refinement']:.2f} dB "
                f"-> {report['psnr_refined']:.2f} dB (maps in {args.out}/refined)"
            )
        print(f"wrote {args.out}/light.json, {args.out}/light.exr, {args.out}/rerender.png")
    return 0


def _relight_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("materials", metavar="MATERIALS_DIR", help="maps as predict or a dataset writes")
    p.add_argument("--out", required=True, help="output PNG (an EXR of the same name is written)")
    light = p.add_mutually_exclusive_group(required=True)
    light.add_argument("--envmap", default=None, help="equirect environment map (.exr)")
    light.add_argument("--point", action="store_true", help="the Table 1 point light")
    p.add_argument("--yaw", type=float, default=0.0, help="environment rotation, degrees")
    p.add_argument("--exposure", type=float, default=1.0, help="environment radiance scale")
    p.add_argument("--samples", type=int, default=1024, help="environment light samples")
    p.add_argument("--turntable", type=int, default=0, help="write N frames turning the envmap")


def _relight(args: argparse.Namespace) -> int:
    from hafmat_jax import predict
    from hafmat_jax.relight import relight_files

    if args.turntable < 0 or args.samples < 1:
        raise InputError("--turntable must be >= 0 and --samples >= 1")
    if args.turntable and args.point:
        raise InputError("--turntable turns an --envmap; it has no meaning with --point")
    maps, mask = predict.read_material_maps(args.materials)
    written = relight_files(
        predict.materials_of({k: v[None] for k, v in maps.items()}), mask, args.out,
        envmap=args.envmap, yaw=args.yaw, exposure=args.exposure, samples=args.samples,
        turntable=args.turntable,
    )  # fmt: skip
    print(f"wrote {written[0]}" + (f" and {len(written) - 1} more" if len(written) > 1 else ""))
    return 0


def _delegate(module: str) -> tuple[Callable, Callable]:
    """A sub-command whose flags and handler live in `module` (`add_arguments(p)`, `run(args)`)."""

    def add_arguments(p: argparse.ArgumentParser) -> None:
        importlib.import_module(module).add_arguments(p)

    def run(args: argparse.Namespace) -> int:
        return importlib.import_module(module).run(args)

    return add_arguments, run


COMMANDS: list[Command] = [
    ("demo", *_delegate("train.demo")),
    ("synth", *_delegate("train.synth")),
    ("train", *_delegate("train.loop")),
    ("eval", _eval_args, _eval),
    ("ablate", _ablate_args, _ablate),
    ("predict", _predict_args, _predict),
    ("relight", _relight_args, _relight),
    (
        "convert-dinov2",
        *_converter(
            "hafmat_jax.dinov2",
            "DinoV2 ViT-B/14 weights (.safetensors, torch hub or HF names)",
            "converted params (.safetensors, hafmat_jax names)",
        ),
    ),
    (
        "convert-vgg",
        *_converter(
            "train.vgg",
            "torchvision vgg16 state dict (.safetensors)",
            "converted VGG16 feature params (.safetensors)",
        ),
    ),
]

HELP = {
    "demo": "the whole pipeline on a small synthetic set and a real photo, in a few minutes",
    "synth": "write a synthetic human dataset (DESIGN §6 layout) from the vendored assets",
    "train": "train HAFMat on a dataset (data parallel over local devices)",
    "eval": "print Table 1 (masked PSNR of maps and relit images) of a checkpoint",
    "ablate": "train the full config and the six ablations, print Table 2",
    "predict": "estimate the five material maps of a photo",
    "relight": "render material maps under an environment map or the point light",
    "convert-dinov2": "convert DinoV2 ViT-B/14 safetensors weights (torch hub or HF names)",
    "convert-vgg": "convert torchvision VGG16 safetensors weights for the perceptual loss",
}


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser; only the `selected` sub-command's flags are built (others are listed by name)."""
    parser = _Parser(prog="hafmat", description="HAFMat in pure JAX: human material estimation.")
    parser.add_argument("--version", action="version", version=f"hafmat_jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, add_arguments, run in COMMANDS:
        p = sub.add_parser(name, help=HELP.get(name), description=HELP.get(name))
        if name == selected:
            add_arguments(p)
        p.set_defaults(run=run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `hafmat`; returns the exit code (0 ok, 2 bad input, 1 internal fault)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    try:
        parser = build_parser(selected)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        return int(args.run(args) or 0)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as e:
        # A path the user gave that the OS refused: still bad input, still one line.
        print(f"error: {e.filename}: {e.strerror}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
