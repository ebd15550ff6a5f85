"""``python -m pipeline``: the same entry point as the ``camnet`` script."""

import sys

from pipeline.cli.main import main

sys.exit(main())
