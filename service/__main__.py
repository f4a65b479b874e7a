"""``python -m service`` (and ``torchrun -m service``): the ``lognn`` console script."""

import sys

from service.cli import main

if __name__ == "__main__":
    sys.exit(main())
