"""The ``spintrack-tape/1`` reader: whole file (:func:`read_tape`) and streaming (:func:`iter_tape`).

The format is that of :mod:`spintrack.filters.io.tape` (``shared/spec/formats.md``
section 2). Reading rules (every violation raises
:class:`spintrack.models.errors.InputError` naming the file, the 1-based
physical line and the reason):

- Header lines start with ``#`` and hold ``key: value``; ``format``
  (exactly ``spintrack-tape/1``) and ``epoch``
  (:func:`~spintrack.filters.io.tape.parse_epoch`) are required, other keys
  are kept in :attr:`Tape.metadata <spintrack.filters.io.tape.Tape.metadata>`.
  A ``#`` line that is not ``key: value``, or a key given twice, is refused.
  Blank lines are skipped anywhere; a leading UTF-8 byte-order mark is
  ignored; a ``\\r`` before the ``\\n`` is dropped.
- The first line that is neither blank nor ``#`` names the columns, in any
  order. ``set``, ``t`` and ``kind`` are required; ``width`` and
  ``amplitude`` may be absent (NaN). Unknown columns are ignored.
- Fields are split on ``,`` (no quoting) and may carry spaces or tabs
  around them. Numbers are plain decimal (``[+-]digits[.digits][e[+-]digits]``);
  NaN, infinities and numbers that overflow float64 are refused; an empty
  ``width``/``amplitude`` is NaN. ``t`` must never decrease. After the
  column line a line starting with ``#`` is refused (metadata after the
  data would be lost).

The line-by-line reference parser (:class:`TapeStream`) gives the exact error
and line; :func:`read_tape` and :class:`TapeBlocks` read a file in blocks of
whole lines (bounded memory), each by a vectorised fast path when it is clean
and by the reference parser for anything unusual.
"""
from __future__ import annotations

import io
import math
import re
import sys
from itertools import compress, repeat
from typing import Iterator

import numpy as np

from spintrack.filters.io.tape import (_INT_RE, _KIND_DTYPE, _KIND_SET, _NAN, _SPACES, COLUMNS, KINDS,
                                       REQUIRED_COLUMNS, TAPE_FORMAT, Tape, TapeRow, _show,
                                       parse_epoch)
from spintrack.models.errors import InputError, cannot_read

# ---------------------------------------------------------------------------
# Line-level parsing shared by the whole-file and the streaming reader
# ---------------------------------------------------------------------------

_FLOAT_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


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
        idx = self.index = header.index
        self.i_set, self.i_t, self.i_kind = idx["set"], idx["t"], idx["kind"]
        self.i_width = idx.get("width")
        self.i_amp = idx.get("amplitude")
        # Known columns in file order, so the first bad field on a line is reported.
        self.order = sorted(idx.items(), key=lambda kv: kv[1])
        self.last_t = -math.inf
        self.last_line: int | None = None
        self.check_order = True              # False: the caller orders the rows (LiveRows)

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
        if self.check_order and t < self.last_t:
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


def _stream_lines(stream, name: str, start: int = 0) -> Iterator[tuple[int, str]]:
    """(line number, line) from a text or binary stream, one ``readline`` at a time.

    Lines lose their ``\\n`` and one ``\\r`` before it; a byte-order mark at
    the start of line 1 is dropped; bytes are decoded as strict UTF-8. A line of a binary
    stream that is not UTF-8 comes as an :class:`InputError` in place of its text (raised by
    the reader at that line; the lines after it can still be read). ``start``: the lines before the
    stream's first (a block of a file, :class:`TapeBlocks`).
    """
    lineno = start
    while True:
        try:
            raw = stream.readline()
        except UnicodeDecodeError as exc:
            raise InputError(name, lineno + 1, f"cannot read: not UTF-8 text ({exc.reason})") from None
        if not raw:
            return
        lineno += 1
        if isinstance(raw, bytes):
            if raw.endswith(b"\n"):
                raw = raw[:-1]
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                yield lineno, InputError(name, lineno, f"cannot read: not UTF-8 text (byte 0x{raw[exc.start]:02X} at "
                                                       f"column {exc.start + 1})")
                continue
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
            if isinstance(line, InputError):
                raise line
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
        return _parsed(self._rows, self._lines)

    def read_all(self) -> Tape:
        """The remaining rows as a :class:`Tape`."""
        return Tape.from_rows(self.epoch, self.metadata, self)


