"""Time scales (1960s UTC) and apparent directions from the spacecraft.

References are independent of the code under test: the published tai-utc.dat
coefficients, the IERS leap-second count, v/c aberration, the parallax
triangle, asin(R/d), the published 1968 September equinox, the IAU 2006
precession polynomials, and omega x r for a geostationary point.
"""
import time as wallclock
import warnings
from datetime import datetime, timedelta

import numpy as np
import pytest
from skyfield.api import Star

from spintrack.models import ephemeris as E
from spintrack.models.timescales import tai_minus_utc_s, time_from_utc, timescale, utc_iso

ARCSEC = 180.0 / np.pi * 3600.0
C_KM_S = 299792.458


def _mjd(year, month, day, hour=0, minute=0, second=0.0):
    """Modified Julian date by plain calendar arithmetic (MJD 0 = 1858-11-17)."""
    days = (datetime(year, month, day) - datetime(1858, 11, 17)).days
    return days + (hour * 3600 + minute * 60 + second) / 86400.0


def _angle_arcsec(a, b):
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.arctan2(cross, np.sum(a * b, axis=-1)) * ARCSEC


def _star_toward(unit):
    """A fixed (no proper motion, no parallax) skyfield Star in direction ``unit``."""
    unit = np.atleast_2d(unit)
    ra_deg = np.degrees(np.arctan2(unit[:, 1], unit[:, 0])) % 360.0
    dec_deg = np.degrees(np.arcsin(unit[:, 2] / np.linalg.norm(unit, axis=1)))
    return Star(ra_hours=ra_deg / 15.0, dec_degrees=dec_deg,
                ra_mas_per_year=np.zeros_like(ra_deg), dec_mas_per_year=np.zeros_like(ra_deg),
                parallax_mas=np.zeros_like(ra_deg))


EPOCH = "1968-09-25T02:55:26Z"


# ---------------------------------------------------------------- timescales

def test_tai_minus_utc_1968_from_published_coefficients():
    # tai-utc.dat row "1968 FEB 1 ... 4.2131700 S + (MJD - 39126.) X 0.002592 S"
    mjd = _mjd(1968, 9, 25, 2, 55, 26)
    expected = 4.2131700 + (mjd - 39126.0) * 0.002592
    got = tai_minus_utc_s(EPOCH)
    assert abs(got - expected) < 1e-9, f"TAI-UTC {got!r} s, formula {expected!r} s"
    assert 6.80 < got < 6.801, got
    # The Time really carries it: skyfield's own utc() clamps pre-1972 to 10 s.
    ours = time_from_utc(EPOCH)
    clamped = timescale().utc(1968, 9, 25, 2, 55, 26)
    shift = (ours - clamped) * 86400.0
    assert abs(shift - (expected - 10.0)) < 1e-6, f"ours - skyfield = {shift} s"
    # and TT - UTC = 32.184 s + TAI - UTC, from whole + fraction parts.
    utc_whole = int(mjd) + 2400000.5
    tt_minus_utc = (ours.whole - utc_whole) * 86400.0 + ours.tt_fraction * 86400.0 - (mjd - int(mjd)) * 86400.0
    assert abs(tt_minus_utc - (32.184 + expected)) < 1e-6, tt_minus_utc


def test_tai_minus_utc_continuity_across_1972():
    end_1971 = tai_minus_utc_s("1971-12-31T23:59:59.999999Z")
    start_1972 = tai_minus_utc_s("1972-01-01T00:00:00Z")
    day_1971_12_31 = tai_minus_utc_s("1971-12-31T00:00:00Z")
    expected_day = 4.2131700 + (_mjd(1971, 12, 31) - 39126.0) * 0.002592   # 9.889650 s
    assert abs(day_1971_12_31 - expected_day) < 1e-9, day_1971_12_31
    assert start_1972 == 10.0, start_1972
    # The published final step of rubber-second UTC: 0.107758 s at 1972-01-01.
    assert abs((start_1972 - end_1971) - 0.107758) < 1e-6, f"step {start_1972 - end_1971} s"
    # One SI second after 1971-12-31T23:59:59.5 UTC, UTC reads 0.5 + 1 - 0.107758 - 1.
    t = time_from_utc("1971-12-31T23:59:59.5Z", np.array([0.0, 1.0]))
    assert utc_iso(t) == ["1971-12-31T23:59:59.500000Z", "1972-01-01T00:00:00.392242Z"], utc_iso(t)


