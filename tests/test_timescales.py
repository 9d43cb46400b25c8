"""Rubber-second UTC (1961-1972) in models/timescales.py against the published table.

Reference, independent of the code under test (which takes its values from
pyerfa's ``erfa.dat``): the rows of the USNO table tai-utc.dat,
https://maia.usno.navy.mil/ser7/tai-utc.dat, transcribed below as printed
(1961 JAN 1 .. 1972 JUL 1), evaluated here with calendar arithmetic:
TAI - UTC = A + (MJD - B) * C seconds, MJD of the UTC instant, each row valid
from its date (0h UTC) to the next row's.
"""
import re
from datetime import datetime, timedelta

import numpy as np
import pytest

from spintrack.models.timescales import tai_minus_utc_s, time_from_utc, timescale, utc_iso

TAI_UTC_DAT = """\
 1961 JAN  1 =JD 2437300.5  TAI-UTC=   1.4228180 S + (MJD - 37300.) X 0.001296 S
 1961 AUG  1 =JD 2437512.5  TAI-UTC=   1.3728180 S + (MJD - 37300.) X 0.001296 S
 1962 JAN  1 =JD 2437665.5  TAI-UTC=   1.8458580 S + (MJD - 37665.) X 0.0011232S
 1963 NOV  1 =JD 2438334.5  TAI-UTC=   1.9458580 S + (MJD - 37665.) X 0.0011232S
 1964 JAN  1 =JD 2438395.5  TAI-UTC=   3.2401300 S + (MJD - 38761.) X 0.001296 S
 1964 APR  1 =JD 2438486.5  TAI-UTC=   3.3401300 S + (MJD - 38761.) X 0.001296 S
 1964 SEP  1 =JD 2438639.5  TAI-UTC=   3.4401300 S + (MJD - 38761.) X 0.001296 S
 1965 JAN  1 =JD 2438761.5  TAI-UTC=   3.5401300 S + (MJD - 38761.) X 0.001296 S
 1965 MAR  1 =JD 2438820.5  TAI-UTC=   3.6401300 S + (MJD - 38761.) X 0.001296 S
 1965 JUL  1 =JD 2438942.5  TAI-UTC=   3.7401300 S + (MJD - 38761.) X 0.001296 S
 1965 SEP  1 =JD 2439004.5  TAI-UTC=   3.8401300 S + (MJD - 38761.) X 0.001296 S
 1966 JAN  1 =JD 2439126.5  TAI-UTC=   4.3131700 S + (MJD - 39126.) X 0.002592 S
 1968 FEB  1 =JD 2439887.5  TAI-UTC=   4.2131700 S + (MJD - 39126.) X 0.002592 S
 1972 JAN  1 =JD 2441317.5  TAI-UTC=  10.0       S + (MJD - 41317.) X 0.0      S
 1972 JUL  1 =JD 2441499.5  TAI-UTC=  11.0       S + (MJD - 41317.) X 0.0      S
"""
MONTHS = {m: i + 1 for i, m in enumerate("JAN FEB MAR APR MAY JUN JUL AUG SEP OCT NOV DEC".split())}
MJD0 = datetime(1858, 11, 17)
DAY = 86400.0


def _rows():
    """(start datetime, A, B, C) per row; the row's JD checked against its calendar date."""
    out = []
    pat = re.compile(r"(\d{4}) (\w{3}) +(\d+) =JD (\d+\.5) +TAI-UTC= +([\d.]+) +S \+ \(MJD - ([\d.]+)\) X ([\d.]+) *S")
    for line in TAI_UTC_DAT.splitlines():
        y, mon, d, jd, a, b, c = pat.match(line.strip()).groups()
        start = datetime(int(y), MONTHS[mon], int(d))
        assert float(jd) - 2400000.5 == (start - MJD0).days, line
        out.append((start, float(a), float(b), float(c)))
    return out


ROWS = _rows()
RUBBER = [r for r in ROWS if r[0] < datetime(1972, 1, 1)]


def _mjd(dt: datetime) -> float:
    delta = dt - MJD0
    return delta.days + (delta.seconds + delta.microseconds * 1e-6) / DAY


