"""Transit tapes: ``spintrack-tape/1`` CSV and the legacy SCAT tape.

A tape is the list of sensor events of one pass: star-scanner pulses, sun
pulses and earth-horizon edges, each with its data-set number, its time in
seconds after the tape epoch and (where it applies) a width and an
amplitude. The formats are the public contract of
``shared/spec/formats.md`` section 2.

``spintrack-tape/1`` (CSV, UTF-8)::

    # format: spintrack-tape/1
    # epoch: 1968-09-25T02:55:26.000000Z
    # spacecraft: ATS-3
    set,t,kind,width,amplitude
    1,0.012345,pulse,0.000211,
    1,0.098765,sun,,

Reading rules (every violation raises :class:`spintrack.models.errors.InputError`
naming the file, the 1-based physical line and the reason):

- Header lines start with ``#`` and hold ``key: value``; ``format``
  (exactly ``spintrack-tape/1``) and ``epoch`` (:func:`parse_epoch`) are
  required, other keys are kept in :attr:`Tape.metadata`. A ``#`` line that
  is not ``key: value``, or a key given twice, is refused. Blank lines are
  skipped anywhere; a leading UTF-8 byte-order mark is ignored; a ``\\r``
  before the ``\\n`` is dropped.
- The first line that is neither blank nor ``#`` names the columns, in any
  order. ``set``, ``t`` and ``kind`` are required; ``width`` and
  ``amplitude`` may be absent (NaN). Unknown columns are ignored.
- Fields are split on ``,`` (no quoting) and may carry spaces or tabs
  around them. Numbers are plain decimal (``[+-]digits[.digits][e[+-]digits]``);
  NaN, infinities and numbers that overflow float64 are refused; an empty
  ``width``/``amplitude`` is NaN. ``t`` must never decrease. After the
  column line a line starting with ``#`` is refused (metadata after the
  data would be lost).

Legacy SCAT tape (seed 001, end of Chapter 3 section I.B): per data set a
header record ``(6X, I3, I6, 2I5, F12.6)`` -- set number, number of
transits, start time of the set as hours, minutes, seconds of the day --
then the transits, eight per record, ``8(F10.6, I5)``: time after the set
start (s) and width (microseconds); width -100 marks a sun pulse. See
:func:`read_scat_tape` and :func:`write_scat_tape`.
"""
from __future__ import annotations

import io
import math
import re
import sys
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from itertools import compress, repeat
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from spintrack.models.atomic import write_text
from spintrack.models.errors import InputError

TAPE_FORMAT = "spintrack-tape/1"
KINDS = ("pulse", "sun", "earth_in", "earth_out")
COLUMNS = ("set", "t", "kind", "width", "amplitude")
REQUIRED_COLUMNS = ("set", "t", "kind")

_KIND_SET = frozenset(KINDS)
_KIND_DTYPE = "<U9"
_NAN = float("nan")
_SPACES = " \t"

# ---------------------------------------------------------------------------
# Epoch
# ---------------------------------------------------------------------------

_EPOCH_RE = re.compile(
    r"(\d{4})-(\d{2})-(\d{2})T(\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,6}))?(Z|\+00:00)", re.ASCII
)


def parse_epoch(text: str) -> datetime:
    """Parse a strict ISO 8601 UTC time with ``Z`` or ``+00:00``.

    Up to six fractional digits (microseconds); the date part and the ``T``
    are required. Raises ``ValueError`` with the reason.

    >>> parse_epoch("1968-09-25T02:55:26.5Z")
    datetime.datetime(1968, 9, 25, 2, 55, 26, 500000, tzinfo=datetime.timezone.utc)
    """
    m = _EPOCH_RE.fullmatch(text)
    if m is None:
        raise ValueError(
            f"epoch {_show(text)} is not ISO 8601 UTC like 1968-09-25T02:55:26.000000Z"
        )
    micro = int((m.group(7) or "").ljust(6, "0"))
    try:
        return datetime(
            int(m.group(1)), int(m.group(2)), int(m.group(3)),
            int(m.group(4)), int(m.group(5)), int(m.group(6)), micro,
            tzinfo=timezone.utc,
        )
    except ValueError as exc:
        raise ValueError(f"epoch {_show(text)}: {exc}") from None


def format_epoch(when: datetime) -> str:
    """``YYYY-MM-DDTHH:MM:SS.ffffffZ`` of an aware datetime (converted to UTC).

    >>> format_epoch(datetime(1968, 9, 25, 2, 55, 26, tzinfo=timezone.utc))
    '1968-09-25T02:55:26.000000Z'
    """
    if when.tzinfo is None:
        raise ValueError("format_epoch needs an aware datetime (UTC)")
    u = when.astimezone(timezone.utc)
    return (
        f"{u.year:04d}-{u.month:02d}-{u.day:02d}T{u.hour:02d}:{u.minute:02d}:"
        f"{u.second:02d}.{u.microsecond:06d}Z"
    )


