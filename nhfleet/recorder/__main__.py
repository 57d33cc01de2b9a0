"""``python -m nhfleet.recorder``: the recorder process (:func:`nhfleet.recorder.main`)."""

import sys

from nhfleet.recorder.process import main

sys.exit(main())
