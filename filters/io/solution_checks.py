"""The value checks shared by the solution readers (issue 16, item 5).

:class:`spintrack.filters.io.solution.AttitudeSolution` (``spintrack-solution/1``) and
:class:`spintrack.filters.io.orbit_solution.OrbitSolution` (``spintrack-orbit/1``) read a
document through these functions. Each raises :class:`spintrack.models.errors.InputError`
naming the file and the key (``parameters.sdot_deg_s``, ``covariance.matrix``) and saying
what is wrong. The ranges themselves are in docs/formats.md ("Reading a solution").

>>> number("s.json", "rms_residual_us", 29.0, lo=0.0)
29.0
>>> number("s.json", "parameters.sdot_deg_s", 1e308, lo=-1e5, hi=1e5)
Traceback (most recent call last):
...
spintrack.models.errors.InputError: s.json: parameters.sdot_deg_s must be a finite number in [-100000, 100000], got 1e+308
"""
from __future__ import annotations

import math

import numpy as np

from spintrack.models.errors import InputError, parse_json

MAX_DEPTH = 32          # objects and arrays nested deeper than this are refused (a solution needs 5)
SYMMETRY_TOL = 1e-6     # |C_ij - C_ji| <= tol * sqrt(|C_ii C_jj|)
PSD_TOL = 1e-6          # eigenvalues of the correlation-scaled matrix >= -tol * max(1, largest)


