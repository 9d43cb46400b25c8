"""Bright-star catalogue (spintrack.models.catalog) against the seed's printed tables.

References: seed 001 (NASA CR-105920) Figure 2-3 (eight regularly detected
stars, SAO magnitudes), Table C-I (Tonantzintla B and B-V of 32 stars),
Table C-II (SAO V and SCNS instrument magnitude of the 96 field stars), and
Chapter 2 F (a B-V = 0.62 star is 0.38 mag fainter in instrument magnitude);
analytic proper motion; skyfield's ``Star`` as an independent propagator.
"""
from __future__ import annotations

import os
import time

import numpy as np
import pytest
from scipy import stats

from spintrack.models.errors import InputError
from spintrack.models import catalog as cat
from spintrack.models.seed_tables import load_table

J1968_7_TT = 2451545.0 + (1968.7 - 2000.0) * 365.25  # 1968.7 as a TT JD


@pytest.fixture(scope="module")
def bright():
    return cat.load_bright_stars(4.0)


def _scns_to_hip() -> dict[int, int]:
    names, numbers = cat._star_names()
    return {n: h for h, n in numbers.items()}


def _tonantzintla_v() -> dict[int, float]:
    """Johnson V of the Table C-I stars: B (Tonantzintla) - (B-V)."""
    c1 = load_table("C-I")
    return {int(n): float(b - ci) for n, b, ci in
            zip(c1["star_number"], c1["blue_tonantzintla"], c1["color_index"])}


def _sao_minus_johnson_offset() -> float:
    """Median V(Tonantzintla) - V(SAO) over the 32 Table C-I stars (seed's own numbers)."""
    c2 = load_table("C-II")
    sao = {int(n): float(v) for n, v in zip(c2["star_number"], c2["v_sao"])}
    return float(np.median([v - sao[n] for n, v in _tonantzintla_v().items()]))


# ---------------------------------------------------------------- (1) V magnitudes

def test_figure_2_3_stars_are_bright_and_named(bright):
    fig = load_table("Figure 2-3")
    hips = _scns_to_hip()
    for number, name in zip(fig["star_number"], fig["star_name"]):
        hip = hips[int(number)]
        assert cat.star_name(hip) == name, (number, name, cat.star_name(hip))
        bright.index_of(hip)  # KeyError if not in the V <= 4.0 list


def test_figure_2_3_visual_magnitudes(bright):
    """V from Hp and B-V against the printed (SAO) magnitudes of Figure 2-3.

    Measured V(Hipparcos) - printed SAO: Sirius +0.477, Antares -0.350,
    Fomalhaut -0.160, Adhara -0.151, Wezen -0.151, Mirzam -0.033,
    Nunki -0.096, Dschubba -0.250. Only Mirzam and Nunki meet 0.1 directly.
    The rest are explained by the seed itself: its Table C-I prints the
    Johnson V (Tonantzintla, V = B - (B-V)) of the same stars, and the SAO
    values are 0.13-0.35 mag fainter than that (median -0.14 over all 32
    C-I stars). Against the Johnson V, V(Hipparcos) - V(C-I) is Antares
    -0.020, Fomalhaut -0.030, Adhara -0.021, Nunki -0.026, Dschubba -0.040:
    all inside 0.1. Wezen is not in Table C-I: against SAO + median offset it
    is -0.011. Sirius: Hipparcos Hp (-1.088) is known to be unreliable for
    the brightest star; V(Hipparcos) - V(C-I) = +0.347 (too faint), so for
    Sirius only its rank and a bound on the Hp error are asserted.
    """
    fig = load_table("Figure 2-3")
    hips = _scns_to_hip()
    v_j = _tonantzintla_v()
    offset = _sao_minus_johnson_offset()
    assert -0.20 < offset < -0.08, f"median V(C-I) - V(SAO) = {offset:.3f}"
    for number, name, v_sao in zip(fig["star_number"], fig["star_name"], fig["v_sao"]):
        v = float(bright.v_mag[bright.index_of(hips[int(number)])])
        number = int(number)
        if name == "Sirius":
            continue
        if name in ("Mirzam", "Nunki"):
            assert abs(v - v_sao) < 0.1, f"{name}: V {v:.3f} - SAO {v_sao} = {v - v_sao:+.3f}"
        if number in v_j:
            assert abs(v - v_j[number]) < 0.1, (
                f"{name}: V {v:.3f} - Johnson V(C-I) {v_j[number]:.2f} = {v - v_j[number]:+.3f} "
                f"(SAO {v_sao}: {v - v_sao:+.3f})")
        elif name not in ("Mirzam", "Nunki"):
            expected = v_sao + offset
            assert abs(v - expected) < 0.1, (
                f"{name}: V {v:.3f} - (SAO {v_sao} + C-I offset {offset:+.3f}) = {v - expected:+.3f}")