def test_modern_utc_matches_skyfield_exactly():
    ts = timescale()
    ours = time_from_utc("2017-06-01T12:34:56.789Z")
    theirs = ts.utc(2017, 6, 1, 12, 34, 56.789)
    assert ours.whole == theirs.whole and ours.tt_fraction == theirs.tt_fraction
    assert abs(tai_minus_utc_s(datetime(2017, 6, 1)) - 37.0) < 1e-9  # IERS: 37 s since 2017-01-01
    assert utc_iso(ours) == "2017-06-01T12:34:56.789000Z"


def test_sub_microsecond_steps_and_round_trip():
    dt = np.array([0.0, 1e-7, 2.5e-7, 7200.0])
    t = time_from_utc("1968-09-25T02:55:26.123456Z", dt)
    steps = np.array([(t[i] - t[0]) * 86400.0 for i in range(len(dt))])
    assert np.max(np.abs(steps - dt)) < 1e-9, steps - dt
    assert utc_iso(t[0]) == "1968-09-25T02:55:26.123456Z"
    # 7200 SI seconds are 7200 * (1 - 0.002592/86400) UTC seconds (rubber seconds).
    assert utc_iso(t[3]) == "1968-09-25T04:55:26.123240Z", utc_iso(t[3])


# ---------------------------------------------------------------- ephemeris

def test_loading_is_offline_and_silent(monkeypatch):
    import socket

    import skyfield.iokit

    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(skyfield.iokit, "download", refuse)
    monkeypatch.setattr(socket.socket, "connect", refuse)
    saved = E._EPH
    E._EPH = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            kernel = E.ephemeris()
        assert 399 in kernel and 301 in kernel
        assert E.ephemeris() is kernel  # singleton
        kernel.close()
    finally:
        E._EPH = saved


def test_annual_aberration_about_20_5_arcsec():
    t = time_from_utc(EPOCH)
    eph = E.ephemeris()
    v = eph["earth"].at(t).velocity.km_per_s
    sun = eph["sun"].at(t).position.km - eph["earth"].at(t).position.km
    # 90 deg from the apex and 90 deg from the Sun (keeps deflection ~4 mas).
    u = np.cross(v, sun)
    u /= np.linalg.norm(u)
    expected = np.linalg.norm(v) / C_KM_S * ARCSEC
    star = _star_toward(u)
    got = E.aberration_only_offset_arcsec(star, t)[0]
    assert abs(got - expected) < 0.01, f"aberration {got:.4f} arcsec, v/c {expected:.4f}"
    assert abs(got - 20.5) < 0.4, got   # Earth's speed 29.3..30.3 km/s
    full = _angle_arcsec(E.apparent_star_directions(star, t)[0], u)
    assert abs(full - expected) < 0.02, f"apparent - catalog {full:.4f} arcsec"
    # With the spacecraft's velocity the aberration is |v_earth + v_sc| / c.
    pos, vel = E.spacecraft_geostationary(t, -47.0)
    w = v + vel
    u2 = np.cross(w, sun)
    u2 /= np.linalg.norm(u2)
    got2 = E.aberration_only_offset_arcsec(_star_toward(u2), t, pos, vel)[0]
    expected2 = np.linalg.norm(w) / C_KM_S * ARCSEC
    assert abs(got2 - expected2) < 0.01, f"{got2:.4f} vs {expected2:.4f} arcsec"


