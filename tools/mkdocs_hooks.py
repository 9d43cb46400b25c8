"""mkdocs hooks for `make docs`: the source tree griffe reads, and the API reference pages.

spintrack installs three folders under one import name (pyproject's ``package-dir``:
``filters/`` is ``spintrack.filters``, ``models/`` is ``spintrack.models``, ``data/`` is
``spintrack.data``), a layout griffe cannot find from the checkout. :func:`on_config` lays out
``build/docs-src/spintrack/`` as links to those folders, and mkdocstrings reads the source from
there (static analysis: nothing is imported).

:func:`on_files` adds one page per package, ``reference/<package>.md``: the package's docstring,
then a ``:::`` block for each public module of its folder (every ``*.py`` whose name does not start
with ``_``), found on disk, so that a new module cannot be left out of the reference. The text of
the pages is the docstrings; nothing here is written by hand.
"""
from __future__ import annotations

import sys
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "build" / "docs-src"


def package_dirs() -> dict[str, Path]:
    """Import name -> folder of every installed package that holds code (pyproject's lists)."""
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    roots = {name: ROOT / folder for name, folder in conf["package-dir"].items()}
    out = {}
    for name in conf["packages"]:
        base = max((r for r in roots if name == r or name.startswith(r + ".")), key=len)
        folder = roots[base].joinpath(*name[len(base):].split(".")[1:])
        if (folder / "__init__.py").exists():
            out[name] = folder
    return out


def public_modules(package: str, folder: Path) -> list[str]:
    """The package's own public modules (its ``*.py`` files, not its subpackages), sorted."""
    return [f"{package}.{p.stem}" for p in sorted(folder.glob("*.py"))
            if not p.name.startswith("_")]


def page(package: str, folder: Path) -> str:
    lines = [f"# `{package}`", "", f"::: {package}", "    options:", "      show_root_heading: false",
             "      members: false", ""]
    for module in public_modules(package, folder):
        lines += [f"::: {module}", ""]
    return "\n".join(lines)


@event_priority(100)       # before mkdocstrings' own on_config, which drops paths that do not exist
def on_config(config, **kwargs):
    top = STAGE / "spintrack"
    top.mkdir(parents=True, exist_ok=True)
    links = {p.name: p for p in (ROOT / "spintrack").iterdir() if p.suffix == ".py"}
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    for name, folder in conf["package-dir"].items():
        if name != "spintrack":
            links[name.split(".", 1)[1]] = ROOT / folder
    for name, target in links.items():
        link = top / name
        if link.is_symlink() or link.exists():
            if link.is_symlink() and link.resolve() == target.resolve():
                continue
            link.unlink()
        link.symlink_to(target)
    return config


def on_files(files, config, **kwargs):
    for package, folder in package_dirs().items():
        files.append(File.generated(config, f"reference/{package}.md", content=page(package, folder)))
    return files
