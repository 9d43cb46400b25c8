"""The ``spintrack`` command: the parser (:mod:`.command`) and one module per command."""
from spintrack.filters.cli.command import main

__all__ = ["main"]
