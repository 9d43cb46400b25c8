"""The worked examples in the docstrings (doctest), run under the installed import names.

Each module of ``spintrack`` whose source holds an example is imported by its name
(``spintrack.filters.io.tape``, not by file path, so nothing is imported twice) and its examples
run; an example's expected output is the reference.
"""
from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"spintrack": ROOT / "spintrack", "spintrack.filters": ROOT / "filters", "spintrack.models": ROOT / "models"}


def _with_examples() -> list[str]:
    names = []
    for prefix, folder in FOLDERS.items():
        for path in sorted(folder.rglob("*.py")):
            if path.name == "__main__.py" or ">>>" not in path.read_text():
                continue
            parts = [p for p in path.relative_to(folder).with_suffix("").parts if p != "__init__"]
            names.append(".".join([prefix, *parts]))
    return names


MODULES = _with_examples()


def test_examples_were_found():
    assert len(MODULES) >= 20, MODULES


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, verbose=False)
    assert result.attempted > 0, f"{name}: '>>>' in the source but no example collected"
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} examples failed (output above)"
