"""``python -m warpcage`` runs the command line (same as the ``warpcage`` script)."""

import sys

from .cli import main

sys.exit(main())
