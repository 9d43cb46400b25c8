"""The simulator against the report (Figures 2-3, 4-5, Tables 4-II, 4-III,
Appendix B) and against the statistics of its own seeded draws."""
import dataclasses

import numpy as np
import pytest
from scipy import stats

from spintrack.filters.io.scenarios import load_scenario
from spintrack.filters.report.tape_summary import moon_spacings, summarize
from spintrack.models.catalog import scns_number
from spintrack.models.seed_tables import load_table
from spintrack.models.simulator import set_windows, simulate

SEED = 20261212


@pytest.fixture(scope="module")
def day269():
    scenario = load_scenario("ats3-day269")
    return scenario, simulate(scenario, SEED)


@pytest.fixture(scope="module")
def day270():
    scenario = dataclasses.replace(load_scenario("ats3-day270"), n_sets=3)
    return scenario, simulate(scenario, SEED)


def _regular_numbers(sim):
    """SCNS star numbers (seed numbering) of the regularly detected sources."""
    out = set()
    for name in summarize(sim)["regularly_detected"]:
        out.add(scns_number(int(name.split()[1])) if name.startswith("HIP ") else name)
    return out


def test_same_seed_same_tape():
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=1)
    a, b, c = simulate(scenario, 5), simulate(scenario, 5), simulate(scenario, 6)
    assert np.array_equal(a.t, b.t) and np.array_equal(a.width, b.width, equal_nan=True) and a.source == b.source
    assert len(a.t) != len(c.t) or not np.array_equal(a.t, c.t)


def test_day269_regularly_detected_stars_are_figure_2_3(day269):
    """Figure 2-3: exactly these eight stars are detected as triplets >= 25 % of the time."""
    _, sim = day269
    printed = set(int(n) for n in load_table("figure_2-3")["star_number"])
    got = _regular_numbers(sim)
    assert got == printed, f"regularly detected {sorted(got, key=str)}, Figure 2-3 prints {sorted(printed)}"


def test_day201_three_usable_stars_in_sunlight():
    """Appendix B, Days 201-204: stars 16, 17, 48 regularly detected; the Sun
    blanks 180-200 deg of the scan (Chapter 2)."""
    scenario = dataclasses.replace(load_scenario("ats3-day201"), n_sets=6)
    sim = simulate(scenario, SEED)
    assert _regular_numbers(sim) == {16, 17, 48}
    tr = sim.transits
    possible = np.unique(tr["source"][tr["p_detect"] > 0])
    never = np.unique(tr["source"][tr["p_detect"] == 0])
    assert len(never) >= len(possible) / 2, "the sun sector should blank about half the sources"


def test_spin_period_and_sun_pulses(day269):
    """One sun pulse per scan, spaced by the spin period; Table 4-III prints
    0.565198 s for Day 269 02:55:27 (an independent solution of the same data)."""
    scenario, sim = day269
    # noise-free sun-sensor events (t_true) of the first set: the period at the start (sddot > 0)
    sun = sim.t_true[(sim.kind == "sun") & (sim.set_id == 1)]
    per_set = [np.sum((sim.kind == "sun") & (sim.set_id == s)) for s in np.unique(sim.set_id)]
    assert set(per_set) <= {scenario.scans_per_set, scenario.scans_per_set - 1, scenario.scans_per_set + 1}
    d = np.diff(sun)
    period = np.median(d[d < 1.0])
    assert period == pytest.approx(360.0 / scenario.attitude["sdot_deg_s"], abs=1e-6)
    table = load_table("table_4-III")
    printed = table["period_s"][(table["day"] == 269) & (table["time"] == "0255:27")][0]
    assert abs(period - printed) < 5e-6, f"period {period:.7f} s vs Table 4-III {printed}"
    # the measured sun pulses carry the sun sensor's coarse jitter
    rows = sim.kind == "sun"
    jitter = (sim.t[rows] - sim.t_true[rows]) * 1e6
    assert jitter.std(ddof=1) == pytest.approx(scenario.sun_sigma_us, rel=4 / np.sqrt(2 * jitter.size))