# ---------------------------------------------------------------------------
# Data classes
# ---------------------------------------------------------------------------


@dataclass(eq=False)
class Tape:
    """A whole tape in memory: one array per column, all the same length.

    ``epoch`` is the header's string (ISO 8601 UTC); ``metadata`` holds every
    header key in file order, ``format`` and ``epoch`` included. ``t`` is in
    seconds after the epoch, ``width`` in seconds; NaN marks an empty
    ``width``/``amplitude``. Arrays are coerced to int64 / float64 / '<U9'.
    """

    epoch: str
    metadata: dict[str, str]
    set_id: np.ndarray
    t: np.ndarray
    kind: np.ndarray
    width: np.ndarray
    amplitude: np.ndarray

    def __post_init__(self):
        self.set_id = np.asarray(self.set_id, dtype=np.int64).reshape(-1)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        kind = np.asarray(self.kind)
        if kind.dtype != np.dtype(_KIND_DTYPE):
            kind = kind.astype(str)
            if kind.size and int(np.char.str_len(kind).max()) > 9:
                raise ValueError("Tape.kind holds strings longer than any kind (would be truncated)")
        self.kind = kind.astype(_KIND_DTYPE).reshape(-1)
        self.width = np.asarray(self.width, dtype=np.float64).reshape(-1)
        self.amplitude = np.asarray(self.amplitude, dtype=np.float64).reshape(-1)
        n = len(self.t)
        lengths = {name: len(getattr(self, name)) for name in ("set_id", "kind", "width", "amplitude")}
        bad = {k: v for k, v in lengths.items() if v != n}
        if bad:
            raise ValueError(f"Tape columns differ in length: t has {n}, {bad}")

    def __len__(self) -> int:
        return len(self.t)

    def select(self, mask) -> "Tape":
        """The rows picked by a boolean mask or an index array (a new Tape)."""
        mask = np.asarray(mask)
        return Tape(
            epoch=self.epoch,
            metadata=dict(self.metadata),
            set_id=self.set_id[mask],
            t=self.t[mask],
            kind=self.kind[mask],
            width=self.width[mask],
            amplitude=self.amplitude[mask],
        )

    def identical(self, other: "Tape") -> bool:
        """True when epoch, metadata and every value agree bit for bit (NaN == NaN)."""
        if not isinstance(other, Tape) or self.epoch != other.epoch:
            return False
        if list(self.metadata.items()) != list(other.metadata.items()):
            return False
        if not (np.array_equal(self.set_id, other.set_id) and np.array_equal(self.kind, other.kind)):
            return False
        return all(
            _same_floats(getattr(self, name), getattr(other, name))
            for name in ("t", "width", "amplitude")
        )

    @classmethod
    def from_rows(cls, epoch: str, metadata: dict[str, str], rows: Iterable["TapeRow"]) -> "Tape":
        """Collect :class:`TapeRow` objects (e.g. from :func:`iter_tape`) into a Tape."""
        rows = list(rows)
        return cls(
            epoch=epoch,
            metadata=dict(metadata),
            set_id=np.fromiter((r.set_id for r in rows), np.int64, len(rows)),
            t=np.fromiter((r.t for r in rows), np.float64, len(rows)),
            kind=np.array([r.kind for r in rows], dtype=_KIND_DTYPE),
            width=np.fromiter((r.width for r in rows), np.float64, len(rows)),
            amplitude=np.fromiter((r.amplitude for r in rows), np.float64, len(rows)),
        )


@dataclass(frozen=True)
class TapeRow:
    """One row of a tape as the streaming reader yields it; ``line`` is 1-based."""

    set_id: int
    t: float
    kind: str
    width: float
    amplitude: float
    line: int


def _same_floats(a: np.ndarray, b: np.ndarray) -> bool:
    if a.shape != b.shape:
        return False
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    if not np.array_equal(nan_a, nan_b):
        return False
    return bool(np.array_equal(a[~nan_a].view(np.int64), b[~nan_b].view(np.int64)))


# ---------------------------------------------------------------------------
# Line-level parsing shared by the whole-file and the streaming reader
# ---------------------------------------------------------------------------

_INT_RE = re.compile(r"[+-]?[0-9]+", re.ASCII)
_FLOAT_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


def _show(text: str, limit: int = 40) -> str:
    """A value for an error message: quoted, shortened."""
    if len(text) > limit:
        text = text[:limit] + "..."
    return repr(text)


