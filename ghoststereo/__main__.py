"""``python -m ghoststereo`` = the ``ghoststereo`` console script."""

import sys

from ghoststereo.cli import main

if __name__ == "__main__":
    sys.exit(main())
