"""`hafmat synth` flags and handler, as `train/cli.py` loads them today (`_delegate`).

Issue 11 moves every argparse definition into `train/cli.py`; when it owns the synth flags, this
module goes. It only translates flags into `generate` / `preview_sheet` keywords.
"""

from __future__ import annotations

import argparse

from train.synth.generator import TEST_FRACTION, generate
from train.synth.preview import preview_sheet


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `hafmat synth`."""
    parser.add_argument("out", metavar="OUT", help="dataset folder to write (new or empty)")
    parser.add_argument("--subjects", type=int, default=8, help="number of subjects (default 8)")
    parser.add_argument("--views", type=int, default=2, help="views per subject (default 2)")
    parser.add_argument(
        "--resolution", type=int, default=256, help="image size, a multiple of 128 (default 256)"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--test-fraction",
        type=float,
        default=TEST_FRACTION,
        help=f"fraction of subjects in the test split, in (0, 1) (default {TEST_FRACTION})",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace a dataset already in OUT")
    parser.add_argument("--preview", metavar="PNG", help="also write a contact sheet of samples")


def run(args: argparse.Namespace) -> int:
    """Handler of `hafmat synth`: writes the dataset (and the preview) and says where."""
    out = generate(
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
        print(f"wrote {preview_sheet(out, args.preview)}")
    return 0