def test_sirius_rank_and_hp_saturation(bright):
    """Sirius stays star number 1 even with its too-faint Hp (measured +0.347 vs C-I)."""
    i = bright.index_of(32349)
    assert i == 0
    margin = float(bright.v_mag[1] - bright.v_mag[0])
    assert margin > 0.4, f"Sirius only {margin:.3f} mag brighter than HIP {bright.hip[1]}"
    error = float(bright.v_mag[i]) - _tonantzintla_v()[1]
    assert 0.0 < error < 0.4, f"V(Sirius, Hp) - V(C-I) = {error:+.3f}; expected Hp too faint by ~0.35"


def test_v_from_hp_matches_tonantzintla_on_mapped_stars(bright):
    """All Table C-I stars we can name: V(Hipparcos) vs Johnson V(C-I), Sirius excluded (Hp).

    Measured mean -0.027, RMS 0.029 over Antares, Fomalhaut, Adhara, Nunki,
    Dschubba. A zero-point or colour error in the Hp->V table would show here.
    """
    hips = _scns_to_hip()
    v_j = _tonantzintla_v()
    diffs = [float(bright.v_mag[bright.index_of(hips[n])]) - v_j[n] for n in sorted(v_j)
             if n in hips and n != 1]
    assert len(diffs) >= 5
    rms = float(np.sqrt(np.mean(np.square(diffs))))
    assert rms < 0.06, f"RMS V(Hipparcos) - V(C-I) = {rms:.3f} over {len(diffs)} stars: {np.round(diffs, 3)}"


# ---------------------------------------------------------------- (2) colour term

def test_colour_term_fit_reproduces_table_c2_at_rounding_level():
    """Refit from the tables; the module's constants are that fit, residual = rounding.

    Each point carries three 0.01-mag roundings (I, B, B-V): sigma = 0.01 *
    sqrt(3/12) = 0.005 mag; the RMS must not exceed the
    99.9 % chi-square bound for 32 - 3 degrees of freedom. Measured 0.0054.
    """
    coeffs, rms = cat.fit_colour_term()
    np.testing.assert_allclose(coeffs, cat.COLOUR_TERM_COEFFS, atol=5e-5)
    sigma = 0.01 * np.sqrt(3.0 / 12.0)
    dof = 32 - 3
    bound = sigma * np.sqrt(stats.chi2.ppf(0.999, dof) / 32)
    assert rms < bound, f"colour-term fit RMS {rms:.4f} > rounding bound {bound:.4f}"


def test_colour_term_sun_statement():
    """Seed Ch. 2 F: a B-V = 0.62 star is 0.38 mag fainter in instrument magnitude.

    Not used in the fit. Tolerance: 0.005 (printed rounding) + 2 x 0.005 fit RMS.
    """
    value = float(cat.colour_term(0.62))
    assert abs(value - 0.38) < 0.015, f"colour term at B-V 0.62 = {value:.4f}"
    assert float(cat.colour_term(0.0)) == 0.0


def test_instrument_minus_visual_follows_table_c2(bright):
    """Hipparcos B-V of the C-II stars we can map, through our colour term, vs C-II.

    (a) Trend: (I - V_SAO) from C-II minus colour_term(B-V Hipparcos), RMS
        over the 11 mapped stars; contains the SAO - Johnson scatter
        (0.13-0.35 mag, see above). Measured 0.172; bound 0.3 (issue).
    (b) Instrument magnitude itself, V and B-V both from Hipparcos, Sirius
        left out (Hp): measured RMS 0.035. Bound 0.08: Hipparcos vs 1960s
        Johnson V (0.03 RMS, test above), Antares' variability (0.1 mag
        amplitude over 10 stars), fit and rounding (0.005).
    """
    c2 = load_table("C-II")
    ins = {int(n): float(m) for n, m in zip(c2["star_number"], c2["instrument_mag"])}
    sao = {int(n): float(m) for n, m in zip(c2["star_number"], c2["v_sao"])}
    trend, direct = [], []
    for number, hip in sorted(_scns_to_hip().items()):
        i = bright.index_of(hip)
        trend.append((ins[number] - sao[number]) - float(cat.colour_term(bright.b_v[i])))
        if number != 1:
            direct.append(ins[number] - float(bright.instrument_mag[i]))
    assert len(trend) >= 8
    trend_rms = float(np.sqrt(np.mean(np.square(trend))))
    direct_rms = float(np.sqrt(np.mean(np.square(direct))))
    assert trend_rms < 0.3, f"trend RMS {trend_rms:.3f} over {len(trend)} stars"
    assert direct_rms < 0.08, f"instrument-magnitude RMS {direct_rms:.3f}: {np.round(direct, 3)}"


