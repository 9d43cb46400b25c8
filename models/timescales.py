"""UTC epochs to skyfield times, including the 1960s "rubber-second" UTC.

Tapes give an epoch in UTC (ISO 8601) and times ``t`` in seconds after it
(formats.md section 2).  From 1972 on, UTC = TAI - integer leap seconds and
skyfield's bundled table is used unchanged.  Before 1972 skyfield clamps
TAI - UTC to 10 s, which is wrong by ~3.2 s in September 1968: UTC then ran
at an offset frequency and stepped by fractions of a second, and

    TAI - UTC = A + (MJD - B) * C   seconds          (MJD of the UTC instant)

with the coefficients of the USNO/BIH table ``tai-utc.dat``
(https://maia.usno.navy.mil/ser7/tai-utc.dat, rows 1961 JAN 1 .. 1968 FEB 1).
The values come from ERFA's ``eraDat`` (pyerfa ``erfa.dat(iy, im, id, fd)``,
https://pyerfa.readthedocs.io; its reference 1 is that file), the maintained
copy of the table: given the UTC calendar date and the fraction of the day it
returns TAI - UTC in seconds, the rate term evaluated at the UTC instant.
Times are then built with ``ts.tai_jd(whole, fraction)``, so
TT = TAI + 32.184 s.

Meaning of ``seconds_after``: elapsed SI (TAI) seconds after the epoch
instant, TAI(t) = TAI(epoch) + t.  A 1968 ground clock that counted UTC
seconds would differ by C/86400 = 3.0e-8 of t (0.11 ms per hour), far below
the resolution of a single data set; give each set its own epoch if that
matters.

Worked example (1968-09-25T02:55:26Z, MJD 40124.121829)::

    TAI - UTC = 4.2131700 + (40124.121829 - 39126) * 0.002592 = 6.800302 s
"""
from __future__ import annotations

import re
from datetime import datetime, timedelta, timezone

import erfa
import numpy as np

__all__ = [
    "timescale",
    "tai_minus_utc_s",
    "time_from_utc",
    "utc_iso",
]

DAY_S = 86400.0
MJD_ZERO_JD = 2400000.5
MJD_1972 = 41317  # 1972 JAN 1 = JD 2441317.5: TAI - UTC = 10 s exactly from here on

MJD_1961 = 37300  # 1961 JAN 1: the first row of tai-utc.dat; earlier UTC is refused

_TS = None


def timescale() -> "skyfield.timelib.Timescale":  # noqa: F821
    """The project's skyfield ``Timescale`` (bundled tables, never downloads)."""
    global _TS
    if _TS is None:
        from skyfield.api import load  # builtin=True reads skyfield's own files only

        _TS = load.timescale(builtin=True)
    return _TS


# --------------------------------------------------------------------------
# Calendar helpers (proleptic Gregorian; no dates before 1961 are supported).

def _mjd_of_date(year: int, month: int, day: int) -> int:
    return (datetime(year, month, day) - datetime(1858, 11, 17)).days


def _rubber_coefficients(utc_mjd_day):
    """(a, b) with TAI - UTC = a + b * fd seconds through UTC MJD day ``utc_mjd_day``.

    ``erfa.dat`` (ERFA ``eraDat``, tai-utc.dat rows) at fraction of day 0 and 1:
    before 1972 every step and rate change falls at 0h UTC, so one row holds
    for the whole day and ``b`` is its C (s per day).  Scalars or arrays.
    """
    day = np.asarray(utc_mjd_day, dtype=np.float64)
    if np.any(day < MJD_1961):
        raise ValueError("UTC before 1961-01-01 is not defined (tai-utc.dat starts there)")
    iy, im, iday, _ = erfa.jd2cal(MJD_ZERO_JD, day)
    a = erfa.dat(iy, im, iday, 0.0)
    return a, erfa.dat(iy, im, iday, 1.0) - a


def _rubber_tai_minus_utc(utc_mjd_day, utc_seconds):
    """TAI - UTC (s) at UTC MJD day ``utc_mjd_day`` + ``utc_seconds`` (before 1972).

    ``erfa.dat`` at the UTC calendar date and fraction of day, i.e. the rate
    term at the UTC instant.  Seconds outside [0, 86400) move to the next or
    previous day (so a pre-1972 ``23:59:60.x`` reads as the next day's
    ``00:00:00.x``).  Scalars or arrays.
    """
    day = np.asarray(utc_mjd_day, dtype=np.float64)
    sec = np.asarray(utc_seconds, dtype=np.float64)
    extra = np.floor(sec / DAY_S)
    day, fd = day + extra, np.clip((sec - extra * DAY_S) / DAY_S, 0.0, 1.0)
    if np.any(day < MJD_1961):
        raise ValueError("UTC before 1961-01-01 is not defined (tai-utc.dat starts there)")
    iy, im, iday, _ = erfa.jd2cal(MJD_ZERO_JD, day)
    return erfa.dat(iy, im, iday, fd)


