"""The CLI reference (docs/cli-reference.md), generated from the argparse parser.

::

    python -m spintrack.filters.cli.reference > docs/cli-reference.md

``tests/test_cli_reference.py`` checks that the committed page equals
:func:`reference_markdown`, so the page cannot drift from the parser. The
help text is formatted at a fixed width (``COLUMNS`` is ignored), so the
output does not depend on the terminal.

>>> text = reference_markdown()
>>> text.startswith("# spintrack command-line reference")
True
>>> "## spintrack solve" in text
True
"""
from __future__ import annotations

import argparse
import os
import sys

WIDTH = 100
# Where the help column of the top-level page starts. Python 3.13's argparse measures the
# sub-command names at their own indent (4), 3.10 and 3.11 at the options' (2), so with
# "simulate-nav" the uncapped column is 18 on 3.13 and 16 before: capped at 16, the page is
# the same on every supported Python (issue 17). The sub-command pages have no such list.
TOP_HELP_POSITION = 16
SUB_HELP_POSITION = 32


def _subparsers(parser: argparse.ArgumentParser) -> dict:
    """Every command's parser, in order (``commands``, which :func:`spintrack.filters.cli.command._parser`
    records as the commands register)."""
    return dict(parser.commands)


def _help(parser: argparse.ArgumentParser, position: int) -> str:
    saved = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(WIDTH)
    try:
        parser.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=WIDTH, max_help_position=position)
        return parser.format_help().rstrip() + "\n"
    finally:
        if saved is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = saved


def reference_markdown() -> str:
    """Markdown for the ``spintrack`` parser and every sub-command, in parser order."""
    from spintrack.filters.cli.command import _parser

    parser = _parser()
    subs = _subparsers(parser)
    lines = ["# spintrack command-line reference", "",
             "Generated from the parser by `python -m spintrack.filters.cli.reference > docs/cli-reference.md`;",
             "do not edit by hand (a test compares this page with the generated text).",
             "Examples and exit statuses: [cli.md](cli.md); formats: [formats.md](formats.md).", "",
             "Commands: " + ", ".join(f"[{name}](#spintrack-{name})" for name in subs) + ".", "",
             "## spintrack", "", "```text", _help(parser, TOP_HELP_POSITION).rstrip(), "```", ""]
    for name, sub in subs.items():
        lines += [f"## spintrack {name}", "", "```text", _help(sub, SUB_HELP_POSITION).rstrip(), "```", ""]
    return "\n".join(lines)


def main() -> int:
    sys.stdout.write(reference_markdown())
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
