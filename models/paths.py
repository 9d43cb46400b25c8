"""Where the bundled data live.

The repository's ``data/`` folder is installed as the package ``spintrack.data``
(pyproject.toml), so :func:`data_dir` finds it through :mod:`importlib.resources`
in an editable install and from a wheel alike. ``SPINTRACK_DATA`` overrides it;
``SPINTRACK_CACHE`` sets where derived files (the bright-star cache) are written,
by default ``~/.cache/spintrack``.

>>> (data_dir() / "sensors" / "ats3-scns.toml").is_file()
True
"""
from __future__ import annotations

import os
from pathlib import Path


def data_dir() -> Path:
    """The bundled data directory (the package ``spintrack.data``, the repository's ``data/``)."""
    env = os.environ.get("SPINTRACK_DATA")
    if env:
        return Path(env)
    from importlib.resources import files

    root = files("spintrack.data")
    if not isinstance(root, Path):      # e.g. a zipped install: the data must be real files
        raise RuntimeError(f"spintrack's bundled data are not a directory ({root!r}); set SPINTRACK_DATA")
    return root


def cache_dir() -> Path:
    """A writable directory for derived, rebuildable files."""
    env = os.environ.get("SPINTRACK_CACHE")
    path = Path(env) if env else Path.home() / ".cache" / "spintrack"
    path.mkdir(parents=True, exist_ok=True)
    return path
