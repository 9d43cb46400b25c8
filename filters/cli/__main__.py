"""``python -m spintrack.filters.cli``: the ``spintrack`` command."""
import sys

from spintrack.filters.cli.command import main

sys.exit(main())