def _parsed(rows: _Rows, lines) -> Iterator[TapeRow]:
    """The rows of ``(line number, line)`` pairs (:func:`_stream_lines`) by the reference parser ``rows``."""
    for lineno, line in lines:
        if isinstance(line, InputError):
            raise line
        row = rows.parse(line, lineno)
        if row is not None:
            yield row


def iter_tape(stream, name: str = "<stdin>") -> TapeStream:
    """Start streaming a tape from ``stream`` (text or binary): see :class:`TapeStream`.

    Usage: ``ts = iter_tape(sys.stdin); ts.metadata; for row in ts: ...``.
    A text stream in universal-newline mode (like ``sys.stdin``) also splits
    lines at a lone ``\\r``; pass ``sys.stdin.buffer`` for byte-exact lines.
    """
    return TapeStream(stream, name)


# ---------------------------------------------------------------------------
# A live feed: bad lines and isolated time jumps skipped and counted
# ---------------------------------------------------------------------------

JUMP_S = 0.5               # a row this much later than the last one of its data set starts a jump
JUMP_CONFIRM_ROWS = 5      # rows in time order from the jump on that confirm it (a new clock)


def _reason(exc: InputError) -> str:
    """The class of a rejected line, for the counts."""
    if exc.reason.startswith("cannot read: not UTF-8 text"):
        return "not valid UTF-8"
    if exc.reason.startswith("t goes backwards"):
        return "t goes backwards"
    return "unparsable line"


