"""The seed report's printed tables, as bundled CSV files.

The tables of NASA CR-105920 (``seeds/001_bf28f4c9a2b9c5a7.txt``) are
transcribed, exactly as printed, into ``data/tables/*.csv`` (see
``data/tables/README.md`` for the seed line ranges, units and known
misprints). This module reads them back.

File layout (every table file):

- leading comment lines ``# key: value``: at least ``table``, ``source`` and
  ``units``; ``note`` may repeat; an indented comment line (``#   more``)
  continues the previous key. An optional ``# dtype: column=kind`` line
  (kind one of ``str``, ``int``, ``float``, ``bool``) forces a column's type.
- one header row of column names, then the rows (plain RFC 4180 CSV).

Column types are inferred unless forced: ``bool`` when every cell is
``true``/``false``; ``int`` when every cell is an integer literal (no empty
cell); ``float`` when every non-empty cell is a finite number (an empty cell
becomes NaN: "not printed"); otherwise ``str``.

Example::

    >>> from spintrack.models.seed_tables import load_table
    >>> t = load_table("3-VII")
    >>> row = t[t["day"] == 249][0]
    >>> float(row["sdddot_deg_s3"]), bool(row["gamma_fixed"])
    (-5.2e-08, True)
"""
from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np

from spintrack.models.errors import InputError
from spintrack.models.paths import data_dir

_INT = re.compile(r"^[+-]?\d+$")
_META = re.compile(r"^# ?([A-Za-z_][\w-]*):(?:\s+|$)(.*)$")
_KINDS = ("str", "int", "float", "bool")


def tables_dir() -> Path:
    """The folder holding the transcribed tables (``data/tables``)."""
    return data_dir() / "tables"


def list_tables() -> list[str]:
    """Names (file stems) of every bundled table, e.g. ``table_3-VI``."""
    return sorted(p.stem for p in tables_dir().glob("*.csv"))


def table_path(name: str) -> Path:
    """The CSV file for a table name.

    Accepts the file stem (``table_3-VI``, ``figure_4-5_summary``), the
    printed label (``3-VI``, ``Table 3-VI``, ``Figure 4-5``, ``C-I``), with or
    without ``.csv``.
    """
    stem = name.strip()
    if stem.lower().endswith(".csv"):
        stem = stem[:-4]
    stem = re.sub(r"^(table|figure)[ _]+", lambda m: m.group(1).lower() + "_", stem, flags=re.I)
    folder = tables_dir()
    for candidate in (stem, f"table_{stem}"):
        path = folder / f"{candidate}.csv"
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"no seed table {name!r} in {folder} (available: {', '.join(list_tables())})")


def _read(path: Path):
    """(metadata, header, rows, first data line number) of a table file."""
    meta: dict[str, object] = {}
    with open(path, encoding="utf-8", newline="") as fh:
        lines = fh.read().split("\n")
    n_comment = 0
    last = None
    for n_comment, line in enumerate(lines):
        if not line.startswith("#"):
            break
        m = _META.match(line)
        if m is None:
            # an indented or free comment line continues the previous key
            text = line[1:].strip()
            if last is None:
                meta.setdefault("comment", []).append(text)
            elif isinstance(meta[last], list):
                meta[last][-1] += " " + text
            else:
                meta[last] = f"{meta[last]} {text}"
            continue
        key, value = m.group(1), m.group(2).strip()
        if key in ("note", "dtype"):
            meta.setdefault(key, []).append(value)
        elif key in meta:
            raise InputError(path, n_comment + 1, f"repeated header key {key!r}")
        else:
            meta[key] = value
        last = key
    else:
        n_comment = len(lines)
    for key in ("table", "source", "units"):
        if key not in meta:
            raise InputError(path, None, f"missing header line '# {key}: ...'")
    body_lines = [l for l in lines[n_comment:]]
    reader = csv.reader(body_lines)
    try:
        header = next(reader)
    except StopIteration:
        raise InputError(path, n_comment + 1, "no header row") from None
    if len(set(header)) != len(header) or any(not h.strip() for h in header):
        raise InputError(path, n_comment + 1, f"empty or repeated column name in {header}")
    rows = []
    for k, row in enumerate(reader):
        if not row:
            continue
        if len(row) != len(header):
            raise InputError(path, n_comment + 2 + k,
                             f"{len(row)} cells, header has {len(header)}")
        rows.append((n_comment + 2 + k, row))
    return meta, header, rows


def table_metadata(name: str) -> dict[str, object]:
    """The ``# key: value`` header of a table (``note``/``dtype`` as lists)."""
    return _read(table_path(name))[0]


def _forced_kinds(path: Path, meta) -> dict[str, str]:
    forced = {}
    for spec in meta.get("dtype", []):
        for item in spec.split(","):
            col, sep, kind = item.partition("=")
            if not sep or kind.strip() not in _KINDS:
                raise InputError(path, None, f"bad dtype spec {item!r} (want column=str|int|float|bool)")
            forced[col.strip()] = kind.strip()
    return forced


def _infer(cells: list[str]) -> str:
    filled = [c for c in cells if c != ""]
    if filled and len(filled) == len(cells) and all(c in ("true", "false") for c in filled):
        return "bool"
    if filled and len(filled) == len(cells) and all(_INT.match(c) for c in filled):
        return "int"
    try:
        values = [float(c) for c in filled]
    except ValueError:
        return "str"
    if all(math.isfinite(v) for v in values):
        return "float"
    return "str"


def _convert(path, line, column, cell, kind):
    try:
        if kind == "str":
            return cell
        if kind == "bool":
            if cell not in ("true", "false"):
                raise ValueError
            return cell == "true"
        if kind == "int":
            return int(cell)
        value = float("nan") if cell == "" else float(cell)
        if cell != "" and not math.isfinite(value):
            raise ValueError
        return value
    except ValueError:
        raise InputError(path, line, f"column {column!r}: {cell!r} is not a {kind}") from None


def load_table(name: str) -> np.ndarray:
    """Load a transcribed seed table as a numpy structured array.

    ``name`` as for :func:`table_path`. Numeric columns are float64 (NaN where
    nothing is printed) or int64, flag columns bool, text columns unicode.
    Malformed files raise :class:`spintrack.models.errors.InputError`.
    """
    path = table_path(name)
    meta, header, rows = _read(path)
    forced = _forced_kinds(path, meta)
    unknown = set(forced) - set(header)
    if unknown:
        raise InputError(path, None, f"dtype given for unknown column(s) {sorted(unknown)}")
    columns = []
    dtypes = []
    for j, col in enumerate(header):
        cells = [r[j].strip() for _, r in rows]
        kind = forced.get(col) or _infer(cells)
        values = [_convert(path, line, col, r[j].strip(), kind) for line, r in rows]
        columns.append(values)
        if kind == "str":
            dtypes.append((col, f"<U{max([1] + [len(v) for v in values])}"))
        else:
            dtypes.append((col, {"bool": np.bool_, "int": np.int64, "float": np.float64}[kind]))
    out = np.empty(len(rows), dtype=dtypes)
    for (col, _), values in zip(dtypes, columns):
        out[col] = values
    return out


def load_rows(name: str) -> list[dict]:
    """The same table as a list of plain dicts (Python scalars)."""
    table = load_table(name)
    return [{k: row[k].item() for k in table.dtype.names} for row in table]
