"""The shape of the code (issue 13): one import name, models/ below filters/, stages in order, no circles.

References: the repository's own folders and pyproject.toml, read independently of the import
machinery (the source is parsed, not imported), and a fresh interpreter started outside the checkout.
"""
from __future__ import annotations

import ast
import fnmatch
import re
import subprocess
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"spintrack": ROOT / "spintrack", "spintrack.filters": ROOT / "filters", "spintrack.models": ROOT / "models"}
DATA = ROOT / "data"          # installed as spintrack.data: package data, no code

# filters/ stages, lowest first: a module may import its own stage and the ones below, never one above
STAGES = {"io": 1, "estimation": 2, "identify": 3, "scanner": 4, "explorer": 4, "navigation": 5, "report": 6, "campaign": 6, "cli": 7}


def _modules() -> dict[str, Path]:
    out = {}
    for prefix, folder in FOLDERS.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([prefix, *parts])] = path
    return out


MODULES = _modules()


def _imports(path: Path) -> list[tuple[int, str, bool]]:
    """(line, imported module, at module level) of every import in a file, relative ones resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    top = set(map(id, tree.body))
    name = next(k for k, v in MODULES.items() if v == path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            for a in node.names:                      # "from pkg import module" imports the module
                full = f"{base}.{a.name}"
                out.append((node.lineno, full if full in MODULES else base, id(node) in top))
    return out


def _resolve(module: str) -> str | None:
    while module and module not in MODULES:
        module = module.rpartition(".")[0]
    return module or None


def _stage(module: str) -> int | None:
    parts = module.split(".")
    if parts[:2] == ["spintrack", "models"]:
        return 0
    if parts[:2] == ["spintrack", "filters"] and len(parts) > 2:
        return STAGES.get(parts[2])
    return None


def _data_files() -> list[Path]:
    return [p for p in DATA.rglob("*") if p.is_file() and "__pycache__" not in p.parts and p.name != "__init__.py"]


def test_pyproject_lists_every_package_folder():
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert conf["package-dir"] == {**{k: v.name for k, v in FOLDERS.items()}, "spintrack.data": DATA.name}
    folders = {name for name, path in MODULES.items() if path.name == "__init__.py"}
    data = {".".join(["spintrack.data", *p.relative_to(DATA).parts]) for p in [DATA, *DATA.rglob("*")]
            if p.is_dir() and p.name != "__pycache__"}
    assert set(conf["packages"]) == folders | data


def test_readme_names_every_dependency():
    """README's list of what `make` installs names each dependency of pyproject.toml, extras included
    (``test`` for `make test`, ``docs`` for `make docs`)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = [d for group in project["optional-dependencies"].values() for d in group]
    names = [re.match(r"[A-Za-z0-9_.-]+", d).group(0) for d in project["dependencies"] + extras]
    readme = (ROOT / "README.md").read_text()
    assert [n for n in names if n not in readme] == []


def test_package_data_takes_every_data_file():
    """Every file under data/ matches a package-data pattern of its folder's package (.ci/wheel_check.sh
    checks the built wheel against `git ls-files data` as well)."""
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    files = _data_files()
    assert len(files) >= 30
    missed = []
    for path in files:
        package = ".".join(["spintrack.data", *path.parent.relative_to(DATA).parts])
        if not any(fnmatch.fnmatch(path.name, p) for p in patterns.get(package, [])):
            missed.append(str(path.relative_to(ROOT)))
    assert not missed, f"not in [tool.setuptools.package-data]: {missed}"


