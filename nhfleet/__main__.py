"""``python -m nhfleet``: the same as the ``nhfleet`` console script."""

# before anything else is imported: a Ctrl-C from here on waits for the import it falls in
# (nhfleet.cli does the same for the console script, which imports it first)
from nhfleet.interrupt import quiet_imports

quiet_imports()

import sys  # noqa: E402

from nhfleet.cli import main  # noqa: E402

sys.exit(main())
