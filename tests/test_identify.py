"""Identification (issue 3) against seeded simulations, analytic folds and
the slit geometry; the CLI end to end."""
import dataclasses

import os

import numpy as np
import pytest

from spintrack.filters.cli.command import main
from spintrack.filters.io.simulation import simulation_to_tape
from spintrack.filters.io.config import load_config
from spintrack.filters.identify.folding import Peak, detect_peaks
from spintrack.filters.identify.geometry import Geometry
from spintrack.filters.identify.likelihood import _component_posteriors, likelihood_labels
from spintrack.filters.identify.period import estimate_period, refine_period
from spintrack.filters.identify.pipeline import identify_tape
from spintrack.filters.identify.triplets import find_triplets
from spintrack.filters.io.scenarios import load_scenario
from spintrack.filters.io.tape import write_tape
from spintrack.models.frames import ra_dec_to_axis
from spintrack.models.paths import data_dir
from spintrack.models.sensors.slit_scanner import SlitScanner
from spintrack.models.simulator import simulate

def _sim(name, seed, **changes):
    sc = dataclasses.replace(load_scenario(name), n_sets=1, **changes)
    sim = simulate(sc, seed)
    return sc, sim, simulation_to_tape(sc, sim), load_config(data_dir() / sc.config)


@pytest.fixture(scope="module")
def day269():
    return _sim("ats3-day269", 11)


@pytest.fixture(scope="module")
def day269_ids(day269):
    sc, sim, tape, cfg = day269
    return identify_tape(tape, cfg), identify_tape(tape, dataclasses.replace(cfg, apriori=None))


def issue_score(ident, sim, n_scans):
    """Issue 3's success per data set (every star with triplets in >= 25 % of
    the scans identified, none of its pulses mislabelled) and wrong labels."""
    from tests.benchmarks.bench_identify import score_set

    ok, strict, n_lab, n_wrong, failures = score_set(ident, sim, np.arange(len(sim.t)), n_scans)
    return ok, failures, n_lab, n_wrong


def test_posterior_single_transit_closed_form():
    """One transit (hit rate p) and pulses with likelihood ratios r_i = p N / lambda:
    P(pulse i is the star) = r_i / ((1 - p) + sum r) (exactly one pulse or
    none is the star, the rest Poisson noise); the enumeration must agree."""
    p, r = 0.8, [30.0, 2.0, 0.5]
    post = _component_posteriors([0], [0, 1, 2], {(0, k): v for k, v in enumerate(r)}, {0: p}, None, {0: ()})
    for k, v in enumerate(r):
        expected = v / ((1 - p) + sum(r))
        assert abs(post[(0, k)] - expected) < 1e-12, (k, post[(0, k)], expected)


def test_posterior_merged_pair_brute_force():
    """Two transits within a pulse width (a brighter A hides B) and one pulse:
    weights A detected: r_A; B detected, A not: (1 - p_A) r_B; noise: (1 - p_A)(1 - p_B)."""
    pA, pB, rA, rB = 0.9, 0.6, 5.0, 40.0
    post = _component_posteriors([0, 1], [0], {(0, 0): rA, (1, 0): rB}, {0: pA, 1: pB}, None, {0: (), 1: (0,)})
    z = rA + (1 - pA) * rB + (1 - pA) * (1 - pB)
    assert abs(post[(0, 0)] - rA / z) < 1e-12 and abs(post[(1, 0)] - (1 - pA) * rB / z) < 1e-12, post