class _Header:
    """Consumes the header lines one at a time, up to and including the column line."""

    def __init__(self, name: str):
        self.name = name
        self.metadata: dict[str, str] = {}
        self.seen_content = False
        self.columns: list[str] | None = None
        self.column_line: int | None = None
        self.index: dict[str, int] = {}

    def feed(self, line: str, lineno: int) -> bool:
        """Take one physical line (without its newline); True once the column line is read."""
        if not line.strip():
            return False
        self.seen_content = True
        if line.startswith("#"):
            key, sep, value = line[1:].partition(":")
            key, value = key.strip(), value.strip()
            if not sep or not key:
                raise InputError(self.name, lineno, f"header line {_show(line)} is not '# key: value'")
            if key in self.metadata:
                raise InputError(self.name, lineno, f"header key {_show(key)} given twice")
            if key == "format" and value != TAPE_FORMAT:
                raise InputError(
                    self.name, lineno, f"unsupported format {_show(value)} (expected {TAPE_FORMAT!r})"
                )
            if key == "epoch":
                try:
                    parse_epoch(value)
                except ValueError as exc:
                    raise InputError(self.name, lineno, f"bad epoch: {exc}") from None
            self.metadata[key] = value
            return False
        self._check_required(lineno)
        names = [c.strip(_SPACES) for c in line.split(",")]
        index: dict[str, int] = {}
        for i, col in enumerate(names):
            if col in COLUMNS:
                if col in index:
                    raise InputError(self.name, lineno, f"column {col!r} named twice")
                index[col] = i
        for col in REQUIRED_COLUMNS:
            if col not in index:
                raise InputError(
                    self.name, lineno,
                    f"missing required column {col!r} (column line {_show(line, 60)})",
                )
        self.columns = names
        self.column_line = lineno
        self.index = index
        return True

    def _check_required(self, lineno: int):
        for key, example in (("format", TAPE_FORMAT), ("epoch", "1968-09-25T02:55:26.000000Z")):
            if key not in self.metadata:
                raise InputError(self.name, lineno, f"missing '# {key}: {example}' header line")

    def finish(self, last_lineno: int):
        """Called at end of input when no column line was found: always raises."""
        if not self.seen_content:
            raise InputError(self.name, 1, "empty file (no '# format:' header, no column line)")
        self._check_required(last_lineno)
        raise InputError(self.name, last_lineno, "end of file before the column line (set,t,kind,...)")


class _Rows:
    """Parses data lines one at a time (the reference parser; the fast path must agree)."""

    def __init__(self, name: str, header: _Header):
        self.name = name
        self.ncols = len(header.columns)
        self.columns = header.columns
        idx = header.index
        self.i_set, self.i_t, self.i_kind = idx["set"], idx["t"], idx["kind"]
        self.i_width = idx.get("width")
        self.i_amp = idx.get("amplitude")
        # Known columns in file order, so the first bad field on a line is reported.
        self.order = sorted(idx.items(), key=lambda kv: kv[1])
        self.last_t = -math.inf
        self.last_line: int | None = None

    def parse(self, line: str, lineno: int) -> TapeRow | None:
        if not line.strip():
            return None
        if line.startswith("#"):
            raise InputError(self.name, lineno, "'#' line after the column line (header lines go first)")
        fields = line.split(",")
        if len(fields) != self.ncols:
            raise InputError(
                self.name, lineno,
                f"expected {self.ncols} fields ({','.join(self.columns)}), found {len(fields)}",
            )
        values = {}
        for col, i in self.order:
            text = fields[i].strip(_SPACES)
            if col == "set":
                values[col] = self._int(text, col, lineno)
            elif col == "kind":
                if text not in _KIND_SET:
                    raise InputError(
                        self.name, lineno, f"unknown kind {_show(text)} (expected one of {', '.join(KINDS)})"
                    )
                values[col] = text
            else:
                values[col] = self._float(text, col, lineno, optional=(col != "t"))
        t = values["t"]
        if t < self.last_t:
            raise InputError(
                self.name, lineno,
                f"t goes backwards: {t!r} after {self.last_t!r} (line {self.last_line})",
            )
        self.last_t, self.last_line = t, lineno
        return TapeRow(
            set_id=values["set"], t=t, kind=values["kind"],
            width=values.get("width", _NAN), amplitude=values.get("amplitude", _NAN), line=lineno,
        )

    def _int(self, text: str, col: str, lineno: int) -> int:
        if not _INT_RE.fullmatch(text):
            what = "empty" if not text else f"{_show(text)} is not an integer"
            raise InputError(self.name, lineno, f"{col}: {what}")
        digits = text.lstrip("+-")
        value = int(text) if len(digits) <= 20 else None
        if value is None or not _INT64_MIN <= value <= _INT64_MAX:
            raise InputError(self.name, lineno, f"{col}: {_show(text)} is out of the int64 range")
        return value

    def _float(self, text: str, col: str, lineno: int, optional: bool) -> float:
        if not text:
            if optional:
                return _NAN
            raise InputError(self.name, lineno, f"{col}: empty")
        if _FLOAT_RE.fullmatch(text):
            value = float(text)
            if not math.isfinite(value):
                raise InputError(self.name, lineno, f"{col}: {_show(text)} overflows float64 (not finite)")
            return value
        try:
            value = float(text)
        except ValueError:
            value = None
        if value is not None and not math.isfinite(value):
            raise InputError(self.name, lineno, f"{col}: {_show(text)} is not finite (NaN/inf not allowed)")
        raise InputError(self.name, lineno, f"{col}: {_show(text)} is not a decimal number")


