"""Identification of a night whose spin rate rises during the eclipse (issue 15 item 1, issue 19).

Table 3-VI: on Day 270 the rate rose from 636.863 deg/s (02:46) to 637.129 deg/s (03:21), ~0.46 deg/s
per hour, so a night's data sets do not share one period.  The tape's PERIOD (over all sets) then
fits some sets and smears the others' folds; each set is folded at its own period when that differs
(:func:`spintrack.filters.identify.link.set_period`).  References: an analytic pulse train, and the
truth of a seeded ``simulate-nav --stars --spin-up`` night (rates, labels).
"""
import numpy as np
import pytest

from spintrack.filters.identify.link import OWN_PERIOD_WINDOW, set_period

SEED = 4
SPIN_UP = 0.46                      # deg/s per hour (Table 3-VI, Day 270)


def _train(period, n_scans=25, phases=(0.011, 0.13, 0.29, 0.41), sigma=30e-6, seed=0):
    rng = np.random.default_rng(seed)
    t = np.concatenate([ph + period * np.arange(n_scans) for ph in phases])
    return np.sort(t + rng.normal(0.0, sigma, t.size))


def test_set_period_keeps_the_tape_period_unless_the_fold_would_smear():
    """Analytic: four stars on a 25-scan train at P.  A tape period 2 us off (fold smear 25 us over half
    the set, well inside the fold's 3-sigma window of 90 us) is kept as it is; one 3e-4 P off (2.1 ms) is replaced by the set's
    own PERIOD, which is within the histogram's bin (50 us) of P; one outside the search window is kept."""
    p = 360.0 / 637.1
    t = _train(p)
    assert set_period(t, p + 2e-6, 25, 30e-6) == p + 2e-6
    own = set_period(t, p * (1 + 3e-4), 25, 30e-6)
    assert own != p * (1 + 3e-4) and abs(own - p) < 25e-6, own - p
    far = p * (1 + 2.5 * OWN_PERIOD_WINDOW)
    assert set_period(t, far, 25, 30e-6) == far


@pytest.fixture(scope="module")
def night():
    from spintrack.filters.cli.navigate import moon_tapes, star_pulses
    from spintrack.models.orbit.simulate_nav import ARC_1968, NavScenario, simulate_moon_navigation

    scenario = NavScenario(windows=ARC_1968[:1], set_interval_s=600.0, spin_up_deg_s_per_h=SPIN_UP)
    sim = simulate_moon_navigation(scenario, SEED)
    stars = star_pulses(sim, scenario, np.random.default_rng([SEED, 1]))
    (_, tape, truth, _), = moon_tapes(sim, scenario, stars, SEED, scenario.sigma_us, 20.0)
    return tape, truth


def test_a_spun_up_night_is_identified_set_by_set(night, tmp_path):
    """Every set of the night is identified, at its own true rate (refined period within 1e-6 relative of
    360 / sdot_true, while the first and last sets' rates differ by 2.7e-4), and the labels agree with the
    truth's (>= 99 % of the labelled star pulses, >= 80 % of the detected star pulses labelled)."""
    from spintrack.filters.cli.navigate import NAV_CONFIG
    from spintrack.filters.identify.pipeline import identify_tape
    from spintrack.filters.io.config import load_config
    from spintrack.models.orbit.simulate_nav import SLIT_DAY270

    tape, truth = night
    path = tmp_path / "nav-config.toml"
    path.write_text(NAV_CONFIG.format(sigma_us=30.0, **SLIT_DAY270))
    config = load_config(path)
    rates = {a["set"]: a["sdot_deg_s"] for a in truth["set_attitudes"]}
    assert len(rates) >= 3 and (max(rates.values()) - min(rates.values())) / 637.0 > 2e-4
    ident = identify_tape(tape, config)
    assert ident.identified
    for rep in ident.sets:
        assert "attitude" in rep, rep
        p_true = 360.0 / rates[rep["set"]]
        assert abs(rep["period_s"] - p_true) < 1e-6 * p_true, (rep["set"], rep["period_s"] - p_true)
    assert len(truth["rows"]) == len(tape)
    src = np.array([r["source"] for r in truth["rows"]], dtype=object)
    star = np.array([s not in (None, "Moon") for s in src])
    got = np.array(ident.source, dtype=object)
    labelled = star & np.array([g not in (None, "Moon") for g in got])
    agree = np.mean([got[i] == src[i] for i in np.flatnonzero(labelled)])
    assert agree >= 0.99, agree
    assert labelled.sum() >= 0.8 * star.sum(), (labelled.sum(), star.sum())

