"""``python -m spintrack``: the ``spintrack`` command."""
import sys

from spintrack.filters.cli import main

sys.exit(main())