def _stream_lines(stream, name: str) -> Iterator[tuple[int, str]]:
    """(line number, line) from a text or binary stream, one ``readline`` at a time.

    Lines lose their ``\\n`` and one ``\\r`` before it; a byte-order mark at
    the start of line 1 is dropped; bytes are decoded as strict UTF-8.
    """
    lineno = 0
    while True:
        try:
            raw = stream.readline()
        except UnicodeDecodeError as exc:
            raise InputError(name, lineno + 1, f"not valid UTF-8 ({exc.reason})") from None
        if not raw:
            return
        lineno += 1
        if isinstance(raw, bytes):
            if raw.endswith(b"\n"):
                raw = raw[:-1]
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise InputError(name, lineno, f"not valid UTF-8 ({exc.reason})") from None
        else:
            line = raw[:-1] if raw.endswith("\n") else raw
        if lineno == 1 and line.startswith("\ufeff"):
            line = line[1:]
        if line.endswith("\r"):
            line = line[:-1]
        yield lineno, line


class TapeStream:
    """Streaming reader of a ``spintrack-tape/1`` tape (e.g. standard input).

    The header is read and checked when the object is made, so
    :attr:`metadata`, :attr:`epoch` and :attr:`columns` are available before
    any row. Iterating yields :class:`TapeRow` objects as their lines arrive
    (one ``readline`` per row; nothing waits for end of file). Errors raise
    :class:`InputError` at the offending row, after the good rows before it
    were yielded. Single pass: a second iteration continues where the first
    stopped.

    >>> import io
    >>> s = TapeStream(io.StringIO("# format: spintrack-tape/1\\n# epoch: 1968-09-25T02:55:26Z\\n"
    ...                            "set,t,kind\\n1,0.5,sun\\n"))
    >>> s.epoch, [(r.set_id, r.t, r.kind, r.line) for r in s]
    ('1968-09-25T02:55:26Z', [(1, 0.5, 'sun', 4)])
    """

    def __init__(self, stream, name: str = "<stdin>"):
        self.name = str(name)
        self._lines = _stream_lines(stream, self.name)
        header = _Header(self.name)
        last = 0
        for lineno, line in self._lines:
            last = lineno
            if header.feed(line, lineno):
                break
        else:
            header.finish(last)
        self.metadata: dict[str, str] = header.metadata
        self.epoch: str = header.metadata["epoch"]
        self.columns: list[str] = header.columns
        self.column_line: int = header.column_line
        self._rows = _Rows(self.name, header)

    def __iter__(self) -> Iterator[TapeRow]:
        rows = self._rows
        for lineno, line in self._lines:
            row = rows.parse(line, lineno)
            if row is not None:
                yield row

    def read_all(self) -> Tape:
        """The remaining rows as a :class:`Tape`."""
        return Tape.from_rows(self.epoch, self.metadata, self)


def iter_tape(stream, name: str = "<stdin>") -> TapeStream:
    """Start streaming a tape from ``stream`` (text or binary): see :class:`TapeStream`.

    Usage: ``ts = iter_tape(sys.stdin); ts.metadata; for row in ts: ...``.
    A text stream in universal-newline mode (like ``sys.stdin``) also splits
    lines at a lone ``\\r``; pass ``sys.stdin.buffer`` for byte-exact lines.
    """
    return TapeStream(stream, name)


# ---------------------------------------------------------------------------
# Whole-file reader
# ---------------------------------------------------------------------------

_NOT_FLOAT_CHARS = str.maketrans("", "", "0123456789eE+-.")
_NOT_INT_CHARS = str.maketrans("", "", "0123456789+-")


def _read_bytes(path) -> tuple[bytes, str]:
    if str(path) == "-":
        return sys.stdin.buffer.read(), "<stdin>"
    name = str(path)
    try:
        return Path(path).read_bytes(), name
    except OSError as exc:
        raise InputError(name, None, f"cannot read: {exc.strerror or exc}") from None


