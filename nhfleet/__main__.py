"""``python -m nhfleet``: the same as the ``nhfleet`` console script."""

import sys

from nhfleet.cli import main

sys.exit(main())
