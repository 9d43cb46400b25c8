"""The documentation site (issue 17): `make docs` builds docs/ and an API reference with mkdocs.

mkdocs itself is not run here (it is `make docs`, in CI after the tests). These tests check, from
the repository's files alone, what the strict build cannot see or what should fail before it:
the nav of mkdocs.yml names every page of docs/ and one API page per package folder (the folders
of pyproject.toml's package list that hold code, read independently of tools/mkdocs_hooks.py), and
no page links outside the repository to ../shared (the site must stand on its own).
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _nav() -> list[str]:
    text = (ROOT / "mkdocs.yml").read_text()
    nav = text[text.index("\nnav:\n"):]
    return re.findall(r"^\s*-\s*(?:[^:\n]+:\s*)?([\w./-]+\.md)\s*$", nav, flags=re.M)


def _code_packages() -> set[str]:
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    roots = conf["package-dir"]
    out = set()
    for name in conf["packages"]:
        base = max((r for r in roots if name == r or name.startswith(r + ".")), key=len)
        folder = ROOT / roots[base] / Path(*name[len(base):].split(".")[1:])
        if (folder / "__init__.py").is_file():
            out.add(name)
    return out


def test_nav_names_every_page_and_one_api_page_per_package():
    nav = _nav()
    assert len(nav) == len(set(nav)), sorted(p for p in nav if nav.count(p) > 1)
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    reference = {f"reference/{name}.md" for name in _code_packages()}
    assert "reference/spintrack.filters.scanner.md" in reference and "reference/spintrack.data.md" in reference
    assert not any(p.startswith("reference/") for p in pages), "reference/ pages are generated, not written"
    assert set(nav) == pages | reference, (sorted((pages | reference) - set(nav)), sorted(set(nav) - pages - reference))


def test_nav_parser_reads_both_entry_forms():
    """The reference for the test above: _nav on a small nav of both forms."""
    text = (ROOT / "mkdocs.yml").read_text()
    assert "\nnav:\n  - Home: index.md\n" in text and "\n      - architecture.md\n" in text
    assert _nav()[:2] == ["index.md", "architecture.md"]


LINK = re.compile(r"\]\(\s*<?([^)\s>]+)|^\s*\[[^\]]+\]:\s*<?(\S+?)>?\s*$|href=[\"']([^\"']+)", re.M)


def test_no_link_leaves_the_repository_for_shared():
    files = sorted(DOCS.rglob("*.md")) + [ROOT / "README.md"]
    links = [(f.relative_to(ROOT).as_posix(), next(g for g in m.groups() if g))
             for f in files for m in LINK.finditer(f.read_text())]
    assert len(links) > 100                      # the pattern does find the pages' links
    assert [(f, u) for f, u in links if "shared/" in u] == []
    bad = "see [the spec](../shared/spec/formats.md) and\n[x]: ../../shared/README.md\n"
    assert [next(g for g in m.groups() if g) for m in LINK.finditer(bad)] == ["../shared/spec/formats.md",
                                                                            "../../shared/README.md"]