def _reference(dt: datetime) -> float:
    """TAI - UTC (s) at UTC ``dt`` from the transcribed table."""
    start, a, b, c = [r for r in ROWS if r[0] <= dt][-1]
    return a + (_mjd(dt) - b) * c


def _iso(dt: datetime) -> str:
    return dt.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _samples():
    """Each row's start, a second before and after, and the middle of its interval."""
    out = []
    for (start, *_), (nxt, *_) in zip(ROWS[:-1], ROWS[1:]):
        out += [start, start + timedelta(seconds=1), start + (nxt - start) / 2]
        if start > ROWS[0][0]:
            out.append(start - timedelta(seconds=1))
    return out


def _tai_minus_utc_of_time(t, dt: datetime) -> float:
    """TAI - UTC carried by a skyfield Time built for UTC ``dt`` (whole + fraction parts)."""
    day = (dt - MJD0).days
    sod = (dt - datetime(dt.year, dt.month, dt.day)).total_seconds()
    return (t.whole - (day + 2400000.5)) * DAY + t.tai_fraction * DAY - sod


@pytest.mark.parametrize("dt", _samples(), ids=lambda d: d.isoformat())
def test_tai_minus_utc_at_every_step_and_rate_change(dt):
    expected = _reference(dt)
    got = tai_minus_utc_s(_iso(dt))
    assert abs(got - expected) <= 1e-9, f"{dt}: {got!r} s, tai-utc.dat {expected!r} s"
    carried = _tai_minus_utc_of_time(time_from_utc(_iso(dt)), dt)
    assert abs(carried - expected) <= 1e-9, f"{dt}: Time carries {carried!r} s, tai-utc.dat {expected!r} s"


def test_daily_1961_to_1972_against_the_table():
    days = [datetime(1961, 1, 1) + timedelta(days=k, hours=h)
            for k in range((datetime(1972, 1, 1) - datetime(1961, 1, 1)).days) for h in (0, 12)]
    diff = np.array([tai_minus_utc_s(_iso(d)) - _reference(d) for d in days])
    assert len(days) == 2 * 4017
    assert np.max(np.abs(diff)) <= 1e-9, (np.max(np.abs(diff)), days[int(np.argmax(np.abs(diff)))])


def test_before_1961_is_refused():
    with pytest.raises(ValueError, match="1961"):
        tai_minus_utc_s("1960-12-31T23:59:59Z")
    with pytest.raises(ValueError, match="1961"):
        time_from_utc("1960-06-01T00:00:00Z")


def test_1972_transition_ten_seconds_exactly():
    assert tai_minus_utc_s("1972-01-01T00:00:00Z") == 10.0
    assert tai_minus_utc_s("1972-01-01T00:00:01Z") == 10.0
    assert tai_minus_utc_s("1972-06-30T23:59:59Z") == 10.0
    assert tai_minus_utc_s("1972-07-01T00:00:00Z") == 11.0          # first leap second
    last = datetime(1971, 12, 31, 23, 59, 59, 999999)
    assert abs(tai_minus_utc_s(_iso(last)) - _reference(last)) <= 1e-9
    # 1972 JAN 1 row minus the 1968 FEB 1 row at MJD 41317: the final step, 0.107758 s.
    step = 10.0 - (4.2131700 + (41317 - 39126) * 0.002592)
    assert abs(step - 0.107758) < 1e-12
    # UTC went back by the step at 24:00:00 of 1971-12-31 (readings 23:59:59.892242 .. 24:00
    # repeat); 1.05 SI s after 23:59:59 is 0.05 s into the repeat, 1.5 s is 0.5 - step into 1972.
    t = time_from_utc("1971-12-31T23:59:59.000000Z", np.array([0.5, 1.05, 1.5]))
    assert utc_iso(t) == ["1971-12-31T23:59:59.500000Z", "1971-12-31T23:59:59.942242Z",
                          "1972-01-01T00:00:00.392242Z"], utc_iso(t)