def _rubber_utc_from_tai(tai_day, tai_seconds):
    """UTC (MJD day, seconds of day) at TAI MJD day + seconds, for UTC before 1972.

    Solves TAI = UTC + a + b * UTC/86400 on each UTC date that can hold the
    instant (the TAI date and the day before: TAI - UTC is 1.4 to 9.9 s) and
    keeps the solution that falls inside its date.  Around a step two cases
    need a rule, because the steps fall at 0h UTC:

    * TAI - UTC decreased (1961 AUG 1: -0.05 s, 1968 FEB 1: -0.1 s): UTC
      jumped ahead and the readings just before 0h were skipped, so both dates
      give a solution; the later one is the UTC that was read.
    * TAI - UTC increased (+0.1 s steps, +0.107758 s at 1972 JAN 1): UTC was
      set back and the readings just before 0h repeat; :func:`time_from_utc`
      maps those readings to their first occurrence, and an instant of the
      second occurrence gets the reading of the new row (TAI - its a).

    A solution within 1e-9 s of 0h counts as that day (float64 keeps TAI to
    about 1e-11 s), so a row's first instant reads as that row.
    """
    day = np.asarray(tai_day, dtype=np.float64)
    sec = np.asarray(tai_seconds, dtype=np.float64)
    a0, b0 = _rubber_coefficients(day)
    u0 = (sec - a0) / (1.0 + b0 / DAY_S)          # on the TAI date
    ok0 = u0 >= -1e-9
    prev = np.maximum(day - 1.0, MJD_1961)           # clamp only to evaluate; masked below
    a1, b1 = _rubber_coefficients(prev)
    u1 = (sec + DAY_S - a1) / (1.0 + b1 / DAY_S)   # on the day before
    ok1 = (day - 1.0 >= MJD_1961) & (u1 < DAY_S)
    if np.any(~ok0 & (day - 1.0 < MJD_1961)):
        raise ValueError("UTC before 1961-01-01 is not defined (tai-utc.dat starts there)")
    # neither (second occurrence of repeated readings): the new row, read on the day before
    utc_day = np.where(ok0, day, day - 1.0)
    utc_sec = np.where(ok0, np.maximum(u0, 0.0), np.where(ok1, u1, u0 + DAY_S))
    return utc_day, utc_sec


_ISO = re.compile(
    r"^\s*(\d{4})-(\d{2})-(\d{2})[T ](\d{2}):(\d{2}):(\d{2}(?:\.\d*)?)\s*(Z|z|UTC|([+-])(\d{2}):?(\d{2}))?\s*$"
)


def _utc_parts(epoch):
    """(year, month, day, hour, minute, second float) in UTC.

    Accepts a ``datetime`` (naive means UTC) or an ISO-8601 string; the regex
    path keeps a leap second (``23:59:60``) that ``datetime`` cannot hold, and
    takes a ``+HH:MM`` / ``-HHMM`` offset itself (subtracted from the minutes,
    the seconds kept), so that every Python reads the same strings (3.10's
    ``datetime.fromisoformat`` refuses a fraction of other than 3 or 6 digits).
    """
    if isinstance(epoch, datetime):
        if epoch.tzinfo is not None:
            epoch = epoch.astimezone(timezone.utc)
        return (epoch.year, epoch.month, epoch.day, epoch.hour, epoch.minute,
                epoch.second + epoch.microsecond * 1e-6)
    if not isinstance(epoch, str):
        raise TypeError(f"epoch must be an ISO-8601 string or datetime, not {type(epoch).__name__}")
    m = _ISO.match(epoch)
    if m:
        y, mo, d, h, mi = (int(m.group(i)) for i in range(1, 6))
        s = float(m.group(6))
        minute = datetime(y, mo, d, h, mi)  # validates the calendar fields
        if not 0.0 <= s < 61.0:
            raise ValueError(f"second out of range in {epoch!r}")
        if m.group(8):
            oh, om = int(m.group(9)), int(m.group(10))
            if oh > 23 or om > 59:
                raise ValueError(f"UTC offset out of range in {epoch!r}")
            minute -= (1 if m.group(8) == "+" else -1) * timedelta(hours=oh, minutes=om)
            y, mo, d, h, mi = minute.year, minute.month, minute.day, minute.hour, minute.minute
        return y, mo, d, h, mi, s
    try:
        dt = datetime.fromisoformat(epoch.strip().replace("Z", "+00:00"))
    except ValueError as exc:
        raise ValueError(f"not an ISO-8601 UTC epoch: {epoch!r}") from exc
    return _utc_parts(dt)


