"""The `hafmat` command line (DESIGN §9): thin handlers over the layers below.

Each sub-command is a `(add_arguments, run)` pair registered in `COMMANDS`; handlers import their
dependencies lazily so `hafmat --help` starts fast. Error convention: bad input or usage prints one line
starting `error:` and exits 2; an internal fault prints a traceback and exits 1.
"""

from __future__ import annotations

import argparse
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


COMMANDS: list[Command] = [
    ("convert-dinov2", _convert_dinov2_args, _convert_dinov2),
]

HELP = {
    "convert-dinov2": "convert DinoV2 ViT-B/14 safetensors weights (torch hub or HF) for hafmat_jax",
}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hafmat", description="HAFMat in pure JAX: human PBR material estimation.")
    parser.add_argument("--version", action="version", version=f"hafmat_jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, add_arguments, run in COMMANDS:
        p = sub.add_parser(name, help=HELP.get(name), description=HELP.get(name))
        add_arguments(p)
        p.set_defaults(run=run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `hafmat`; returns the exit code (0 ok, 2 bad input, 1 internal fault)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        return int(args.run(args) or 0)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