def test_no_top_level_filters_or_models_and_models_never_imports_filters():
    bad = []
    for name, path in MODULES.items():
        for line, mod, _ in _imports(path):
            root = mod.split(".")[0]
            if root in ("filters", "models"):
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {mod} (use spintrack.{mod})")
            if name.startswith("spintrack.models") and mod.startswith("spintrack.filters"):
                bad.append(f"{path.relative_to(ROOT)}:{line}: models/ imports {mod}")
            if name.startswith("spintrack.models") and mod == "spintrack":
                bad.append(f"{path.relative_to(ROOT)}:{line}: models/ imports the facade")
    for path in (ROOT / "tests").rglob("*.py"):
        if path.name == "_engine_before.py":       # runs the old code (commit f3e0507, old names) for bench_engine
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                    [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
            bad += [f"{path.relative_to(ROOT)}:{node.lineno}: imports {m}" for m in mods
                    if m.split(".")[0] in ("filters", "models")]
    assert not bad, "\n".join(bad)


def test_stages_import_only_their_own_and_lower_ones():
    bad = []
    for name, path in MODULES.items():
        mine = _stage(name)
        if mine is None:
            continue
        for line, mod, _ in _imports(path):
            target = _resolve(mod)
            theirs = _stage(target) if target else None
            if theirs is not None and theirs > mine:
                bad.append(f"{path.relative_to(ROOT)}:{line}: stage {name.split('.')[2]} imports {target}")
    assert not bad, "\n".join(bad)


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        state[node] = 2
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_cycle_finder_finds_a_planted_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


@pytest.mark.parametrize("module_level_only", [True, False])
def test_no_import_circles(module_level_only):
    """No circle among the project's modules: at module level (an import-time circle), nor counting the
    imports inside functions (modules that depend on each other). A package's ``__init__`` that re-exports
    from its own submodules is not a circle with them."""
    graph = {}
    for name, path in MODULES.items():
        edges = set()
        for _, mod, top in _imports(path):
            target = _resolve(mod)
            if target and target != name and (top or not module_level_only):
                if path.name != "__init__.py" and name.startswith(target + ".") and MODULES[target].name == "__init__.py":
                    continue            # importing a module imports its package first: not a dependency on it
                edges.add(target)
        graph[name] = edges
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_installed_names_outside_the_checkout(tmp_path):
    code = ("import importlib.util, spintrack, spintrack.filters, spintrack.models\n"
            "print(importlib.util.find_spec('filters'), importlib.util.find_spec('models'))\n"
            "import sys; print('jax' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["None", "None", "False"], r.stdout


def test_architecture_page_names_only_what_exists():
    """docs/architecture.md: every folder and file it names exists, and it names every stage folder."""
    import re

    text = (ROOT / "docs" / "architecture.md").read_text()
    named = set(re.findall(r"`((?:filters|models|spintrack|data|tests|docs)/[\w/.-]*)`", text))
    missing = sorted(p for p in named if not (ROOT / p).exists())
    assert not missing, missing
    stages = {p.name for p in (ROOT / "filters").iterdir() if (p / "__init__.py").exists()}
    assert stages == set(STAGES), stages ^ set(STAGES)
    assert all(f"`{s}/`" in text for s in stages), [s for s in stages if f"`{s}/`" not in text]


def test_module_and_function_sizes():
    """No module over ~600 lines and no function over ~100 without a reason written at its top
    (``Long because:`` in the module docstring, or a ``# Long because:`` comment opening the function)."""
    bad = []
    for name, path in MODULES.items():
        src = path.read_text()
        lines = src.splitlines()
        tree = ast.parse(src)
        doc = ast.get_docstring(tree) or ""
        if len(lines) > 650 and "Long because:" not in doc:
            bad.append(f"{path.relative_to(ROOT)}: {len(lines)} lines")
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                head = "\n".join(lines[node.lineno - 1:node.lineno + 40])
                if n > 110 and "# Long because:" not in head:
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.name} is {n} lines")
    assert not bad, "\n".join(bad)


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def test_no_private_module_of_another_library_is_imported():
    """Only public modules of real dependencies (issue 17): no ``scipy.integrate._ivp``, ``jax._src``,
    ``skyfield._...``, nor ``from lib import _name``; the project's own underscore names are its own."""
    bad = []
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                mods = [(a.name, None) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level:
                mods = [(node.module or "", a.name) for a in node.names]
            else:
                continue
            for mod, item in mods:
                if mod.split(".")[0] == "spintrack":
                    continue
                if any(map(_private, mod.split("."))) or (item is not None and _private(item)):
                    bad.append(f"{name}:{node.lineno}: {mod}{'' if item is None else ' import ' + item}")
    assert not bad, bad
