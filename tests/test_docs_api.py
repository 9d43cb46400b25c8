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


def test_api_page_runs_as_printed(tmp_path):
    text = PAGE.read_text(encoding="utf-8")
    assert len(page_blocks(text)) >= 10
    assert run_page(text, tmp_path) == []
    assert (tmp_path / "solution.json").is_file() and (tmp_path / "attitude.aem").is_file()