def test_spin_acceleration_shows_in_sun_pulses():
    """Day 73 (Table 3-V): sddot = 1.2e-4 deg/s^2; the sun pulses of a fixed
    Sun direction satisfy s(t_k) = s_sun + 360 k, so a quadratic fit of k(t)
    returns sdot and sddot."""
    scenario = dataclasses.replace(load_scenario("ats3-day73"), n_sets=8, noise_rate_hz=0.0)
    sim = simulate(scenario, SEED)
    t = sim.t_true[sim.kind == "sun"]
    k = np.round((t - t[0]) * scenario.attitude["sdot_deg_s"] / 360.0)
    c2, c1, _ = np.polyfit(t, 360.0 * k, 2)
    assert c1 == pytest.approx(scenario.attitude["sdot_deg_s"], abs=2e-3)
    # the Sun moves ~1 deg/day: over two minutes its azimuth drifts < 1e-3 deg, far below sddot t^2/2
    assert 2 * c2 == pytest.approx(scenario.attitude["sddot_deg_s2"], rel=0.05)


def test_triplet_spacing(day269):
    """Triplets: slit 1, 2, 3 a few ms apart; the two spacings of one star are
    nearly equal (symmetric outer slits, small epsilon)."""
    _, sim = day269
    summary = summarize(sim)
    regular = [s for s in summary["sources"] if s["source"] in summary["regularly_detected"]]
    for s in regular:
        assert 2.0 < s["spacing_12_ms"] < 12.0, s
        assert abs(s["spacing_23_ms"] - s["spacing_12_ms"]) < 0.05, s


def test_figure_4_5_moon_separations(day270):
    """Figure 4-5 (Day 270, set 35, the third set from 03:16:01): trailing-edge
    separations 4999 and 5040 us, difference 41 us. shared/README: with the
    Table 3-VII attitude and DE421 the difference is reproduced within a few us
    and both separations come out ~1.6 % short (frame, sigma and sub-satellite
    point sensitivity); we allow 2.5 % and 12 us."""
    _, sim = day270
    rows = sim.set_id == 3
    sub = dataclasses.replace(sim, t=sim.t[rows], width=sim.width[rows], slit=sim.slit[rows],
                              source=[s for s, r in zip(sim.source, rows) if r])
    moon = moon_spacings(sub)
    d1, d2 = moon["delta1_us"], moon["delta2_us"]
    assert d1 == pytest.approx(4999, rel=0.025) and d2 == pytest.approx(5040, rel=0.025), (d1, d2)
    assert (d2 - d1) == pytest.approx(41, abs=12), (d1, d2, d2 - d1)


def test_moon_transits_per_set_table_4_II(day270):
    """Table 4-II, Day 270 sets 33-44: 74, 167, 178 transits over 12 sets after
    keeping only those within +-1 sigma of the mean (Chapter 4 I.B: 68.3 %).
    Slit 1 is detected less regularly: its share is 4303/7483 = 0.575 of slit 2's
    over all days."""
    _, sim = day270
    n_sets = len(np.unique(sim.set_id))
    counts = {j: sum(1 for s, sl in zip(sim.source, sim.slit) if s == "Moon" and sl == j) for j in (1, 2, 3)}
    kept = {j: counts[j] * 0.683 / n_sets for j in counts}
    assert kept[2] == pytest.approx(167 / 12, rel=0.3) and kept[3] == pytest.approx(178 / 12, rel=0.3), kept
    ratio = counts[1] / counts[2]
    assert ratio == pytest.approx(4303 / 7483, abs=0.12), ratio


def test_timing_noise_statistics(day269):
    """Star-pulse times scatter about the exact transits with sigma = 30 us."""
    scenario, sim = day269
    star = np.array([s is not None and s.startswith("HIP") for s in sim.source])
    err = (sim.t[star] - sim.t_true[star]) * 1e6
    n = err.size
    sigma = scenario.transit_sigma_us
    assert abs(err.mean()) < 4 * sigma / np.sqrt(n)
    # sample std within 4 standard errors (sigma / sqrt(2n))
    assert abs(err.std(ddof=1) - sigma) < 4 * sigma / np.sqrt(2 * n), err.std()
    assert stats.kstest(err / sigma, "norm").pvalue > 1e-3