def read_tape(path) -> Tape:
    """Read a whole ``spintrack-tape/1`` file (``'-'`` reads standard input).

    Vectorised fast path for clean files; anything unusual (spaces around
    fields, blank lines, errors) goes through the line-by-line reference
    parser of :class:`TapeStream`, which gives the exact error and line.
    Raises :class:`InputError`.
    """
    data, name = _read_bytes(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return _slow_read(data, name)
    header = _Header(name)
    pos, lineno, body = 0, 0, None
    while True:
        nl = text.find("\n", pos)
        line = text[pos:] if nl < 0 else text[pos:nl]
        if nl < 0 and not line:
            break
        lineno += 1
        if line.endswith("\r"):
            line = line[:-1]
        if header.feed(line, lineno):
            body = "" if nl < 0 else text[nl + 1:]
            break
        if nl < 0:
            break
        pos = nl + 1
    if body is None:
        header.finish(lineno)
    arrays = _fast_body(body, header)
    if arrays is None:
        return _slow_read(data, name)
    return Tape(header.metadata["epoch"], header.metadata, *arrays)


def _slow_read(data: bytes, name: str) -> Tape:
    return TapeStream(io.BytesIO(data), name).read_all()


def _float_column(col: list[str], optional: bool) -> np.ndarray | None:
    """float64 of clean decimal strings ('' is NaN when optional), or None when anything is unusual."""
    n = len(col)
    if optional and not any(col):
        return np.full(n, np.nan)
    if "".join(col).translate(_NOT_FLOAT_CHARS):
        return None  # spaces, letters (nan, inf), underscores, non-ASCII digits...
    try:
        if optional and "" in col:
            present = np.fromiter(map(bool, col), bool, n)
            values = np.full(n, np.nan)
            values[present] = np.fromiter(map(float, compress(col, present.tolist())), np.float64)
        else:
            values = np.fromiter(map(float, col), np.float64, n)
    except ValueError:
        return None
    # Only [0-9eE+-.] got here, so NaN means empty; infinity means overflow.
    return None if np.isinf(values).any() else values


def _fast_body(body: str, header: _Header):
    """Arrays (set, t, kind, width, amplitude) of a clean body, else None."""
    idx = header.index
    ncols = len(header.columns)
    if body.endswith("\n"):
        body = body[:-1]
    if not body:
        return (np.zeros(0, np.int64), np.zeros(0), np.zeros(0, _KIND_DTYPE), np.zeros(0), np.zeros(0))
    if "\r" in body:
        body = body.replace("\r\n", "\n")
    if body.startswith("#") or "\n#" in body:
        return None
    lines = body.split("\n")
    n = len(lines)
    if set(map(str.count, lines, repeat(","))) != {ncols - 1}:
        return None  # wrong field count or blank lines
    flat = body.replace("\n", ",").split(",")

    def column(name):
        return flat[idx[name]::ncols]

    set_col = column("set")
    if "".join(set_col).translate(_NOT_INT_CHARS):
        return None
    try:
        set_id = np.fromiter(map(int, set_col), np.int64, n)
    except (ValueError, OverflowError):
        return None
    t = _float_column(column("t"), optional=False)
    if t is None or (n > 1 and bool((t[1:] < t[:-1]).any())):
        return None
    kind_col = column("kind")
    if not set(kind_col) <= _KIND_SET:
        return None
    kind = np.array(kind_col, dtype=_KIND_DTYPE)
    width = _float_column(column("width"), True) if "width" in idx else np.full(n, np.nan)
    amplitude = _float_column(column("amplitude"), True) if "amplitude" in idx else np.full(n, np.nan)
    if width is None or amplitude is None:
        return None
    return set_id, t, kind, width, amplitude


# ---------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------


def _check_tape(tape: Tape) -> None:
    """ValueError unless ``tape`` can be written and read back unchanged."""
    parse_epoch(tape.epoch)
    if not np.isfinite(tape.t).all():
        raise ValueError("Tape.t holds NaN or infinite values")
    if len(tape) > 1 and bool((tape.t[1:] < tape.t[:-1]).any()):
        i = int(np.flatnonzero(tape.t[1:] < tape.t[:-1])[0]) + 1
        raise ValueError(f"Tape.t goes backwards at row {i}: {tape.t[i]!r} after {tape.t[i - 1]!r}")
    bad_kinds = set(np.unique(tape.kind).tolist()) - _KIND_SET
    if bad_kinds:
        raise ValueError(f"Tape.kind holds unknown kinds {sorted(bad_kinds)}")
    for name in ("width", "amplitude"):
        if np.isinf(getattr(tape, name)).any():
            raise ValueError(f"Tape.{name} holds infinite values")
    for key, value in tape.metadata.items():
        key, value = str(key), str(value)
        if not key or key != key.strip() or ":" in key or "\n" in key or "\r" in key:
            raise ValueError(f"metadata key {key!r} cannot be written as '# key: value'")
        if value != value.strip() or "\n" in value or "\r" in value:
            raise ValueError(f"metadata value {value!r} (key {key!r}) cannot be written on one header line")


def _header_items(tape: Tape) -> list[tuple[str, str]]:
    items = [(str(k), str(v)) for k, v in tape.metadata.items()]
    fixed = {"format": TAPE_FORMAT, "epoch": tape.epoch}
    items = [(k, fixed.get(k, v)) for k, v in items]
    keys = {k for k, _ in items}
    missing = [(k, v) for k, v in fixed.items() if k not in keys]
    return missing + items


def format_tape(tape: Tape) -> str:
    """The text of ``tape`` as ``spintrack-tape/1`` (floats in shortest round-trip form)."""
    _check_tape(tape)
    out = [f"# {k}: {v}\n" for k, v in _header_items(tape)]
    out.append(",".join(COLUMNS) + "\n")

    def floats(values: np.ndarray) -> list[str]:
        return ["" if x != x else repr(x) for x in values.tolist()]

    sets = list(map(str, tape.set_id.tolist()))
    ts = list(map(repr, tape.t.tolist()))
    rows = map(",".join, zip(sets, ts, tape.kind.tolist(), floats(tape.width), floats(tape.amplitude)))
    body = "\n".join(rows)
    if body:
        out.append(body + "\n")
    return "".join(out)


def write_tape(path, tape: Tape) -> None:
    """Write ``tape`` as ``spintrack-tape/1``; atomic, ``'-'`` writes standard output.

    Metadata keys are written in order, with ``format`` forced to
    ``spintrack-tape/1`` and ``epoch`` to ``tape.epoch``. ``read_tape`` of
    the result gives back ``tape`` bit for bit. Raises ``ValueError`` (and
    writes nothing) for a tape that would not read back.
    """
    text = format_tape(tape)
    write_text(path, text)


# ---------------------------------------------------------------------------
# Legacy SCAT tape
# ---------------------------------------------------------------------------

_US = 1_000_000
_DAY_US = 86_400 * _US
_FIXED_RE = re.compile(r"([+-]?)([0-9]*)(?:\.([0-9]*))?", re.ASCII)
_SCAT_HEADER_WIDTH = 6 + 3 + 6 + 5 + 5 + 12  # (6X, I3, I6, 2I5, F12.6)
_SCAT_PER_RECORD = 8
_SCAT_ITEM_WIDTH = 10 + 5  # F10.6, I5
_MAX_F10_US = 1000 * _US  # F10.6 holds up to 999.999999


def _fortran_int(field_text: str, what: str, name: str, lineno: int) -> int:
    """A Fortran I field read with blanks ignored at the ends (BN); empty is refused."""
    text = field_text.strip(" ")
    if not _INT_RE.fullmatch(text):
        shown = "blank" if not text else f"{_show(field_text)} is not an integer"
        raise InputError(name, lineno, f"{what}: {shown}")
    return int(text)


def _fortran_fixed_us(field_text: str, what: str, name: str, lineno: int) -> int:
    """A Fortran F(w.6) field as integer microseconds.

    With a decimal point the value is taken as written (digits beyond the
    sixth decimal must be zeros); without one the Fortran rule applies: the
    last six digits are the decimals ("1500000" in F10.6 reads as 1.5).
    """
    text = field_text.strip(" ")
    m = _FIXED_RE.fullmatch(text)
    if not text or m is None or not (m.group(2) or m.group(3)):
        shown = "blank" if not text else f"{_show(field_text)} is not a fixed-point number"
        raise InputError(name, lineno, f"{what}: {shown}")
    sign = -1 if m.group(1) == "-" else 1
    whole, frac = m.group(2) or "0", m.group(3)
    if frac is None:
        return sign * int(whole)
    if frac[6:].strip("0"):
        raise InputError(name, lineno, f"{what}: {_show(field_text)} is finer than a microsecond")
    return sign * (int(whole) * _US + int(frac[:6].ljust(6, "0")))


def _decode_lines(data: bytes, name: str) -> list[str]:
    lines = data.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    out = []
    for i, raw in enumerate(lines, start=1):
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            raise InputError(name, i, "not ASCII text") from None
        out.append(line[:-1] if line.endswith("\r") else line)
    return out


def read_scat_tape(path, date: str) -> Tape:
    """Read a legacy SCAT tape (seed 001, end of Chapter 3 section I.B).

    ``date`` (``YYYY-MM-DD``, UTC) is the calendar day of the first set's
    start, which the tape does not hold. The tape epoch is that date plus the
    first set's start time; ``t`` = set start + transit time, in seconds
    after the epoch, computed in integer microseconds and divided once (so
    ``t * 1e6`` rounds back to the tape's microseconds). Width -100 gives a
    ``sun`` row (width NaN); any other width a ``pulse`` with width in
    seconds. Amplitude is NaN (not on the tape).

    Midnight: a set whose start time of day is earlier than the previous
    set's is taken to start on the next day, so a tape may run past midnight
    (and a set may cross it) as long as consecutive set starts are less than
    24 h apart.

    Layout accepted: one record per line; a record may be shorter than its
    format (missing columns are blanks, as Fortran pads short records) but a
    field the format needs may not be blank; columns 1-6 of a set header
    (6X) are skipped; text beyond the fields in use, a negative transit time,
    an hour/minute/second out of range, a negative width other than -100,
    time going backwards or a file ending inside a set are refused with
    :class:`InputError`. Blank lines are allowed only at the end of the file.
    """
    try:
        day = datetime.strptime(date, "%Y-%m-%d").replace(tzinfo=timezone.utc)
    except ValueError:
        raise ValueError(f"date {date!r} is not YYYY-MM-DD") from None
    data, name = _read_bytes(path)
    lines = _decode_lines(data, name)
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise InputError(name, 1, "empty SCAT tape (no data-set header)")

    set_ids: list[int] = []
    t_us: list[int] = []
    width_us: list[int] = []
    epoch_us = None  # time of day of the first set start, microseconds
    day_offset_us = 0
    prev_start_tod = None
    last_t, last_line = None, None
    i = 0
    while i < len(lines):
        lineno = i + 1
        line = lines[i]
        if not line.strip():
            raise InputError(name, lineno, "blank line inside the tape (a data-set header was expected)")
        rec = line.ljust(_SCAT_HEADER_WIDTH)
        if rec[_SCAT_HEADER_WIDTH:].strip():
            raise InputError(name, lineno, "text after column 37 of a data-set header (6X,I3,I6,2I5,F12.6)")
        set_no = _fortran_int(rec[6:9], "set number (I3, columns 7-9)", name, lineno)
        count = _fortran_int(rec[9:15], "number of transits (I6, columns 10-15)", name, lineno)
        hours = _fortran_int(rec[15:20], "start hours (I5, columns 16-20)", name, lineno)
        minutes = _fortran_int(rec[20:25], "start minutes (I5, columns 21-25)", name, lineno)
        sec_us = _fortran_fixed_us(rec[25:37], "start seconds (F12.6, columns 26-37)", name, lineno)
        if count < 0:
            raise InputError(name, lineno, f"negative number of transits {count}")
        if not (0 <= hours <= 23 and 0 <= minutes <= 59 and 0 <= sec_us < 60 * _US):
            raise InputError(
                name, lineno,
                f"start time {hours}h {minutes}m {sec_us / _US}s is not a time of day",
            )
        start_tod = (hours * 3600 + minutes * 60) * _US + sec_us
        if epoch_us is None:
            epoch_us = start_tod
        elif start_tod < prev_start_tod:
            day_offset_us += _DAY_US
        prev_start_tod = start_tod
        start_us = day_offset_us + start_tod - epoch_us
        header_line = lineno
        i += 1
        remaining = count
        while remaining > 0:
            if i >= len(lines):
                raise InputError(
                    name, header_line,
                    f"end of file inside set {set_no}: header promises {count} transits, "
                    f"found {count - remaining}",
                )
            lineno = i + 1
            take = min(remaining, _SCAT_PER_RECORD)
            rec = lines[i].ljust(take * _SCAT_ITEM_WIDTH)
            if rec[take * _SCAT_ITEM_WIDTH:].strip():
                raise InputError(
                    name, lineno,
                    f"text after the {take} transit(s) this record should hold (8(F10.6,I5))",
                )
            for j in range(take):
                item = rec[j * _SCAT_ITEM_WIDTH:(j + 1) * _SCAT_ITEM_WIDTH]
                col = j * _SCAT_ITEM_WIDTH + 1
                dt = _fortran_fixed_us(item[:10], f"transit time (F10.6, columns {col}-{col + 9})", name, lineno)
                width = _fortran_int(item[10:], f"width (I5, columns {col + 10}-{col + 14})", name, lineno)
                if dt < 0:
                    raise InputError(name, lineno, f"transit time {dt / _US} s is before the set start")
                if width < 0 and width != -100:
                    raise InputError(name, lineno, f"negative width {width} us (only -100, a sun pulse)")
                t = start_us + dt
                if last_t is not None and t < last_t:
                    raise InputError(
                        name, lineno,
                        f"transit time goes backwards ({t / _US} s after {last_t / _US} s at line {last_line})",
                    )
                last_t, last_line = t, lineno
                set_ids.append(set_no)
                t_us.append(t)
                width_us.append(width)
            remaining -= take
            i += 1

    epoch = format_epoch(day + timedelta(microseconds=epoch_us))
    w = np.asarray(width_us, dtype=np.int64)
    sun = w == -100
    return Tape(
        epoch=epoch,
        metadata={"format": TAPE_FORMAT, "epoch": epoch},
        set_id=np.asarray(set_ids, dtype=np.int64),
        t=np.asarray(t_us, dtype=np.int64) / _US,
        kind=np.where(sun, "sun", "pulse").astype(_KIND_DTYPE),
        width=np.where(sun, np.nan, w / _US),
        amplitude=np.full(len(w), np.nan),
    )


def _fixed(us: int, width: int) -> str:
    """Fortran F(width).6 output of a non-negative microsecond count."""
    text = f"{us // _US}.{us % _US:06d}"
    if len(text) > width:
        raise ValueError(f"{us / _US} s does not fit F{width}.6")
    return text.rjust(width)


def format_scat_tape(tape: Tape) -> str:
    """The text of ``tape`` as a SCAT tape; see :func:`write_scat_tape`."""
    _check_tape(tape)
    if len(tape) == 0:
        raise ValueError("a SCAT tape needs at least one transit (its first set fixes the epoch)")
    other = sorted(set(tape.kind.tolist()) - {"pulse", "sun"})
    if other:
        raise ValueError(f"SCAT tapes hold only pulse and sun rows, not {other}; select them out first")
    epoch = parse_epoch(tape.epoch)
    epoch_tod = ((epoch.hour * 60 + epoch.minute) * 60 + epoch.second) * _US + epoch.microsecond
    t_us = np.rint(tape.t * _US).astype(np.int64)
    is_sun = tape.kind == "sun"
    pulse_width = tape.width[~is_sun]
    if np.isnan(pulse_width).any():
        raise ValueError("a pulse row without width cannot be written to a SCAT tape")
    w_us = np.where(is_sun, -100, np.rint(np.where(is_sun, 0.0, tape.width) * _US)).astype(np.int64)
    if (w_us[~is_sun] < 0).any() or (w_us > 99999).any():
        raise ValueError("SCAT widths must be 0..99999 microseconds for pulses (I5)")

    # Contiguous data sets in order of appearance.
    change = np.flatnonzero(tape.set_id[1:] != tape.set_id[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(tape)]])
    set_numbers = tape.set_id[starts].tolist()
    if len(set(set_numbers)) != len(set_numbers):
        raise ValueError("the rows of each data set must be contiguous for a SCAT tape")
    out = []
    prev_start = None
    for set_no, a, b in zip(set_numbers, starts.tolist(), ends.tolist()):
        if not -99 <= set_no <= 999:
            raise ValueError(f"set number {set_no} does not fit I3")
        # The first set starts at the epoch, so the reader gives the same epoch back,
        # unless its transits would not fit F10.6 from there (then at its first transit).
        start = int(t_us[a])
        if prev_start is None:
            if start < 0:
                raise ValueError("the first data set has transits before the tape epoch")
            if int(t_us[b - 1]) < _MAX_F10_US:
                start = 0
        if prev_start is not None and start - prev_start >= _DAY_US:
            raise ValueError("consecutive data sets start 24 h or more apart: the day would be lost")
        prev_start = start
        tod = (epoch_tod + start) % _DAY_US
        hours, rest = divmod(tod, 3600 * _US)
        minutes, sec_us = divmod(rest, 60 * _US)
        count = b - a
        if count > 999999:
            raise ValueError(f"set {set_no} has {count} transits, more than I6 holds")
        out.append(f"{'':6}{set_no:3d}{count:6d}{hours:5d}{minutes:5d}{_fixed(sec_us, 12)}\n")
        items = [
            f"{_fixed(int(t_us[k]) - start, 10)}{int(w_us[k]):5d}" for k in range(a, b)
        ]
        for r in range(0, count, _SCAT_PER_RECORD):
            out.append("".join(items[r:r + _SCAT_PER_RECORD]) + "\n")
    return "".join(out)


def write_scat_tape(path, tape: Tape) -> None:
    """Write ``tape`` as a legacy SCAT tape (atomic; ``'-'`` writes standard output).

    Times are rounded to the microsecond, pulse widths to whole microseconds;
    sun rows are written with width -100; amplitudes and metadata other than
    the epoch are not representable and are dropped. The calendar date is
    not written: read back with ``read_scat_tape(path, tape.epoch[:10])``.
    The first data set starts at the tape epoch (so the epoch survives a
    round trip), every later set at its first transit; if the first set's
    transits lie 1000 s or more after the epoch (beyond F10.6), it too starts
    at its first transit, and reading back gives a later epoch with the same
    absolute times. Each set's rows must
    be contiguous, and only ``pulse`` and ``sun`` rows are allowed. Raises
    ``ValueError`` (and writes nothing) otherwise.
    """
    write_text(path, format_scat_tape(tape))
