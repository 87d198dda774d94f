"""``python -m sweep.cli``: the ``sweep`` command (services and tests start their subprocesses this way)."""

import sys

from sweep.cli import main

sys.exit(main())
