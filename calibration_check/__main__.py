"""``python -m calibration_check``: the ``calibration-check`` command line."""

import sys

from .cli import main

sys.exit(main())
