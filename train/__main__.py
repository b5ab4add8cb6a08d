"""`python -m train ...` is `hafmat train ...`."""

import sys

from train.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