def test_likelihood_labels_seeded_noise_rate():
    """Periodic transits with hit rate 0.9 in Poisson noise (300 /s): noise
    pulses reach posterior > 0.99 at the rate the model predicts, the
    floor P(miss) lambda x (gate window) per transit, within Poisson error."""
    from scipy.stats import norm, poisson

    rng = np.random.default_rng(3)
    sigma, lam, p, n_tr = 30e-6, 300.0, 0.9, 4000
    pred = np.arange(n_tr) * 0.01 + 0.005
    det = rng.random(n_tr) < p
    t_star = pred[det] + rng.normal(0, sigma, det.sum())
    span = n_tr * 0.01
    t_noise = rng.uniform(0, span, rng.poisson(lam * span))
    t = np.concatenate([t_star, t_noise])
    is_star = np.r_[np.ones(t_star.size, bool), np.zeros(t_noise.size, bool)]
    key = np.zeros(n_tr, dtype=int)
    pu, tq, post = likelihood_labels(t, pred, key, np.zeros(n_tr), np.full(n_tr, 2e-4), np.array([p]), sigma, lam,
                                     np.ones(t.size, bool))
    lab = pu[post > 0.99]
    wrong = int(np.sum(~is_star[lab]))
    # gate: r / ((1 - p) + r) > 0.99 <=> |dt| < w with p N(w) / lam = 99 (1 - p)
    w = sigma * np.sqrt(2 * np.log(p / (np.sqrt(2 * np.pi) * sigma * lam * 99 * (1 - p))))
    expected_wrong = n_tr * (1 - p) * lam * 2 * w
    assert poisson.ppf(0.001, expected_wrong) <= wrong <= poisson.ppf(0.999, expected_wrong), (wrong, expected_wrong)
    right = int(np.sum(is_star[lab]))
    expected_right = det.sum() * (2 * norm.cdf(w / sigma) - 1)
    assert abs(right - expected_right) < 4 * np.sqrt(expected_right), (right, expected_right)


def test_period_histogram_and_refinement_analytic():
    """Periodic pulses with 30 us noise: PERIOD finds the bin, the joint fit
    reaches the precision sigma * sqrt(12 / (K n^3)) (K peaks, n scans)."""
    rng = np.random.default_rng(5)
    P, n_scans, sigma = 0.5651996, 25, 30e-6
    phases = rng.uniform(0, P, 12)
    t = np.sort(np.concatenate([ph + P * np.arange(n_scans) + rng.normal(0, sigma, n_scans) for ph in phases]
                               + [rng.uniform(0, P * n_scans, 300)]))
    p0, n = estimate_period([t], 0.5648, 0.5658)
    assert abs(p0 - P) < 50e-6, (p0, n)
    peaks, _ = detect_peaks(t, np.full(t.size, 2e-4), t[0], p0, np.hypot(sigma, 25e-6), n_scans)
    assert len(peaks) == 12, len(peaks)
    p1, sig = refine_period(t, t[0], p0, peaks, sigma)
    expected = sigma * np.sqrt(12.0 / (12 * n_scans ** 3))
    assert abs(p1 - P) < 5 * expected and abs(p1 - P) / P < 1e-6, (p1 - P, expected)
    assert 0.5 * expected < sig < 2 * expected, (sig, expected)


def test_triplet_across_azimuth_zero_gives_colatitude():
    """SIMAT/IDONT on the slit model's own crossings (SlitScanner closed
    form), folded so the triplet straddles the fold's zero."""
    cfg = load_config(data_dir() / "sensors/ats3-scns.toml")
    geo = Geometry.from_config(cfg)
    p = dict(xi1_deg=0.0, xi2_deg=0.0, gamma_deg=geo.gamma_deg, sigma_deg=geo.sigma_deg,
             epsilon_deg=geo.epsilon_deg)
    P = 0.5652
    rate = 360.0 / P
    for z in (55.0, 64.0, 76.0):
        u = np.array([[np.sin(np.radians(z)), 0.0, np.cos(np.radians(z))]])
        s, _, vis = SlitScanner().crossing_azimuths_deg(p, u)
        assert vis.all()
        s = np.unwrap(np.radians(s[0])) * 180 / np.pi
        tau = (s - s[1]) / rate                      # slit 2 at fold zero: slit 1 wraps to the end
        peaks = [Peak(float(x % P), 25, np.arange(1), 6e-6, 2e-4) for x in tau]
        peaks.sort(key=lambda q: q.centre_s)
        trips = find_triplets(peaks, P, geo)
        assert len(trips) == 1, (z, len(trips))
        assert abs(trips[0].z_deg - z) < 0.01, (z, trips[0].z_deg)


