"""The legacy SCAT tape (seed 001, end of Chapter 3 section I.B): reader and writer.

Per data set a header record ``(6X, I3, I6, 2I5, F12.6)`` -- set number,
number of transits, start time of the set as hours, minutes, seconds of the
day -- then the transits, eight per record, ``8(F10.6, I5)``: time after the
set start (s) and width (microseconds); width -100 marks a sun pulse. See
:func:`read_scat_tape` and :func:`write_scat_tape`; the tape in memory is a
:class:`spintrack.filters.io.tape.Tape`.
"""
from __future__ import annotations

import re
from datetime import datetime, timedelta, timezone

import numpy as np

from spintrack.filters.io.tape import (_INT_RE, _KIND_DTYPE, TAPE_FORMAT, Tape, _check_tape, _read_bytes, _show,
                                       format_epoch, parse_epoch)
from spintrack.models.atomic import write_text
from spintrack.models.errors import InputError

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
        header_line = i + 1
        set_no, count, start_tod = _scat_set_header(lines[i], name, header_line)
        if epoch_us is None:
            epoch_us = start_tod
        elif start_tod < prev_start_tod:
            day_offset_us += _DAY_US
        prev_start_tod = start_tod
        start_us = day_offset_us + start_tod - epoch_us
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
            for dt, width in _scat_transits(lines[i], take, name, lineno):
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


def _scat_set_header(line: str, name: str, lineno: int) -> tuple[int, int, int]:
    """``(set number, number of transits, start time of day in microseconds)`` of a data-set header
    record ``(6X, I3, I6, 2I5, F12.6)``; :class:`InputError` for a blank or malformed record."""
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
    return set_no, count, (hours * 3600 + minutes * 60) * _US + sec_us


def _scat_transits(line: str, take: int, name: str, lineno: int):
    """Yield ``(time after the set start in microseconds, width in microseconds)`` of the ``take``
    transits of one ``8(F10.6, I5)`` record, one at a time (so that the caller's checks and this
    record's errors come in column order); :class:`InputError` for a malformed field."""
    rec = line.ljust(take * _SCAT_ITEM_WIDTH)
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
        yield dt, width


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
