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


def _rubber_tai_minus_utc(utc_mjd_day, utc_seconds):
    """TAI - UTC (s) of rubber-second UTC at UTC MJD day ``utc_mjd_day`` + ``utc_seconds``.

    ``erfa.dat`` (ERFA ``eraDat``, tai-utc.dat rows) at the UTC calendar date
    and fraction of day.  Seconds outside [0, 86400) move to the next or
    previous day (a pre-1972 ``23:59:60.x`` is the next day's ``00:00:00.x``).
    Instants at or after 1972-01-01 UTC get the value at the last instant of
    1971 (9.892242 s), the rubber formula's end, as the inverse in
    :func:`utc_iso` needs.  Scalars or arrays.
    """
    day = np.asarray(utc_mjd_day, dtype=np.float64)
    sec = np.asarray(utc_seconds, dtype=np.float64)
    extra = np.floor(sec / DAY_S)
    day, fd = day + extra, (sec - extra * DAY_S) / DAY_S
    if np.any(day < MJD_1961):
        raise ValueError("UTC before 1961-01-01 is not defined (tai-utc.dat starts there)")
    late = day >= MJD_1972
    day = np.where(late, MJD_1972 - 1, day)
    fd = np.where(late, 1.0, np.clip(fd, 0.0, 1.0))  # clip: rounding of sec - extra * DAY_S
    iy, im, iday, _ = erfa.jd2cal(MJD_ZERO_JD, day)
    return erfa.dat(iy, im, iday, fd)


_ISO = re.compile(
    r"^\s*(\d{4})-(\d{2})-(\d{2})[T ](\d{2}):(\d{2}):(\d{2}(?:\.\d*)?)\s*(Z|z|UTC|\+00:?00)?\s*$"
)


def _utc_parts(epoch):
    """(year, month, day, hour, minute, second float) in UTC.

    Accepts a ``datetime`` (naive means UTC) or an ISO-8601 string; the regex
    path keeps a leap second (``23:59:60``) that ``datetime`` cannot hold.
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
        datetime(y, mo, d, h, mi)  # validates the calendar fields
        if not 0.0 <= s < 61.0:
            raise ValueError(f"second out of range in {epoch!r}")
        return y, mo, d, h, mi, s
    try:
        dt = datetime.fromisoformat(epoch.strip().replace("Z", "+00:00"))
    except ValueError as exc:
        raise ValueError(f"not an ISO-8601 UTC epoch: {epoch!r}") from exc
    return _utc_parts(dt)


def tai_minus_utc_s(utc) -> float:
    """TAI - UTC in seconds at a UTC instant (``datetime`` or ISO string).

    Before 1972: the tai-utc.dat formula via ``erfa.dat`` (module docstring).  From 1972:
    skyfield's leap-second table (integer seconds).
    """
    y, mo, d, h, mi, s = _utc_parts(utc)
    mjd = _mjd_of_date(y, mo, d)
    sod = h * 3600.0 + mi * 60.0 + s
    if mjd < MJD_1972:
        return float(_rubber_tai_minus_utc(mjd, sod))
    t = timescale().utc(y, mo, d, h, mi, s)
    # TAI Julian date minus UTC Julian date, kept as whole + fraction.
    whole_utc = mjd + MJD_ZERO_JD
    return float((t.whole - whole_utc) * DAY_S + (t.tai_fraction * DAY_S - sod))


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
    usec = int(round(float(sod) * 1e6))
    leap = 0
    if usec >= 86_400_000_000:  # only inside a leap second (after 1972)
        leap, usec = 1, usec - 1_000_000
    stamp = base + timedelta(microseconds=usec)
    text = stamp.strftime("%Y-%m-%dT%H:%M:%S.%f")
    if leap:
        text = text[:17] + "60" + text[19:]
    return text + "Z"


def utc_iso(time):
    """UTC ISO-8601 string(s) with microseconds, e.g. ``1968-09-25T02:55:26.000000Z``.

    Inverse of :func:`time_from_utc`, using the same rubber-second values
    (``erfa.dat``) before 1972 (skyfield's own ``utc_iso`` would be off by up to 8.6 s there).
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
    for i in range(whole.size):
        if early[i]:
            # Fixed point: TAI - UTC depends on UTC only through C ~ 3e-8 s/s.
            offset = 10.0
            for _ in range(3):
                offset = float(_rubber_tai_minus_utc(day[i], sec[i] - offset))
            d_i, s_i = day[i], sec[i] - offset
            if s_i < 0.0:
                d_i, s_i = d_i - 1, s_i + DAY_S
            out.append(_format_utc(d_i, s_i))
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
