"""``python -m pipeline``: the same entry point as the ``camnet`` script."""

import sys

from pipeline.cli.main import main

# Guarded: the two-view stage's worker processes import this module as __mp_main__.
if __name__ == "__main__":
    sys.exit(main())