def test_field_population_matches_table_c2(bright):
    """Identification-free check on all 96 C-II stars.

    The distribution of (I - V_SAO) - offset in Table C-II against that of
    colour_term(B-V) of the Hipparcos stars in the field (declination -10 to
    -40 deg at 1968.7, V <= 4.0 + offset): two-sample Kolmogorov-Smirnov.
    Measured D = 0.10, p = 0.66 (93 vs 96 stars).
    """
    c2 = load_table("C-II")
    offset = _sao_minus_johnson_offset()
    dec = np.degrees(np.arcsin(bright.directions_icrs(J1968_7_TT)[:, 2]))
    field = (dec > -40.0) & (dec < -10.0) & (bright.v_mag <= 4.0 + offset)
    ours = cat.colour_term(bright.b_v[field])
    theirs = np.asarray(c2["instrument_mag"] - c2["v_sao"]) - offset
    result = stats.ks_2samp(ours, theirs)
    assert result.pvalue > 0.01, (f"KS D={result.statistic:.3f} p={result.pvalue:.3g} "
                                  f"({field.sum()} field stars vs {len(theirs)})")


def test_v_from_hp_table_values():
    """Bessell (2000) Table 2 nodes: BT-VT 0.50 -> B-V 0.465, V-Hp -0.108."""
    np.testing.assert_allclose(cat.v_from_hp(5.0, 0.465), 5.0 - 0.108, atol=1e-12)
    np.testing.assert_allclose(cat.v_from_hp(5.0, -0.005), 5.0 - 0.011, atol=1e-12)
    assert np.isnan(cat.v_from_hp(5.0, np.nan))


# ---------------------------------------------------------------- (3) proper motion

def _barnard() -> cat.StarCatalog:
    """HIP 87937 as printed in hip2.dat (RArad, DErad, Plx, pmRA, pmDE, Hp, B-V)."""
    one = lambda x: np.array([x], dtype=np.float64)  # noqa: E731
    return cat.StarCatalog(
        hip=np.array([87937]), ra_deg=np.degrees(one(4.7028598776)),
        dec_deg=np.degrees(one(0.0814769927)), pm_ra_mas_yr=one(-798.58),
        pm_dec_mas_yr=one(10328.12), parallax_mas=one(548.31), hp_mag=one(9.4901),
        b_v=one(1.570), v_mag=one(9.4901), instrument_mag=one(9.4901))


@pytest.mark.parametrize("years", [-22.55, 8.75, 50.0])
def test_proper_motion_barnard_analytic(years):
    """Straight-line space motion: the star moves by atan(mu dt) toward PA atan2(mu_a*, mu_d)."""
    star = _barnard()
    u0 = star.directions_icrs(cat.HIP2_EPOCH_JD_TT)[0]
    u1 = star.directions_icrs(cat.HIP2_EPOCH_JD_TT + years * 365.25)[0]
    mu_rad = np.hypot(-798.58, 10328.12) * cat.MAS_TO_RAD
    moved_mas = np.arctan2(np.linalg.norm(np.cross(u0, u1)), u0 @ u1) / cat.MAS_TO_RAD
    expected_mas = np.arctan(mu_rad * abs(years)) / cat.MAS_TO_RAD
    assert abs(moved_mas - expected_mas) < 1e-3, (moved_mas, expected_mas)
    ra, dec = np.radians(star.ra_deg[0]), np.radians(star.dec_deg[0])
    east = np.array([-np.sin(ra), np.cos(ra), 0.0])
    north = np.array([-np.sin(dec) * np.cos(ra), -np.sin(dec) * np.sin(ra), np.cos(dec)])
    d = u1 - u0
    moved_pa = np.degrees(np.arctan2(d @ east, d @ north))
    expected_pa = np.degrees(np.arctan2(np.sign(years) * -798.58, np.sign(years) * 10328.12))
    assert abs((moved_pa - expected_pa + 180.0) % 360.0 - 180.0) < 1e-3, (moved_pa, expected_pa)


def test_proper_motion_sirius_1968(bright):
    """Sirius, 1991.25 -> 1968.7: displacement |mu| * 22.55 yr = 30.20 arcsec."""
    i = bright.index_of(32349)
    u0 = bright.directions_icrs(cat.HIP2_EPOCH_JD_TT)[i]
    u1 = bright.directions_icrs(J1968_7_TT)[i]
    years = (J1968_7_TT - cat.HIP2_EPOCH_JD_TT) / 365.25
    mu = np.hypot(bright.pm_ra_mas_yr[i], bright.pm_dec_mas_yr[i])
    moved_mas = np.arccos(np.clip(u0 @ u1, -1, 1)) / cat.MAS_TO_RAD
    assert abs(moved_mas - mu * abs(years)) < 0.5, (moved_mas, mu * abs(years))
    np.testing.assert_allclose(np.linalg.norm(bright.directions_icrs(J1968_7_TT), axis=1), 1.0, atol=1e-15)