def _round_trip_epochs():
    out = [d for d in _samples() if d < datetime(1976, 1, 1)]
    for start, *_ in RUBBER[1:] + [ROWS[-2]]:
        out += [start + timedelta(microseconds=u) for u in (-300_000, -1, 1, 50_000, 200_000)]
    rng = np.random.default_rng(19680925)
    span = (datetime(1976, 1, 1) - datetime(1961, 1, 1)).total_seconds()
    out += [datetime(1961, 1, 1) + timedelta(microseconds=int(x)) for x in rng.uniform(0, span * 1e6, 3000)]
    return out


def _skipped(dt: datetime) -> float:
    """Length (s) of the UTC readings skipped just before a step that lowered TAI - UTC, if dt is one."""
    for (prev, *_), (start, *_) in zip(ROWS[:-1], ROWS[1:]):
        drop = _reference(start - timedelta(microseconds=1)) - _reference(start)
        if drop > 0 and start - timedelta(seconds=drop) <= dt < start:
            return drop
    return 0.0


def test_round_trip_1961_to_1975():
    epochs = _round_trip_epochs()
    real = [d for d in epochs if not _skipped(d)]
    assert len(epochs) - len(real) == 2 and len(real) > 3000   # the 1961 AUG 1 and 1968 FEB 1 -1 us
    texts = [_iso(d) for d in real]
    times = [time_from_utc(x) for x in texts]
    back = [utc_iso(t) for t in times]
    bad = [(x, y) for x, y in zip(texts, back) if x != y]
    assert not bad, bad[:5]
    # the array path: all the instants in one Time
    joined = timescale().tai_jd(np.array([t.whole for t in times]), np.array([t.tai_fraction for t in times]))
    assert utc_iso(joined) == texts
    # and the leap seconds of 1972-1975 (skyfield's table) read back as 23:59:60
    for x in ["1972-06-30T23:59:60.500000Z", "1972-12-31T23:59:60.000000Z", "1975-12-31T23:59:60.999999Z"]:
        assert utc_iso(time_from_utc(x)) == x


def test_readings_around_steps():
    # 1968 FEB 1: TAI - UTC fell by 0.1 s, so UTC jumped from 23:59:59.9 to 00:00:00.0.
    t = time_from_utc("1968-01-31T23:59:59.500000Z", np.array([0.0, 0.399999, 0.45]))
    assert utc_iso(t) == ["1968-01-31T23:59:59.500000Z", "1968-01-31T23:59:59.899999Z",
                          "1968-02-01T00:00:00.050000Z"], utc_iso(t)
    # 1965 SEP 1: TAI - UTC rose by 0.1 s, so UTC went back from 24:00:00 to 23:59:59.9.
    t = time_from_utc("1965-08-31T23:59:59.500000Z", np.array([0.45, 0.55, 0.6, 0.65]))
    assert utc_iso(t) == ["1965-08-31T23:59:59.950000Z", "1965-08-31T23:59:59.950000Z",
                          "1965-09-01T00:00:00.000000Z", "1965-09-01T00:00:00.050000Z"], utc_iso(t)


@pytest.mark.parametrize("text", ["1968-09-25T03:55:26.5+01:00", "1968-09-24T21:25:26.5-0530",
                                  "1968-09-25 02:55:26.5 UTC", "1968-09-25T02:55:26.5+00:00"])
def test_an_offset_names_the_same_instant_on_every_python(text):
    """An ISO epoch with a UTC offset is the instant of the same reading less the offset (calendar arithmetic:
    03:55:26.5 at +01:00 and 21:25:26.5 the day before at -05:30 are 02:55:26.5Z), on Python 3.10 too, whose
    ``datetime.fromisoformat`` refuses a 1-digit fraction and whose old fallback therefore failed (issue 17);
    a leap second keeps its 60 under an offset."""
    assert utc_iso(time_from_utc(text)) == "1968-09-25T02:55:26.500000Z"
    assert tai_minus_utc_s(text) == tai_minus_utc_s("1968-09-25T02:55:26.5Z")
    assert utc_iso(time_from_utc("1972-07-01T01:59:60.25+02:00")) == "1972-06-30T23:59:60.250000Z"