def test_day269_labels_against_truth(day269, day269_ids):
    sc, sim, tape, cfg = day269
    for ident, what in zip(day269_ids, ("a-priori axis", "whole sky")):
        assert ident.status == "identified", (what, ident.status, ident.reason)
        # period at mid-set (sddot moves it by 1.5e-6 in 7 s): 1e-6 relative
        # (the fold fit reaches ~3e-7 on 25 scans)
        a = sc.attitude
        t_mid = 0.5 * (sim.t[0] + sim.t[-1])
        p_true = 360.0 / (a["sdot_deg_s"] + a["sddot_deg_s2"] * t_mid)
        assert abs(ident.period_s - p_true) / p_true < 1e-6, (what, ident.period_s - p_true)
        ok, failures, n_lab, n_wrong = issue_score(ident, sim, sc.scans_per_set)
        assert ok, (what, failures)
        # wrong labels: noise reaching the posterior gate (0.995), expected ~0.02 %
        # at 28.5 pulses/s (P(miss) lambda x gate window / p, with the width
        # test); ~1,500 labels: allow the Poisson 99.9 % quantile of 0.1 %
        assert n_wrong <= 6, (what, n_wrong, n_lab)
        # the refined axis (batch fit on ~600 pulses, aberration applied):
        # within 0.01 deg of the truth (its 1-sigma is a few arcsec)
        ax = ra_dec_to_axis([ident.attitude["ra_deg"], sim.truth["parameters"]["ra_deg"]],
                            [ident.attitude["dec_deg"], sim.truth["parameters"]["dec_deg"]])
        sep = np.degrees(np.arccos(np.clip(ax[0] @ ax[1], -1, 1)))
        assert sep < 0.01, (what, sep * 3600)
        rep = ident.sets[0]
        assert rep["labelling"] == "likelihood" and 25 < rep["sigma_fit_us"] < 36, rep
        # the measured noise rate: 28.5 /s plus unexplained faint-star pulses
        assert 22 < rep["noise_rate_hz"] < 40, rep["noise_rate_hz"]
    moon_rows = [i for i, s in enumerate(sim.source) if s == "Moon"]
    got = sum(1 for i in moon_rows if day269_ids[0].source[i] == "Moon" and day269_ids[0].slit[i] == sim.slit[i])
    assert moon_rows and got >= 0.9 * len(moon_rows), (got, len(moon_rows))


def test_conflicts_match_truth_transits(day269, day269_ids):
    """Every reported conflict: the two sources' true crossings are within a
    rotational slit width (plus the 30 us-level prediction error)."""
    sc, sim, tape, cfg = day269
    ident = day269_ids[0]
    names = sim.truth["source_index_names"]
    tr = sim.transits
    rotsw = 7.6 / 60.0 / sc.attitude["sdot_deg_s"]
    P = sc.spin_period_s()
    checked = 0
    for cf in ident.conflicts:
        if not all(s in names for s in cf["sources"]):
            continue
        phases = []
        for s, sl in zip(cf["sources"], cf["slits"]):
            sel = (tr["source"] == names.index(s)) & (tr["slit"] == sl)
            if not sel.any():
                break
            phases.append(tr["t"][sel][0] % P)
        if len(phases) < 2:
            continue
        d = abs((phases[0] - phases[1] + P / 2) % P - P / 2)
        assert d < rotsw + 30e-6 and abs(d - cf["separation_us"] * 1e-6) < 30e-6, (cf, d)
        checked += 1
    assert checked >= 1, ident.conflicts


def test_summary_explains_the_conflicts(day269, day269_ids):
    """``spintrack identify``'s summary says what a transit-time conflict is (issue 18, small things),
    with the count left unlabelled and the closest pair taken from the conflicts themselves."""
    import re

    from spintrack.filters.cli.identify import summary_text

    ident = day269_ids[0]
    assert ident.conflicts
    text = summary_text(ident, len(day269[2]))
    assert f"{len(ident.conflicts)} transit-time conflicts" in text
    m = re.search(r"two sources predicted to cross the slits less than one slit width apart in time, so a pulse "
                  r"there could be either; (\d+) of (\d+) left unlabelled as ambiguous; closest (.+) / (.+), "
                  r"(\d+) us apart in set (\d+)\)", text)
    assert m, text
    closest = min(ident.conflicts, key=lambda c: c["separation_us"])
    assert int(m.group(1)) == sum(bool(c.get("unlabelled")) for c in ident.conflicts)
    assert int(m.group(2)) == len(ident.conflicts)
    assert [m.group(3), m.group(4)] == closest["sources"] and int(m.group(6)) == closest["set"]
    assert abs(int(m.group(5)) - closest["separation_us"]) <= 0.5


