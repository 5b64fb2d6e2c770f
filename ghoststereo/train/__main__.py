"""``python -m ghoststereo.train`` = ``ghoststereo train``."""

from ghoststereo._cli_util import exit_with
from ghoststereo.train.cli import main

if __name__ == "__main__":
    exit_with(main)