def tai_minus_utc_s(utc) -> float:
    """TAI - UTC in seconds at a UTC instant (``datetime`` or ISO string).

    Before 1972: the tai-utc.dat formula via ``erfa.dat`` (module docstring).  From 1972:
    skyfield's leap-second table (integer seconds, returned exactly).
    """
    y, mo, d, h, mi, s = _utc_parts(utc)
    mjd = _mjd_of_date(y, mo, d)
    sod = h * 3600.0 + mi * 60.0 + s
    if mjd < MJD_1972:
        return float(_rubber_tai_minus_utc(mjd, sod))
    t = timescale().utc(y, mo, d, h, mi, s)
    # TAI Julian date minus UTC Julian date, kept as whole + fraction; from 1972 on
    # TAI - UTC is a whole number of seconds, so the float64 rounding (~1e-11 s) is removed.
    whole_utc = mjd + MJD_ZERO_JD
    return float(round((t.whole - whole_utc) * DAY_S + (t.tai_fraction * DAY_S - sod)))


def time_from_utc(epoch_iso, seconds_after=0.0):
    """skyfield ``Time`` at ``seconds_after`` (SI seconds, scalar or array) after a UTC epoch.

    The Time keeps TAI as whole day + fraction, so sub-microsecond steps
    survive (float64 fraction of a day: ~1e-11 s resolution).

    >>> t = time_from_utc("1968-09-25T02:55:26Z", [0.0, 1.0])
    >>> float(round((t[1] - t[0]) * 86400.0, 9))
    1.0
    >>> utc_iso(t[1])
    '1968-09-25T02:55:27.000000Z'
    """
    ts = timescale()
    dt_s = np.asarray(seconds_after, dtype=np.float64)
    y, mo, d, h, mi, s = _utc_parts(epoch_iso)
    mjd = _mjd_of_date(y, mo, d)
    sod = h * 3600.0 + mi * 60.0 + s
    if mjd < MJD_1972:
        tai_minus_utc = float(_rubber_tai_minus_utc(mjd, sod))
        whole = np.float64(mjd + MJD_ZERO_JD)
        fraction = (sod + tai_minus_utc + dt_s) / DAY_S
        if dt_s.ndim:
            whole = np.full(dt_s.shape, whole)
        return ts.tai_jd(whole, fraction)
    t0 = ts.utc(y, mo, d, h, mi, s)
    if dt_s.ndim == 0 and dt_s == 0.0:
        return t0
    whole = np.broadcast_to(t0.whole, dt_s.shape).astype(np.float64)
    return ts.tai_jd(whole, t0.tai_fraction + dt_s / DAY_S)


def _format_utc(mjd_day, sod):
    base = datetime(1858, 11, 17) + timedelta(days=int(mjd_day))
    # Only rubber-second UTC comes here (no leap seconds): 86400 s rounds into the next day.
    stamp = base + timedelta(microseconds=int(round(float(sod) * 1e6)))
    return stamp.strftime("%Y-%m-%dT%H:%M:%S.%f") + "Z"


def utc_iso(time):
    """UTC ISO-8601 string(s) with microseconds, e.g. ``1968-09-25T02:55:26.000000Z``.

    Inverse of :func:`time_from_utc`, using the same rubber-second values
    (``erfa.dat``) before 1972 (skyfield's own ``utc_iso`` would be off by up to 8.6 s there).
    Around a pre-1972 step the reading is the one a UTC clock showed
    (:func:`_rubber_utc_from_tai`): skipped readings are never returned,
    repeated ones are returned for both occurrences.
    """
    whole = np.atleast_1d(np.asarray(time.whole, dtype=np.float64))
    tai_fraction = np.atleast_1d(np.asarray(time.tai_fraction, dtype=np.float64))
    whole, tai_fraction = np.broadcast_arrays(whole, tai_fraction)
    # TAI as an integer MJD day plus seconds of that day.
    day = np.floor(whole - MJD_ZERO_JD)
    sec = (whole - MJD_ZERO_JD - day) * DAY_S + tai_fraction * DAY_S
    extra = np.floor(sec / DAY_S)
    day, sec = day + extra, sec - extra * DAY_S
    tai_mjd = day + sec / DAY_S
    # Before 1972-01-01T00:00:10 TAI the rubber table applies.
    early = tai_mjd < MJD_1972 + 10.0 / DAY_S
    out = []
    skyfield_iso = None
    if np.any(early):
        utc_day, utc_sec = _rubber_utc_from_tai(day[early], sec[early])
        rubber = iter(zip(utc_day, utc_sec))
    for i in range(whole.size):
        if early[i]:
            out.append(_format_utc(*next(rubber)))
        else:
            if skyfield_iso is None:
                iso = time.utc_iso(places=6)
                skyfield_iso = [iso] if isinstance(iso, str) else list(iso)
                if len(skyfield_iso) == 1 and whole.size > 1:
                    skyfield_iso = skyfield_iso * whole.size
            out.append(skyfield_iso[i])
    if getattr(time, "shape", ()) == ():
        return out[0]
    return out