class LiveRows:
    """The rows of a live tape stream (:class:`TapeStream`, e.g. ``track -``) that survive what a feed throws at
    it; iterate for the rows (:class:`TapeRow`) in order. Nothing is fatal after the header:

    - a line that does not parse (not UTF-8, a bad field, a wrong field count) is skipped;
    - a row earlier than the last row taken is skipped ("t goes backwards");
    - a row more than :data:`JUMP_S` later than the last row taken *of the same data set* is held: when
      :data:`JUMP_CONFIRM_ROWS` rows in time order from it have come, the jump is a new clock (a gap in the data,
      a clock reset) and the held rows are given on; when a row comes back to the time before the jump first,
      the held rows were an isolated time jump (a corrupt time) and are skipped. A row of a new data set starts
      a new clock at once. At the end of the input, rows still held are given on (the tracker's own rule for
      rows isolated in time, :func:`~spintrack.filters.io.tape.isolated_rows`, decides on them as on a file's).

    On a valid tape (``t`` never decreases) nothing is skipped and the rows are those of :func:`read_tape`.
    Each skipped line calls ``warn(line, message)`` and is counted in :attr:`dropped` (reason -> rows):
    ``"not valid UTF-8"``, ``"unparsable line"``, ``"t goes backwards"``, ``"isolated time jump"``.
    """

    def __init__(self, ts: TapeStream, warn=None):
        self.ts = ts
        self.warn = warn
        self.dropped: dict[str, int] = {}
        self.n_rows = 0                      # rows given on
        ts._rows.check_order = False
        self._last: TapeRow | None = None    # the last row given on
        self._held: list[TapeRow] = []

    def _drop(self, reason: str, line: int, message: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1
        if self.warn is not None:
            self.warn(line, message)

    def __iter__(self) -> Iterator[TapeRow]:
        while True:
            try:
                for row in self.ts:
                    yield from self._take(row)
                break
            except InputError as exc:
                self._drop(_reason(exc), exc.line, str(exc))
        held, self._held = self._held, []
        yield from self._give(held)

    def _give(self, rows: list) -> Iterator[TapeRow]:
        for row in rows:
            self._last = row
            self.n_rows += 1
            yield row

    def _take(self, row: TapeRow) -> Iterator[TapeRow]:
        held, last = self._held, self._last
        name = self.ts.name
        if held:
            if row.t >= held[-1].t:                              # the new clock goes on
                held.append(row)
                if len(held) >= JUMP_CONFIRM_ROWS:
                    self._held = []
                    yield from self._give(held)
                return
            if row.t < held[0].t and row.t >= last.t:            # back on the old clock: the jump was isolated
                for h in held:
                    self._drop("isolated time jump", h.line,
                               f"{name}:{h.line}: t = {h.t!r} is {h.t - last.t:.6g} s after line {last.line} and "
                               f"the times after it continue from before (line {row.line}): an isolated time jump")
                self._held = held = []
        if last is not None and row.t < last.t or held:
            self._drop("t goes backwards", row.line, f"{name}:{row.line}: t goes backwards: {row.t!r} after "
                                                     f"{(held[-1] if held else last).t!r}")
            return
        if last is not None and row.set_id == last.set_id and row.t - last.t > JUMP_S:
            self._held = [row]
            return
        yield from self._give([row])


# ---------------------------------------------------------------------------
# Whole-file reader
# ---------------------------------------------------------------------------

_NOT_FLOAT_CHARS = str.maketrans("", "", "0123456789eE+-.")
_NOT_INT_CHARS = str.maketrans("", "", "0123456789+-")


CHUNK_BYTES = 1 << 20      # a tape file's body is read and parsed in blocks of about this many bytes (whole lines)
_COLUMN_DTYPES = (("set_id", np.int64), ("t", np.float64), ("kind", _KIND_DTYPE), ("width", np.float64),
                  ("amplitude", np.float64))


class TapeBlocks:
    """A ``spintrack-tape/1`` file (``'-'``: standard input) read block by block, in bounded memory.

    The header is read and checked when the object is made (:attr:`metadata`, :attr:`epoch`); iterating
    yields the rows as :class:`Tape` pieces in file order, each the rows of a block of about
    :data:`CHUNK_BYTES` bytes of whole lines (never an empty piece). A block takes the vectorised fast
    path when it is clean and otherwise the line-by-line reference parser of :class:`TapeStream` (which
    gives the exact error and line); the order of ``t`` is checked across blocks. Errors raise
    :class:`InputError` at the offending row, after the pieces before it were yielded. Single pass;
    the file is closed when the iteration ends (or by :meth:`close`). :attr:`n_rows` and :attr:`last_t`
    count what was yielded so far.
    """

    def __init__(self, path, chunk_bytes: int | None = None):
        self.name = "<stdin>" if str(path) == "-" else str(path)
        if str(path) == "-":
            self._file, self._owned = sys.stdin.buffer, False
        else:
            try:
                self._file, self._owned = open(path, "rb"), True
            except OSError as exc:
                raise cannot_read(self.name, exc) from None
        try:
            self._ts = TapeStream(self._file, self.name)
        except BaseException:
            self.close()
            raise
        self.metadata: dict[str, str] = self._ts.metadata
        self.epoch: str = self._ts.epoch
        self.chunk_bytes = int(chunk_bytes or CHUNK_BYTES)
        self.n_rows = 0
        self.last_t = None

    def close(self) -> None:
        if self._owned:
            self._file.close()

    def _read(self) -> bytes:
        try:
            return self._file.read(self.chunk_bytes)
        except OSError as exc:
            raise cannot_read(self.name, exc) from None

    def __iter__(self) -> Iterator[Tape]:
        lineno, rest = self._ts.column_line, b""
        try:
            while True:
                data = self._read()
                block = rest + data
                if data:
                    cut = block.rfind(b"\n") + 1
                    if cut == 0:
                        rest = block
                        continue
                    block, rest = block[:cut], block[cut:]
                if block:
                    piece = self._block(block, lineno)
                    lineno += block.count(b"\n") + (not block.endswith(b"\n"))
                    if len(piece):
                        self.n_rows += len(piece)
                        self.last_t = float(piece.t[-1])
                        yield piece
                if not data:
                    return
        finally:
            self.close()

    def _block(self, block: bytes, before: int) -> Tape:
        """The rows of ``block`` (whole lines; ``before``: the lines before it)."""
        rows = self._ts._rows
        try:
            arrays = _fast_body(block.decode("utf-8"), rows.index, rows.ncols, rows.last_t)
        except UnicodeDecodeError:
            arrays = None
        if arrays is None:
            return Tape.from_rows(self.epoch, self.metadata,
                                  _parsed(rows, _stream_lines(io.BytesIO(block), self.name, before)))
        n = len(arrays[1])
        if n:
            rows.last_t, rows.last_line = float(arrays[1][-1]), before + n
        return Tape(self.epoch, self.metadata, *arrays)


def read_tape(path) -> Tape:
    """Read a whole ``spintrack-tape/1`` file (``'-'`` reads standard input).

    Read block by block (:class:`TapeBlocks`): a vectorised fast path for clean blocks; anything unusual
    (spaces around fields, blank lines, errors) goes through the line-by-line reference parser of
    :class:`TapeStream`, which gives the exact error and line. A file's lines are counted first and the
    columns allocated once (68 bytes a row), so the memory needed is the final arrays and one block's
    parse; standard input's pieces are joined column by column (about 1.5 times the arrays).
    Raises :class:`InputError`.
    """
    blocks = TapeBlocks(path)
    n_max = None if str(path) == "-" else _count_lines(blocks)
    if n_max is None:
        return join_pieces(blocks.epoch, blocks.metadata, list(blocks))
    columns = {name: np.empty(n_max, dtype) for name, dtype in _COLUMN_DTYPES}
    pos, extra = 0, []
    for piece in blocks:
        m = len(piece)
        if extra or pos + m > n_max:       # the file grew while it was read: the rest joined at the end
            extra.append(piece)
            continue
        for name, _ in _COLUMN_DTYPES:
            columns[name][pos:pos + m] = getattr(piece, name)
        pos += m
    for name, col in columns.items():
        columns[name] = col[:pos] if pos > 0.9 * n_max else col[:pos].copy()
    if extra:
        head = Tape(blocks.epoch, blocks.metadata, **columns)
        return join_pieces(blocks.epoch, blocks.metadata, [head] + extra)
    return Tape(blocks.epoch, dict(blocks.metadata), **columns)


def _count_lines(blocks: TapeBlocks) -> int | None:
    """An upper bound of the data rows after the column line (its newlines, plus one), from the file's size
    on disk; None when the file cannot be read from the start again."""
    f = blocks._file
    try:
        if not f.seekable():
            return None
        start = f.tell()
        n = 1
        while chunk := f.read(1 << 24):
            n += chunk.count(b"\n")
        f.seek(start)
    except (OSError, ValueError):
        return None
    return n


def join_pieces(epoch: str, metadata: dict, pieces: list) -> Tape:
    """One :class:`Tape` of the pieces (e.g. of :class:`TapeBlocks`), in order; the pieces are emptied on the way
    (each column is freed once joined)."""
    columns = {}
    for name, dtype in _COLUMN_DTYPES:
        parts = [getattr(p, name) for p in pieces]
        for p in pieces:
            setattr(p, name, None)
        columns[name] = np.concatenate(parts) if parts else np.zeros(0, dtype)
        del parts
    return Tape(epoch, dict(metadata), **columns)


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


def _fast_body(body: str, idx: dict, ncols: int, last_t: float = -math.inf):
    """Arrays (set, t, kind, width, amplitude) of a clean block of whole lines (``last_t``: the time of the row
    before it), else None."""
    if "\r" in body:
        body = body.replace("\r\n", "\n")
    if body.endswith("\n"):
        body = body[:-1]
    if not body:
        return None  # a blank line: the reference parser skips it
    if body.startswith("#") or "\n#" in body:
        return None
    lines = body.split("\n")
    n = len(lines)
    if set(map(str.count, lines, repeat(","))) != {ncols - 1}:
        return None  # wrong field count or blank lines
    del lines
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
    if t is None or t[0] < last_t or (n > 1 and bool((t[1:] < t[:-1]).any())):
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
