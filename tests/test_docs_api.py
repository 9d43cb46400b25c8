"""docs/api.md runs as printed (issue 17: docs that cannot drift).

The page's ```python blocks are run in order in one namespace, in a temporary working directory; what each
prints is compared with the ```output block right after it: text and integers exactly, floats within a
relative 1e-6 or the tolerance in the output fence (```output rel=1e-4). The reference is the page itself,
whose numbers are checked there against the seeded simulation's truth (errors in sigmas, labels that
disagree with the truth).
"""
from __future__ import annotations

import contextlib
import io
import math
import re
from pathlib import Path

import pytest

PAGE = Path(__file__).resolve().parents[1] / "docs" / "api.md"
FENCE = re.compile(r"^```python\n(.*?)^```\n\s*^```output([^\n]*)\n(.*?)^```\n", re.S | re.M)
NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
DEFAULT_REL = 1e-6


def page_blocks(text: str) -> list:
    """``[(code, expected output, relative tolerance)]`` in page order; every ```python block must have one."""
    blocks = [(m.group(1), m.group(3), float(dict(kv.split("=") for kv in m.group(2).split()).get("rel", DEFAULT_REL)))
              for m in FENCE.finditer(text)]
    assert len(blocks) == len(re.findall(r"^```python$", text, re.M)), "a ```python block without its ```output"
    return blocks


def mismatch(actual: str, expected: str, rel: float) -> str | None:
    """Why ``actual`` does not match ``expected`` (None if it does)."""
    a_lines, e_lines = actual.rstrip("\n").split("\n"), expected.rstrip("\n").split("\n")
    if len(a_lines) != len(e_lines):
        return f"{len(a_lines)} lines printed, {len(e_lines)} on the page"
    for a, e in zip(a_lines, e_lines):
        a_num, e_num = NUMBER.findall(a), NUMBER.findall(e)
        if NUMBER.sub("#", a).rstrip() != NUMBER.sub("#", e).rstrip() or len(a_num) != len(e_num):
            return f"printed {a!r}, page {e!r}"
        for x, y in zip(a_num, e_num):
            is_float = any(c in y for c in ".eE")
            if not is_float:
                ok = x == y
            else:
                ok = math.isclose(float(x), float(y), rel_tol=rel, abs_tol=0.0) or float(x) == float(y)
            if not ok:
                return f"printed {a!r}, page {e!r}: {x} != {y} (rel {rel:g})"
    return None


def run_page(text: str, workdir: Path) -> list:
    """Run the page's blocks; ``[(block number, reason)]`` of the outputs that differ from the page."""
    import os

    namespace: dict = {"__name__": "docs_api"}
    problems = []
    old = os.getcwd()
    os.chdir(workdir)
    try:
        for n, (code, expected, rel) in enumerate(page_blocks(text), 1):
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                exec(compile(code, f"docs/api.md block {n}", "exec"), namespace)
            why = mismatch(out.getvalue(), expected, rel)
            if why:
                problems.append((n, why))
    finally:
        os.chdir(old)
    return problems


def test_mismatch_rules():
    assert mismatch("a 1 b 2.5000\n", "a 1 b 2.5\n", 1e-6) is None
    assert mismatch("a 2 b 2.5\n", "a 1 b 2.5\n", 1e-6)                 # integers exactly
    assert mismatch("x 2.5001\n", "x 2.5\n", 1e-6)                       # floats to 1e-6
    assert mismatch("x 2.5001\n", "x 2.5\n", 1e-4) is None               # or the fence's tolerance
    assert mismatch("ok True\n", "ok False\n", 1e-6)                     # text exactly
    assert mismatch("x 1\ny 2\n", "x 1\n", 1e-6)                         # line count


@pytest.mark.parametrize("page", ["model.md", "explorer11.md", "probe-navigation.md"])
def test_other_pages_python_runs_as_printed(page, tmp_path):
    """The ```python blocks (with their ```output) of the other pages; their console blocks run in
    tests/test_docs_transcripts.py."""
    text = (PAGE.parent / page).read_text(encoding="utf-8")
    assert page_blocks(text)
    assert run_page(text, tmp_path) == []


def test_api_page_runs_as_printed(tmp_path):
    text = PAGE.read_text(encoding="utf-8")
    assert len(page_blocks(text)) >= 10
    assert run_page(text, tmp_path) == []
    assert (tmp_path / "solution.json").is_file() and (tmp_path / "attitude.aem").is_file()


SKETCH = re.compile(r"^```python sketch\n(.*?)^```\n", re.S | re.M)


def sketch_problems(code: str) -> list:
    """Names in an API sketch (```python sketch: signatures on undefined inputs, not run) that do not
    exist: its imports must import, and every ``MODULE.name`` used on an imported module must be there."""
    import importlib

    problems, modules = [], {}
    for line in code.splitlines():
        m = re.match(r"\s*from ([\w.]+) import (.+?)(?:\s+#.*)?$", line)
        if not m:
            continue
        module = importlib.import_module(m.group(1))
        for item in m.group(2).split(","):
            name, _, alias = item.strip().partition(" as ")
            obj = getattr(module, name, None)
            if obj is None:
                try:
                    obj = importlib.import_module(f"{m.group(1)}.{name}")
                except ImportError:
                    problems.append(f"{m.group(1)} has no {name}")
                    continue
            modules[alias or name] = obj
    for alias, obj in modules.items():
        if isinstance(obj, type(re)):
            for attr in re.findall(rf"\b{re.escape(alias)}\.(\w+)", code):
                if not hasattr(obj, attr):
                    problems.append(f"{obj.__name__} has no {attr}")
    return problems


def test_sketch_rules():
    assert sketch_problems("from spintrack.filters.io import tape as T\nT.write_tape\n") == []
    assert sketch_problems("from spintrack.filters.io import tape as T\nT.no_such_call(x)\n") == \
        ["spintrack.filters.io.tape has no no_such_call"]


@pytest.mark.parametrize("page", sorted(p.name for p in PAGE.parent.glob("*.md") if SKETCH.search(p.read_text())))
def test_api_sketches_name_what_exists(page):
    for code in SKETCH.findall((PAGE.parent / page).read_text(encoding="utf-8")):
        assert sketch_problems(code) == []
