"""Progress display (rich) for stages that take more than a second."""
from __future__ import annotations

import contextlib
import sys


@contextlib.contextmanager
def stage(label: str, total: int | None = None, quiet: bool = False):
    """Show a rich progress bar on standard error while the block runs.

    Yields ``advance(n=1)``. ``quiet`` shows nothing. Nothing is drawn when standard error is not a
    terminal except one line when the stage ends, so logs stay readable.
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(file=sys.stderr)
    if quiet:
        yield lambda n=1: None
        return
    if not console.is_terminal:
        import time

        started = time.perf_counter()
        yield lambda n=1: None
        console.print(f"{label}: done in {time.perf_counter() - started:.1f} s", highlight=False)
        return
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task(label, total=total)
        yield lambda n=1: progress.advance(task, n)