def _show(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def depth(doc) -> int:
    """Nesting depth of a parsed JSON value (a scalar is 0, ``[]`` is 1), without recursion."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            items = v.values()
        elif isinstance(v, list):
            items = v
        else:
            continue
        deepest = max(deepest, d)
        stack.extend((x, d + 1) for x in items if isinstance(x, (dict, list)))
    return deepest


def ordered(body: dict, extensions, key_order) -> dict:
    """``body`` with the ``extensions`` (deep copies) added, keys in ``key_order`` first (the order they were
    read in), then the rest: what ``to_json`` gives back for a document read with its extensions."""
    import copy

    body = {**body, **copy.deepcopy(dict(extensions))}
    order = [k for k in key_order if k in body]
    return {k: body[k] for k in order + [k for k in body if k not in order]}


def required(doc: dict, keys, fmt: str, path) -> None:
    """Every key of ``keys`` present and ``format`` equal to ``fmt``, or an InputError naming ``path``."""
    missing = [k for k in keys if k not in doc]
    if missing:
        raise InputError(path, None, f"missing key(s): {', '.join(missing)}")
    if doc["format"] != fmt:
        raise InputError(path, None, f"format is {doc['format']!r}, expected {fmt!r}")


def document(source, path, what: str) -> dict:
    """A parsed JSON object from ``source`` (the text, bytes, or an already parsed value); its nesting
    bounded by :data:`MAX_DEPTH`."""
    doc = parse_json(source, path) if isinstance(source, (str, bytes, bytearray)) else source
    if not isinstance(doc, dict):
        raise InputError(path, None, f"{what} is a JSON object, got {type(doc).__name__}")
    d = depth(doc)
    if d > MAX_DEPTH:
        raise InputError(path, None, f"nested {d} levels deep (at most {MAX_DEPTH} are read)")
    return doc


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(v) -> bool:
    try:
        return math.isfinite(v)
    except OverflowError:      # an integer beyond the float range (JSON allows 300 digits)
        return False


def number(path, key, v, lo=None, hi=None, *, below=None, allow_none=False, unit=""):
    """``v`` as a float: a JSON number (not a bool, not a string), finite, in ``[lo, hi]`` (or
    ``[lo, below)``); ``None`` passes when ``allow_none``."""
    if v is None and allow_none:
        return None
    ok = is_number(v) and _finite(v) and (lo is None or v >= lo) and (hi is None or v <= hi) \
        and (below is None or v < below)
    if not ok:
        if lo is not None and (hi is not None or below is not None):
            rng = f" in [{lo:g}, {hi:g}]" if below is None else f" in [{lo:g}, {below:g})"
        elif lo is not None:
            rng = " >= 0" if lo == 0 else f" >= {lo:g}"
        else:
            rng = ""
        null = " or null" if allow_none else ""
        raise InputError(path, None, f"{key} must be a finite number{rng}{unit}{null}, got {_show(v)}")
    return float(v)


def integer(path, key, v, lo=0) -> int:
    if not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
        raise InputError(path, None, f"{key} must be an integer >= {lo}, got {_show(v)}")
    return int(v)


def boolean(path, key, v) -> bool:
    if not isinstance(v, bool):
        raise InputError(path, None, f"{key} must be true or false, got {_show(v)}")
    return v


def string(path, key, v, choices=None) -> str:
    if not isinstance(v, str):
        raise InputError(path, None, f"{key} must be a string, got {_show(v)}")
    if choices is not None and v not in choices:
        raise InputError(path, None, f"{key} must be one of {', '.join(choices)}, got {v!r}")
    return v


def mapping(path, key, v) -> dict:
    if not isinstance(v, dict):
        raise InputError(path, None, f"{key} must be an object ({{\"name\": value, ...}}), got {_show(v)}")
    return v


def sequence(path, key, v) -> list:
    if not isinstance(v, list):
        raise InputError(path, None, f"{key} must be an array, got {_show(v)}")
    return v


def names(path, key, v) -> tuple:
    """A list of distinct strings."""
    items = sequence(path, key, v)
    for i, x in enumerate(items):
        string(path, f"{key}[{i}]", x)
    if len(set(items)) != len(items):
        raise InputError(path, None, f"{key} names an entry twice")
    return tuple(items)


def epoch(path, key, v) -> str:
    """An ISO 8601 UTC instant as :func:`spintrack.filters.io.tape.parse_epoch` reads it."""
    from spintrack.filters.io.tape import parse_epoch

    if not isinstance(v, str):
        raise InputError(path, None, f"{key} must be an ISO 8601 UTC string like 1968-09-25T02:55:26.000000Z, "
                                     f"got {_show(v)}")
    try:
        parse_epoch(v)
    except ValueError as exc:       # parse_epoch's reason starts "epoch '...' is not ..."
        raise InputError(path, None, str(exc) if key == "epoch" else f"{key}: {exc}") from None
    return v


def numbers(path, key, v, n=None, allow_none=False) -> list:
    items = sequence(path, key, v)
    if n is not None and len(items) != n:
        raise InputError(path, None, f"{key} must hold {n} numbers, got {len(items)}")
    return [number(path, f"{key}[{i}]", x, allow_none=allow_none) for i, x in enumerate(items)]


def square_matrix(path, key, rows, n, *, allow_none=False, correlation=False) -> np.ndarray:
    """An ``n`` x ``n`` matrix of finite numbers (``null`` entries, when allowed, for an undetermined
    parameter) that is symmetric and positive semi-definite. Symmetry and definiteness are judged on
    the matrix scaled to unit diagonal (a covariance of ``xi1_deg`` and ``sdddot_deg_s3`` spans 20
    orders of magnitude); rows with a null entry are left out of that test. Returns the float array
    (NaN for null)."""
    rows = sequence(path, key, rows)
    if len(rows) != n or any(not isinstance(r, list) or len(r) != n for r in rows):
        raise InputError(path, None, f"{key} must be a square {n} x {n} array of arrays (one row per label)")
    m = np.array([[np.nan if x is None else number(path, f"{key}[{i}][{j}]", x, allow_none=allow_none)
                   for j, x in enumerate(r)] for i, r in enumerate(rows)], dtype=float).reshape(n, n)
    ok = np.flatnonzero(np.all(np.isfinite(m), axis=1))
    c = m[np.ix_(ok, ok)]
    d = np.diag(c).copy()
    if np.any(d < 0):
        i = int(ok[np.argmin(d)])
        raise InputError(path, None, f"{key} is not positive semi-definite: diagonal entry [{i}][{i}] = {m[i, i]:g} < 0")
    if correlation and np.any(np.abs(c) > 1.0 + SYMMETRY_TOL):
        raise InputError(path, None, f"{key}: a correlation beyond [-1, 1]")
    scale = np.sqrt(np.where(d > 0, d, 1.0))
    s = c / np.outer(scale, scale)
    if s.size:
        gap = np.abs(s - s.T)
        if gap.max() > SYMMETRY_TOL:
            i, j = np.unravel_index(int(np.argmax(gap)), gap.shape)
            raise InputError(path, None, f"{key} is not symmetric: [{ok[i]}][{ok[j]}] = {c[i, j]:g}, "
                                         f"[{ok[j]}][{ok[i]}] = {c[j, i]:g}")
        eig = np.linalg.eigvalsh((s + s.T) / 2)
        if eig[0] < -PSD_TOL * max(1.0, float(eig[-1])):
            raise InputError(path, None, f"{key} is not positive semi-definite: an eigenvalue of the matrix scaled "
                                         f"to unit diagonal is {eig[0]:.3g} (largest {eig[-1]:.3g})")
    return m
