"""Every console transcript and checked number of docs/ runs as printed (issue 17; tests/doc_transcripts.py).

The reference is the page: a change of what a command prints, or of a number the prose quotes, fails here
until the page is rewritten (``python -m tests.doc_transcripts --update PAGE``, then review the diff).
The pages' runs are marked ``transcripts``: ``make docs`` runs them (CI does), ``make test`` leaves them to it.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.doc_transcripts import CHECK, FENCE, line_matches, output_matches, page_blocks, run_page

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = sorted(p.name for p in DOCS.glob("*.md") if FENCE.search(p.read_text()) or CHECK.search(p.read_text()))


def test_matching_rules():
    assert line_matches("RMS 25.8 us over 2700", "RMS 25.8 us over 2700", 1e-3)
    assert not line_matches("RMS 25.8 us over 2701", "RMS 25.8 us over 2700", 1e-3)    # counts exactly
    assert line_matches("x 179.34024808", "x 179.34000000", 1e-3)                       # decimals: rel
    assert not line_matches("NIS 1.017", "NIS 1.041", 1e-3)                             # the guide's drift
    assert line_matches("done in 12.5 s", "done in 2.9 s", 1e-3)                        # wall time
    assert line_matches("rows 1, 2, 3 ...)", "rows ...)", 1e-3)                         # inline ellipsis
    assert not line_matches("a b", "a  b", 1e-3)                                        # text exactly
    assert output_matches(["a", "b", "c", "d"], ["a", "...", "d"], 1e-3)
    assert output_matches(["a", "d"], ["a", "...", "d"], 1e-3)
    assert not output_matches(["a", "b"], ["a"], 1e-3)
    assert not output_matches(["a"], ["a", "b"], 1e-3)


def test_blocks_parse_with_continuations():
    text = "x\n```console rel=1e-2\n$ spintrack solve a \\\n      --free b\nline 1\n\n$ echo $?\n0\n```\n"
    (block,) = page_blocks(text)
    assert block.rel == 1e-2
    assert [s.command for s in block.steps] == ["spintrack solve a  --free b", "echo $?"]
    assert block.steps[0].expected == ["line 1"] and block.steps[1].expected == ["0"]


def test_pages_found():
    assert {"cli.md", "guide.md"} <= set(PAGES)


@pytest.mark.transcripts          # about 2 minutes: run by `make docs` and CI, not by `make test`
@pytest.mark.parametrize("page", PAGES)
def test_page_runs_as_printed(page, tmp_path):
    problems = run_page(DOCS / page, tmp_path)
    assert not problems, "\n\n".join(f"docs/{page}:{p.line}: {p.why}" for p in problems)
