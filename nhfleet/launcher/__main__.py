"""``python -m nhfleet.launcher``: ``nhfleet run`` (:func:`nhfleet.launcher.main`)."""

import sys

from nhfleet.launcher.command import main

sys.exit(main())
