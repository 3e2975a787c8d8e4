"""``python -m fleet.cli``: the ``fleet`` command, as the launcher starts its children."""

import sys

from fleet.cli.main import main

sys.exit(main())
