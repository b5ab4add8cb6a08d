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


def _convert_dinov2_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="DinoV2 ViT-B/14 weights (.safetensors, torch hub or HF names)")
    p.add_argument("output", help="converted params (.safetensors, hafmat_jax names)")


def _convert_dinov2(args: argparse.Namespace) -> int:
    from hafmat_jax import dinov2

    dinov2.convert_file(args.input, args.output)
    print(f"wrote {args.output}")
    return 0


def _convert_vgg_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="torchvision vgg16 state dict (.safetensors)")
    p.add_argument("output", help="converted VGG16 feature params (.safetensors)")


def _convert_vgg(args: argparse.Namespace) -> int:
    from train import vgg

    vgg.convert_file(args.input, args.output)
    print(f"wrote {args.output}")
    return 0


def _delegate(module: str) -> tuple[Callable, Callable]:
    """A sub-command whose flags and handler live in `module` (`add_arguments(p)`, `run(args)`)."""

    def add_arguments(p: argparse.ArgumentParser) -> None:
        importlib.import_module(module).add_arguments(p)

    def run(args: argparse.Namespace) -> int:
        return importlib.import_module(module).run(args)

    return add_arguments, run


COMMANDS: list[Command] = [
    ("synth", *_delegate("train.synth")),
    ("train", *_delegate("train.loop")),
    ("convert-dinov2", _convert_dinov2_args, _convert_dinov2),
    ("convert-vgg", _convert_vgg_args, _convert_vgg),
]

HELP = {
    "synth": "write a synthetic human dataset (DESIGN §6 layout) from the vendored assets",
    "train": "train HAFMat on a dataset (data parallel over local devices)",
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
