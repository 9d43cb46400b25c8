"""docs/cli-reference.md is generated from the parser and must not drift
(regenerate: ``python -m spintrack.filters.cli.reference > docs/cli-reference.md``)."""
import subprocess
import sys
from pathlib import Path

from spintrack.filters.cli.reference import reference_markdown

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli-reference.md"


def test_committed_reference_equals_generated():
    committed = DOC.read_text(encoding="utf-8")
    generated = reference_markdown()
    assert committed == generated, ("docs/cli-reference.md differs from the parser; regenerate with "
                                    "python -m spintrack.filters.cli.reference > docs/cli-reference.md")


def test_reference_lists_every_command_and_option():
    from spintrack.filters.cli.command import _parser
    from spintrack.filters.cli.reference import _subparsers

    text = reference_markdown()
    subs = _subparsers(_parser())
    for name, sub in subs.items():
        assert f"## spintrack {name}\n" in text
        for action in sub._actions:
            for flag in action.option_strings:
                assert flag in text, f"{name} {flag} missing"


def test_module_entry_point_writes_the_page():
    out = subprocess.run([sys.executable, "-m", "spintrack.filters.cli.reference"], capture_output=True, text=True, check=True,
                         env={"COLUMNS": "40", "PATH": "/usr/bin:/bin"})
    assert out.stdout == reference_markdown()