@pytest.mark.parametrize("jd_tt, tol_mas", [(cat.HIP2_EPOCH_JD_TT, 1.0), (J1968_7_TT, 5.0)])
def test_skyfield_star_matches_directions(bright, jd_tt, tol_mas):
    """skyfield astrometric position seen from the barycentre = directions_icrs."""
    from skyfield.positionlib import Barycentric

    from spintrack.models.timescales import timescale

    t = timescale().tt_jd(jd_tt)
    xyz = Barycentric(np.zeros(3), np.zeros(3), t=t).observe(cat.to_skyfield_stars(bright)).position.au
    sky = (xyz / np.linalg.norm(xyz, axis=0)).T
    ours = bright.directions_icrs(jd_tt)
    sep_mas = np.linalg.norm(np.cross(sky, ours), axis=1) / cat.MAS_TO_RAD
    assert sep_mas.max() < tol_mas, f"max {sep_mas.max():.3g} mas at HIP {bright.hip[np.argmax(sep_mas)]}"


def test_catalog_api(bright):
    assert len(bright) > 400
    assert np.all(np.diff(bright.v_mag) >= 0)
    assert np.all(bright.v_mag <= 4.0)
    sub = bright.select(bright.dec_deg < -60)
    assert 0 < len(sub) < len(bright) and np.all(sub.dec_deg < -60)
    assert bright.names()[0] == "HIP 32349"
    with pytest.raises(KeyError):
        bright.index_of(1)
    assert cat.star_name(1) is None and cat.scns_number(32349) == 1


# ---------------------------------------------------------------- (4) cache

def _fake_source(tmp_path, hips, replace_hp=None):
    """A hip2.dat made of the real records of ``hips``; optionally overwrite one Hp."""
    wanted = {int(h) for h in hips}
    records = []
    with open(cat.source_path(), "rb") as fh:
        for line in fh:
            if int(line[:6]) in wanted:
                records.append(line)
    if replace_hp:
        hip, hp = replace_hp
        records = [r[:129] + f"{hp:7.4f}".encode() + r[136:] if int(r[:6]) == hip else r
                   for r in records]
    path = tmp_path / "hip2.dat"
    path.write_bytes(b"".join(records))
    return path


def test_cache_second_load_is_fast(tmp_path, monkeypatch):
    """TIMING: a load from the cache must take < 0.5 s (measured ~3 ms; first parse ~0.2-1 s)."""
    monkeypatch.setenv("SPINTRACK_CACHE", str(tmp_path / "cache"))
    t0 = time.perf_counter()
    first = cat.load_bright_stars(4.0)
    t1 = time.perf_counter()
    second = cat.load_bright_stars(4.0)
    t2 = time.perf_counter()
    assert len(list((tmp_path / "cache").glob("hip2_bright_*.npz"))) == 1
    np.testing.assert_array_equal(first.hip, second.hip)
    assert t2 - t1 < 0.5, f"cached load took {t2 - t1:.3f} s (first parse {t1 - t0:.3f} s)"


def test_cache_rebuilt_when_source_changes(tmp_path, monkeypatch):
    monkeypatch.setenv("SPINTRACK_CACHE", str(tmp_path / "cache"))
    src = _fake_source(tmp_path, [32349, 80763, 87937])
    stars = cat.load_bright_stars(4.0, source=src)
    assert sorted(stars.hip.tolist()) == [32349, 80763]
    # Make Barnard's star bright; same size, so force a different mtime too.
    before = os.stat(src).st_mtime_ns
    _fake_source(tmp_path, [32349, 80763, 87937], replace_hp=(87937, 3.0))
    os.utime(src, ns=(before + 10**9, before + 10**9))
    stars = cat.load_bright_stars(4.0, source=src)
    assert sorted(stars.hip.tolist()) == [32349, 80763, 87937]
    # The environment variable selects the source as well.
    monkeypatch.setenv(cat.SOURCE_ENV, str(src))
    assert 87937 in cat.load_bright_stars(4.0).hip


def test_cache_rebuilt_for_fainter_limit(tmp_path, monkeypatch):
    monkeypatch.setenv("SPINTRACK_CACHE", str(tmp_path / "cache"))
    src = _fake_source(tmp_path, [32349, 87937])
    assert cat.load_bright_stars(4.0, source=src).hip.tolist() == [32349]
    assert cat.load_bright_stars(10.0, source=src).hip.tolist() == [32349, 87937]


def test_malformed_source_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("SPINTRACK_CACHE", str(tmp_path / "cache"))
    bad = tmp_path / "bad.dat"
    bad.write_bytes(b"     1   5 0 1  0.0000159148\n")
    with pytest.raises(InputError, match="bad.dat:1"):
        cat.load_bright_stars(4.0, source=bad)
