"""``python -m rl4eng.report``: see :mod:`rl4eng.report.cli`."""

import sys

from rl4eng.report.cli import main

sys.exit(main())
