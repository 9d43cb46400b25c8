"""Griffe extension for `make docs`: the docstrings' Sphinx roles become mkdocs-autorefs links.

spintrack's docstrings cross-reference with Sphinx roles (``:func:`read_tape```,
``:class:`~spintrack.filters.io.tape.Tape```, ``:attr:`Tape.metadata <...Tape.metadata>```),
which Markdown does not know. After griffe has loaded the whole package this extension rewrites
each role as an autorefs link to the object's full path, resolving a short name the way Python
would in the docstring's scope (the object, its parents, their imports). A name that does not
resolve is left as a link to the name as written, so that `mkdocs build --strict` fails on it
("Could not find cross-reference target"): a misspelt or stale reference cannot pass. A name that
belongs to another library (numpy, importlib, ...) is set as code without a link (the build is
offline, there is no inventory to link to), and so is a private helper (a name with a leading
underscore) that exists: the reference leaves private names out.

Doctest examples (``>>>`` lines and their output) are fenced as ``pycon`` code, since Markdown
would read ``>>>`` as nested block quotes, and reST's ``::`` before a literal block is dropped
(the indented block is code in Markdown too). Any other role (``:ref:``, ``:py:obj:`` spelt otherwise)
is reported as a warning, which fails the strict build, rather than shown as it was written.
"""
from __future__ import annotations

import importlib.util
import re

import griffe

LEFTOVER = re.compile(r"(?<![\w`]):[a-z:]+:`")   # a role this extension does not know
ROLE = re.compile(r":(?:py:)?(?P<role>mod|func|class|meth|attr|data|exc|obj|const):`(?P<body>[^`]+)`")
TITLED = re.compile(r"(?P<title>.*?)\s*<(?P<target>[^<>]+)>$")


def _external(name: str) -> bool:
    top = name.split(".")[0]
    if top == "spintrack":
        return False
    try:
        return importlib.util.find_spec(top) is not None
    except (ImportError, ValueError):
        return False


class SphinxRoles(griffe.Extension):
    """Rewrites the Sphinx roles and doctest blocks of every docstring of a loaded package."""

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs) -> None:
        self._collection = loader.modules_collection
        self._walk(pkg, set())

    def _walk(self, obj: griffe.Object, seen: set[str]) -> None:
        if obj.path in seen:
            return
        seen.add(obj.path)
        if obj.docstring is not None:
            text = ROLE.sub(lambda m: self._link(obj, m), obj.docstring.value)
            for left in LEFTOVER.finditer(text):
                griffe.logger.warning("%s:%s: (%s) Sphinx role %r is not converted by tools/griffe_roles.py",
                                      obj.filepath, obj.docstring.lineno, obj.path, left.group(0))
            obj.docstring.value = _fence_doctests(_literal_markers(text))
        for member in obj.members.values():
            if not member.is_alias:
                self._walk(member, seen)

    def _exists(self, path: str) -> bool:
        try:
            self._collection.get_member(path)
        except (KeyError, ValueError, griffe.AliasResolutionError, griffe.CyclicAliasError):
            return False
        return True

    def _resolve(self, obj: griffe.Object, name: str) -> str | None:
        if self._exists(name):
            return name
        first, _, rest = name.partition(".")
        scope: griffe.Object | None = obj
        while scope is not None:
            try:
                found = scope.resolve(first)
            except griffe.NameResolutionError:
                scope = scope.parent
                continue
            return f"{found}.{rest}" if rest else found
        return None

    def _link(self, obj: griffe.Object, match: re.Match) -> str:
        body = match["body"].strip()
        titled = TITLED.match(body)
        if titled:
            title, target = titled["title"], titled["target"].strip()
        else:
            target = body.lstrip("~!.")
            title = target.rsplit(".", 1)[-1] if body.startswith("~") else target
        if body.startswith("!"):
            return f"`{title}`"
        target = target.lstrip("~.")
        full = self._resolve(obj, target)
        if full is None:
            return f"`{title}`" if _external(target) else f"[`{title}`][{target}]"
        if full != "spintrack" and not full.startswith("spintrack."):
            return f"`{title}`"
        if any(part.startswith("_") for part in full.split(".")) and self._exists(full):
            return f"`{title}`"          # a private helper: it exists, but the reference leaves it out
        return f"[`{title}`][{full}]"


def _literal_markers(text: str) -> str:
    """reST's ``::`` before an indented literal block: ``text::`` reads ``text:``, a lone ``::`` goes.

    The indented block itself is already a code block in Markdown."""
    lines = text.split("\n")
    for i, line in enumerate(lines[:-1]):
        if line.rstrip().endswith("::") and not lines[i + 1].strip():
            lines[i] = "" if line.strip() == "::" else line.rstrip()[:-1]
    return "\n".join(lines)


DOCTEST_START = re.compile(r"^(?P<indent>\s*)>>> ")


def _fence_doctests(text: str) -> str:
    """Fences each run of ``>>>`` lines with its output (up to a blank line) as ``pycon`` code."""
    lines, out, i = text.split("\n"), [], 0
    while i < len(lines):
        start = DOCTEST_START.match(lines[i])
        if not start:
            out.append(lines[i])
            i += 1
            continue
        indent = start["indent"]
        if out and out[-1].strip():
            out.append("")
        out.append(f"{indent}```pycon")
        while i < len(lines) and lines[i].strip():
            out.append(lines[i])
            i += 1
        out.append(f"{indent}```")
    return "\n".join(out)