def test_bright_planet_in_field_day73():
    """Day 73: Venus crosses the field; its pulses are labelled Venus, never a star."""
    sc, sim, tape, cfg = _sim("ats3-day73", 7)
    ident = identify_tape(tape, cfg)
    assert ident.status == "identified", ident.reason
    venus = [i for i, s in enumerate(sim.source) if s == "Venus"]
    assert len(venus) > 30
    right = sum(1 for i in venus if ident.source[i] == "Venus" and ident.slit[i] == sim.slit[i])
    as_star = sum(1 for i in venus if ident.source[i] and ident.source[i] != "Venus")
    assert right >= 0.9 * len(venus) and as_star == 0, (right, len(venus), as_star)
    ok, failures, n_lab, n_wrong = issue_score(ident, sim, sc.scans_per_set)
    assert ok and n_wrong <= 6, (failures, n_wrong, n_lab)


def test_high_noise_rate_300_per_second():
    """300 noise pulses per second (Appendix B's worst days): the stars are
    still right and wrong labels stay near the floor (~0.05 %: 6 allowed
    of ~1,400, the Poisson 99.9 % quantile of 0.2 %)."""
    sc, sim, tape, cfg = _sim("ats3-day269", 21, noise_rate_hz=300.0)
    ident = identify_tape(tape, cfg)
    assert ident.status == "identified", ident.reason
    ok, failures, n_lab, n_wrong = issue_score(ident, sim, sc.scans_per_set)
    assert ok and n_wrong <= 6, (failures, n_wrong, n_lab)
    assert 280 < ident.sets[0]["noise_rate_hz"] < 340, ident.sets[0]["noise_rate_hz"]


def test_too_few_stars_is_not_identified(day269):
    """One star and noise: no unique answer, so no labels and a reason."""
    sc, sim, tape, cfg = day269
    keep = np.array([(s is None) or s == "HIP 80763" or s == "Sun" for s in sim.source])
    sub = tape.select(keep)
    ident = identify_tape(sub, cfg)
    assert ident.status.startswith("not identified"), ident.status
    assert "triplet" in ident.status or "source" in ident.status, ident.status
    assert all(s is None for s in ident.source)
    # the command says why, exits 1 and writes no labels file
    import tempfile

    from spintrack.filters.cli.command import main

    with tempfile.TemporaryDirectory() as d:
        path = f"{d}/few.csv"
        write_tape(path, sub)
        assert main(["identify", path, "--config", str(data_dir() / sc.config), "--out", f"{d}/ids.csv"]) == 1
        assert not os.path.exists(f"{d}/ids.csv")


def test_cli_end_to_end(tmp_path, day269, day269_ids, capsys):
    sc, sim, tape, cfg = day269
    tape_path = tmp_path / "tape.csv"
    write_tape(tape_path, tape)
    out = tmp_path / "ids.csv"
    rc = main(["identify", str(tape_path), "--config", str(data_dir() / sc.config), "--out", str(out)])
    assert rc == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "source,slit" and len(lines) == len(tape) + 1
    ident = day269_ids[0]
    for line, s, sl in zip(lines[1:], ident.source, ident.slit):
        assert line == (f"{s},{sl}" if s else ","), line
    err = capsys.readouterr().err
    assert f"period {ident.period_s:.7f} s" in err and f"{len(ident.stars())} stars found" in err, err
    # bad input: exit 2, nothing written
    bad = tmp_path / "bad.csv"
    bad.write_text("# format: spintrack-tape/1\nset,t,kind\n1,0.1,pulse\n")
    out2 = tmp_path / "ids2.csv"
    assert main(["identify", str(bad), "--config", str(data_dir() / sc.config), "--out", str(out2)]) == 2
    assert not out2.exists()