def test_noise_pulses_are_poisson(day269):
    scenario, sim = day269
    noise = np.array([s is None for s in sim.source])
    duration = sum(b - a for a, b in set_windows(scenario))
    expected = scenario.noise_rate_hz * duration
    assert abs(noise.sum() - expected) < 4 * np.sqrt(expected), (noise.sum(), expected)
    # uniform in time within each set
    t = sim.t[noise]
    starts = np.array([a for a, _ in set_windows(scenario)])
    phase = (t - starts[sim.set_id[noise] - 1]) / (set_windows(scenario)[0][1] - starts[0])
    assert stats.kstest(phase, "uniform").pvalue > 1e-3


@pytest.mark.parametrize("rate", [0.0, 400.0])
def test_noise_rate_extremes(rate):
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=1, noise_rate_hz=rate, moon=False)
    sim = simulate(scenario, SEED)
    n = sum(1 for s in sim.source if s is None)
    expected = rate * sum(b - a for a, b in set_windows(scenario))
    assert abs(n - expected) <= 4 * np.sqrt(max(expected, 1.0)) if rate else n == 0


def test_detected_counts_follow_probabilities(day269):
    """Per data set the number of detected crossings is binomial with the
    simulator's detection probabilities (checked across sets by chi-square)."""
    _, sim = day269
    tr = sim.transits
    chi2 = 0.0
    sets = np.unique(tr["set"])
    for s in sets:
        m = tr["set"] == s
        mean = tr["p_detect"][m].sum()
        var = (tr["p_detect"][m] * (1 - tr["p_detect"][m])).sum()
        chi2 += (tr["detected"][m].sum() - mean) ** 2 / var
    assert stats.chi2.sf(chi2, len(sets)) > 1e-3, chi2


def test_write_gaps_between_sets(day269):
    """Table 3-II: a gap longer than GAP = 1.2 s separates the data sets (TGAP 1.26 s)."""
    scenario, sim = day269
    for s in range(1, scenario.n_sets):
        gap = sim.t[sim.set_id == s + 1].min() - sim.t[sim.set_id == s].max()
        assert gap > 1.2, (s, gap)
        within = np.diff(sim.t[sim.set_id == s])
        assert within.max() < 1.2


def test_moon_outside_field_blanks_nothing():
    """Day 73: the full Moon at dec +14 (Appendix A) is ~105 deg from the spin
    axis, far outside the field: no star crossing may be blanked by it."""
    scenario = dataclasses.replace(load_scenario("ats3-day73"), n_sets=1)
    with_moon = simulate(scenario, SEED)
    without = simulate(dataclasses.replace(scenario, moon=False), SEED)
    assert np.array_equal(with_moon.transits["p_detect"], without.transits["p_detect"])
    assert not any(s == "Moon" for s in with_moon.source)


def test_timing_bias_shifts_one_source_and_slit():
    """A [[timing_bias]] (the report's Sirius shift in slit 3, Figure 2-8) moves
    only that star/slit, by the stated amount."""
    base = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2)
    shifted = dataclasses.replace(base, timing_bias_us=(("HIP 32349", 3, 60.0),))
    sims = [simulate(s, SEED) for s in (base, shifted)]
    for sim, expect in zip(sims, (0.0, 60.0)):
        sel = np.array([s == "HIP 32349" for s in sim.source]) & (sim.slit == 3)
        other = np.array([s is not None and s.startswith("HIP") for s in sim.source]) & ~sel
        shift = (sim.t[sel] - sim.t_true[sel]).mean() * 1e6
        assert shift == pytest.approx(expect, abs=4 * 30.0 / np.sqrt(sel.sum())), shift
        assert abs((sim.t[other] - sim.t_true[other]).mean() * 1e6) < 4 * 30.0 / np.sqrt(other.sum())