def test_sirius_proper_motion_parallax_aberration_by_hand():
    # hip2.dat (van Leeuwen 2007) HIP 32349: RA, Dec (rad), Plx, pmRA*, pmDE (mas, mas/yr), J1991.25
    ra, dec, plx, pmra, pmde = 1.7678185359, -0.2916993748, 379.21, -546.01, -1223.07
    sirius = Star(ra_hours=np.array([np.degrees(ra) / 15.0]), dec_degrees=np.array([np.degrees(dec)]),
                  ra_mas_per_year=np.array([pmra]), dec_mas_per_year=np.array([pmde]),
                  parallax_mas=np.array([plx]), epoch=2448349.0625)
    t = time_from_utc(EPOCH)
    got = E.apparent_star_directions(sirius, t)[0]
    # By hand: linear space motion, barycentric -> geocentric, first-order aberration.
    u0 = np.array([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
    east = np.array([-np.sin(ra), np.cos(ra), 0.0])
    north = np.array([-np.sin(dec) * np.cos(ra), -np.sin(dec) * np.sin(ra), np.cos(dec)])
    years = (t.tt - 2448349.0625) / 365.25
    dist_au = 1.0 / (plx / 1000.0 / ARCSEC)
    mas = 1.0 / 1000.0 / ARCSEC
    p = dist_au * (u0 + (pmra * east + pmde * north) * mas * years)
    earth = E.ephemeris()["earth"].at(t)
    q = p - earth.position.au
    q /= np.linalg.norm(q)
    aberrated = q + earth.velocity.km_per_s / C_KM_S
    aberrated /= np.linalg.norm(aberrated)
    off = _angle_arcsec(got, aberrated)
    moved = _angle_arcsec(got, u0)
    assert off < 0.02, f"skyfield vs hand: {off:.4f} arcsec (total shift from catalog {moved:.2f} arcsec)"


def test_moon_parallax_from_geostationary_orbit():
    t = time_from_utc(EPOCH, np.array([0.0, 6 * 3600.0, 12 * 3600.0]))
    pos, vel = E.spacecraft_geostationary(t, -47.0)
    geo, d_geo = E.apparent_body("moon", t)
    topo, d_topo = E.apparent_body("moon", t, pos)   # no sc velocity: same observer velocity
    eph = E.ephemeris()
    moon_geometric = (eph["moon"] - eph["earth"]).at(t).position.km.T
    r = np.linalg.norm(pos, axis=1)
    # Parallax triangle (Earth centre, spacecraft, Moon): sin p / r = sin z / d_topo.
    z = np.arccos(np.sum(pos * moon_geometric, axis=1) / (r * np.linalg.norm(moon_geometric, axis=1)))
    parallax = np.arcsin(r * np.sin(z) / d_topo) * ARCSEC
    # Both directions carry annual aberration, a conformal map of the sky that
    # scales small angles by (1 - beta . u); here that is ~1 arcsec of ~5 deg.
    beta = eph["earth"].at(t).velocity.km_per_s.T / C_KM_S
    expected = parallax * (1.0 - np.sum(beta * geo, axis=1))
    got = _angle_arcsec(geo, topo)
    assert np.max(np.abs(got - expected)) < 1.0, (
        f"parallax {got / 3600} deg, analytic {expected / 3600} deg, diff {got - expected} arcsec")
    assert np.all(got / 3600.0 < np.degrees(np.arcsin(42164.17 / d_topo))), got / 3600.0


def test_moon_apparent_radius():
    r = E.moon_apparent_radius_deg(384400.0)
    assert abs(r - 0.2590) < 5e-5, r
    assert abs(r - np.degrees(np.arcsin(1737.4 / 384400.0))) < 1e-12


def test_sun_on_the_equator_at_the_1968_september_equinox():
    # Published September equinox 1968: Sep 22 23:26 UT (Meeus/Espenak tables).
    # Cross-check: the 2000 equinox (2000-09-22 17:27 UT) minus 32 tropical
    # years of 365.24219 d lands within ~1 min of it.
    anchored = datetime(2000, 9, 22, 17, 27) - timedelta(days=32 * 365.24219)
    assert abs((anchored - datetime(1968, 9, 22, 23, 26)).total_seconds()) < 20 * 60, anchored
    t = time_from_utc("1968-09-22T23:26:00Z")
    R = E.mean_of_date_rotation(t)
    unit, dist = E.apparent_body("sun", t, rotation=R)
    ra, dec = E.unit_to_radec_deg(unit)
    assert abs(dec) < 0.01, f"Sun dec of date {dec:.5f} deg"
    assert abs(((ra - 180.0 + 180.0) % 360.0) - 180.0) < 0.02, f"Sun RA of date {ra:.5f} deg"
    # In the ICRF the 1968 equinox sits p_A sin(eps) ~ 0.17 deg south of the equator.
    _, dec_icrf = E.unit_to_radec_deg(E.apparent_body("sun", t)[0])
    assert -0.19 < dec_icrf < -0.15, dec_icrf
    assert 1.00 < dist / 149597870.7 < 1.01, dist


def test_mean_of_date_rotation_is_general_precession():
    t = time_from_utc(EPOCH)
    R = E.mean_of_date_rotation(t)
    T = (t.tt - 2451545.0) / 36525.0
    # IAU 2006 (Capitaine et al. 2003): general precession in longitude, precession in declination.
    p_a = 5028.796195 * T + 1.1054348 * T ** 2
    theta_a = 2004.191903 * T - 0.4294934 * T ** 2
    assert abs(p_a - (-50.29 * 31.27)) < 1.0, p_a
    eps0 = np.radians(84381.406 / 3600.0)
    eps_date = np.radians((84381.406 - 46.836769 * T) / 3600.0)

    def ecl_to_equ(lon, eps):
        return np.stack([np.cos(lon), np.sin(lon) * np.cos(eps), np.sin(lon) * np.sin(eps)], axis=-1)

    lon = np.radians([0.0, 60.0, 135.0, 210.0, 300.0])
    v_date = ecl_to_equ(lon, eps0) @ R.T
    # ecliptic longitude in the ecliptic of date
    x = v_date[:, 0]
    y = v_date[:, 1] * np.cos(eps_date) + v_date[:, 2] * np.sin(eps_date)
    dlon = (np.degrees(np.arctan2(y, x) - lon) + 180.0) % 360.0 - 180.0
    dlon_arcsec = dlon * 3600.0
    assert np.max(np.abs(dlon_arcsec - p_a)) < 1.0, f"{dlon_arcsec} vs p_A {p_a:.2f} arcsec"
    pole_shift = _angle_arcsec(R[2], np.array([0.0, 0.0, 1.0]))
    assert abs(pole_shift - abs(theta_a)) < 1.0, f"pole moved {pole_shift:.2f}, theta_A {theta_a:.2f}"
    # The same Time still works for Earth rotation afterwards (skyfield's t.P
    # caching would break t.M), and R is skyfield's mean-of-date frame.
    E.spacecraft_geostationary(t, -47.0)
    from skyfield.framelib import mean_equator_and_equinox_of_date
    assert np.allclose(R, mean_equator_and_equinox_of_date.rotation_at(time_from_utc(EPOCH)), rtol=0, atol=1e-15)


def test_geostationary_radius_speed_and_longitude():
    t = time_from_utc(EPOCH, np.array([0.0, 4000.0, 30000.0]))
    pos, vel = E.spacecraft_geostationary(t, -47.0)
    r = np.linalg.norm(pos, axis=1)
    speed = np.linalg.norm(vel, axis=1)
    omega = 7.292115e-5   # IERS nominal Earth rotation rate, rad/s
    assert np.max(np.abs(r - 42164.17)) < 1e-6, r
    assert np.max(np.abs(speed - omega * 42164.17)) < 1e-5, speed
    assert np.max(np.abs(speed - 3.0747)) < 5e-5, speed
    # Velocity agrees with a central difference of positions.
    h = 0.5
    p_plus, _ = E.spacecraft_geostationary(time_from_utc(EPOCH, np.array([4000.0 + h])), -47.0)
    p_minus, _ = E.spacecraft_geostationary(time_from_utc(EPOCH, np.array([4000.0 - h])), -47.0)
    fd = (p_plus[0] - p_minus[0]) / (2 * h)
    assert np.linalg.norm(fd - vel[1]) < 1e-4, f"finite difference off by {np.linalg.norm(fd - vel[1])} km/s"
    # East longitude -47: right ascension of date = GAST + longitude, on the equator of date.
    of_date = np.einsum("ijn,nj->ni", t.M, pos)
    ra_date = np.degrees(np.arctan2(of_date[:, 1], of_date[:, 0]))
    dlon = (ra_date - t.gast * 15.0 + 47.0 + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(dlon)) < 1e-6, dlon
    assert np.max(np.abs(of_date[:, 2])) < 1e-6, of_date[:, 2]


def test_every_body_and_speed_budget():
    rng = np.random.default_rng(7)
    n = 500
    stars = Star(ra_hours=rng.uniform(0, 24, n), dec_degrees=np.degrees(np.arcsin(rng.uniform(-1, 1, n))),
                 ra_mas_per_year=rng.normal(0, 50, n), dec_mas_per_year=rng.normal(0, 50, n),
                 parallax_mas=rng.uniform(1, 50, n), epoch=2448349.0625)
    t1 = time_from_utc(EPOCH)
    pos1, vel1 = E.spacecraft_geostationary(t1, -47.0)
    times = time_from_utc(EPOCH, np.linspace(0.0, 3600.0, 1000))
    pos, vel = E.spacecraft_geostationary(times, -47.0)
    best_stars, best_body = np.inf, {}
    for _ in range(3):
        start = wallclock.perf_counter()
        u = E.apparent_star_directions(stars, t1, pos1[0] if pos1.ndim > 1 else pos1,
                                       vel1[0] if vel1.ndim > 1 else vel1)
        best_stars = min(best_stars, wallclock.perf_counter() - start)
    assert u.shape == (n, 3) and np.allclose(np.linalg.norm(u, axis=1), 1.0)
    for name in E.BODY_NAMES:
        for _ in range(2):
            start = wallclock.perf_counter()
            unit, dist = E.apparent_body(name, times, pos, vel)
            best_body[name] = min(best_body.get(name, np.inf), wallclock.perf_counter() - start)
        assert unit.shape == (1000, 3) and dist.shape == (1000,) and np.all(np.isfinite(unit)), name
    assert best_stars < 0.050, f"500 stars took {best_stars * 1e3:.1f} ms"
    slowest = max(best_body.values())
    assert slowest < 0.200, f"bodies at 1000 times: {best_body}"
    with pytest.raises(ValueError):
        E.apparent_body("pluto", times)


def test_planet_magnitudes():
    # Skyfield's documented Mallama & Hilton value: Jupiter on 2020-07-31 is V = -2.73.
    jupiter_2020 = E.planet_magnitude("jupiter", time_from_utc("2020-07-31T00:00:00Z"))
    assert abs(jupiter_2020 - (-2.73)) < 0.005, jupiter_2020
    times = time_from_utc(EPOCH, np.array([0.0, 3600.0]))
    pos, _ = E.spacecraft_geostationary(times, -47.0)
    # Physical ranges of each planet's brightness (Astronomical Almanac).
    ranges = {"mercury": (-2.6, 5.8), "venus": (-4.9, -3.8), "mars": (-3.0, 1.9),
              "jupiter": (-2.95, -1.6), "saturn": (-0.6, 1.5)}
    for name, (bright, faint) in ranges.items():
        v = E.planet_magnitude(name, times, pos)
        v_geo = E.planet_magnitude(name, times)
        assert np.all((v > bright) & (v < faint)), (name, v)
        assert np.max(np.abs(v - v_geo)) < 1e-3, (name, v - v_geo)
    with pytest.raises(ValueError):
        E.planet_magnitude("moon", times)
