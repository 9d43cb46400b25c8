"""Transit tapes: the :class:`Tape` in memory, its epoch, and the ``spintrack-tape/1`` writer.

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

Its reader, whole-file (:func:`~spintrack.filters.io.tape_reader.read_tape`)
and streaming (:func:`~spintrack.filters.io.tape_reader.iter_tape`), is
:mod:`spintrack.filters.io.tape_reader`, with the reading rules; the legacy
SCAT tape (seed 001, end of Chapter 3 section I.B) is
:mod:`spintrack.filters.io.scat_tape`.
"""
from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Iterable

import numpy as np

from spintrack.models.atomic import write_text
from spintrack.models.errors import InputError, read_input_bytes

TAPE_FORMAT = "spintrack-tape/1"
KINDS = ("pulse", "sun", "earth_in", "earth_out")
COLUMNS = ("set", "t", "kind", "width", "amplitude")
REQUIRED_COLUMNS = ("set", "t", "kind")

_KIND_SET = frozenset(KINDS)
_KIND_DTYPE = "<U9"
_NAN = float("nan")
_SPACES = " \t"

# ---------------------------------------------------------------------------
# Helpers shared by the readers
# ---------------------------------------------------------------------------

_INT_RE = re.compile(r"[+-]?[0-9]+", re.ASCII)


def _show(text: str, limit: int = 40) -> str:
    """A value for an error message: quoted, shortened."""
    if len(text) > limit:
        text = text[:limit] + "..."
    return repr(text)


def _read_bytes(path) -> tuple[bytes, str]:
    """The bytes of ``path`` (``'-'``: standard input) and the name error messages give it."""
    if str(path) == "-":
        return sys.stdin.buffer.read(), "<stdin>"
    name = str(path)
    return read_input_bytes(name), name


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
        self.kind = kind.astype(_KIND_DTYPE, copy=False).reshape(-1)   # no copy of a '<U9' column (36 bytes a row)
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
        """Collect :class:`TapeRow` objects (e.g. from
        :func:`spintrack.filters.io.tape_reader.iter_tape`) into a Tape."""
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
# Rows isolated in time (issue 16, item 2)
# ---------------------------------------------------------------------------

ISOLATION_GAP_S = 60.0     # a gap in time longer than this splits a data set's rows into runs
ISOLATED_MAX_ROWS = 5      # a run of fewer rows than this, away from the set's body, is an outlier


def isolated_rows(set_id, t, gap_s: float = ISOLATION_GAP_S, max_rows: int = ISOLATED_MAX_ROWS) -> np.ndarray:
    """The rows that lie isolated in time, far from the rest of their data set (a boolean mask).

    Each data set's rows, in time order, are split into runs wherever two consecutive rows are more
    than ``gap_s`` apart. The run with the most rows (the first of equals) is the set's body; any other
    run of fewer than ``max_rows`` rows is isolated: a corrupt or stray time (one pulse at t = 1e7 s
    after a pass of 30 s), not data of the set. Longer runs are kept as they are. Identification,
    the batch solve and the tracker leave the isolated rows out and count them.

    >>> isolated_rows([1, 1, 1, 2, 2, 2], [0.0, 0.5, 1e7, 30.0, 30.2, 30.4]).tolist()
    [False, False, True, False, False, False]
    """
    set_id = np.asarray(set_id, dtype=np.int64).reshape(-1)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    out = np.zeros(t.size, dtype=bool)
    if t.size == 0:
        return out
    order = np.lexsort((t, set_id))                       # by set, then time (stable)
    s, ts = set_id[order], t[order]
    starts = np.concatenate([[0], np.flatnonzero((s[1:] != s[:-1]) | (np.diff(ts) > gap_s)) + 1])
    sizes = np.diff(np.append(starts, t.size))
    run_set = s[starts]
    ranked = np.lexsort((starts, -sizes, run_set))        # per set: the most rows first, then the earliest
    body = np.zeros(starts.size, dtype=bool)
    body[ranked[np.concatenate([[True], run_set[ranked][1:] != run_set[ranked][:-1]])]] = True
    out[order] = np.repeat(~body & (sizes < max_rows), sizes)
    return out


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
