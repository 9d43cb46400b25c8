"""Blended pulses: two sources' transits on one slit within a pulse width make one pulse (issue 14, item 1).

References: a test catalogue in which Adhara (HIP 33579, instrument mag 1.34) is moved next to Fomalhaut (HIP 113368,
1.22) -- the same declination, proper motion and parallax, 0.09 deg further in right ascension, 0.7 of a pulse
width earlier on every slit, the spin axis 1 deg from the south pole -- so that every scan of the seeded day-269 pass
has a blend of two comparable stars; the analytic flux-weighted mean of the two true transit times
(``10^(-0.4 m_eff)``, ``m_eff`` the catalogue's instrument magnitude plus the vignetting at each crossing); the
simulation's truth column for the tracker's blend flags (recall and precision; a noise pulse inside a blend's
window against the Poisson bound of the noise rate); ``scipy.stats.chi2`` for the bounds
of the mean NIS over the updates, with and without the blend test on the same tape.
"""
import dataclasses
import json

import numpy as np
import pytest
from scipy.stats import chi2, poisson

from spintrack.filters.io.config import load_config
from spintrack.filters.io.labels import read_truth_blends
from spintrack.filters.io.scenarios import load_scenario
from spintrack.filters.io.simulation import simulation_to_tape, truth_document, write_json
from spintrack.filters.scanner import blends
from spintrack.filters.scanner.scan_engine import track_tape
from spintrack.filters.scanner.state import FilterSettings
from spintrack.filters.scanner.tracker import batch_initializer
from spintrack.models import catalog
from spintrack.models.paths import data_dir
from spintrack.models.simulator import DetectionModel, blend_groups, simulate

CONFIG = data_dir() / "sensors" / "ats3-scns.toml"
FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]
A, B = 113368, 33579             # Fomalhaut and Adhara, moved next to it
SHIFT_DEG = 0.09                 # in right ascension: ~140 us of scan at 637 deg/s, 0.7 of the pulse width
SEED = 2691


def _close_pair_catalogue(original):
    def load(limit, *args, **kwargs):
        cat = original(limit, *args, **kwargs)
        ia, ib = cat.index_of(A), cat.index_of(B)
        cols = {f: getattr(cat, f).copy() for f in cat._FIELDS}
        for f in ("dec_deg", "pm_ra_mas_yr", "pm_dec_mas_yr", "parallax_mas"):
            cols[f][ib] = cols[f][ia]
        cols["ra_deg"][ib] = cols["ra_deg"][ia] + SHIFT_DEG
        return dataclasses.replace(cat, **cols)
    return load


@pytest.fixture(scope="module")
def pair():
    """The seeded 2-set pass with the forced pair; tracked (labels + batch acquisition) with and without the
    blend test."""
    with pytest.MonkeyPatch.context() as mp:
        original = catalog.load_bright_stars
        mp.setattr(catalog, "load_bright_stars", _close_pair_catalogue(original))
        scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2)
        sim = simulate(scenario, SEED)
        stars = catalog.load_bright_stars(scenario.magnitude_limit)
        tape, cfg = simulation_to_tape(scenario, sim), load_config(CONFIG)
        src, sl = list(sim.source), np.asarray(sim.slit)
        init = batch_initializer(cfg, FREE, labels=lambda rows: ([src[i] for i in rows], sl[rows]))
        runs = {bt: track_tape(tape, cfg, FREE, FilterSettings(blend_test=bt), initializer=init)
                for bt in (True, False)}
    return sim, stars, runs


def test_the_simulator_writes_one_pulse_at_the_flux_weighted_time(pair):
    sim, stars, _ = pair
    names = sim.truth["source_index_names"]
    tr = sim.transits
    ka, kb = names.index(f"HIP {A}"), names.index(f"HIP {B}")
    mag = {ka: stars.instrument_mag[stars.index_of(A)], kb: stars.instrument_mag[stars.index_of(B)]}
    det = DetectionModel()
    rows = np.array([i for i, m in enumerate(sim.blend) if m and set(m) == {f"HIP {A}", f"HIP {B}"}])
    n_pairs = 0
    for s in (1, 2):
        for slit in (1, 2, 3):
            sel = (tr["set"] == s) & (tr["slit"] == slit)
            ta = tr["t"][sel & (tr["source"] == ka)]
            tb = tr["t"][sel & (tr["source"] == kb)]
            oa = tr["off_axis_deg"][sel & (tr["source"] == ka)]
            ob = tr["off_axis_deg"][sel & (tr["source"] == kb)]
            assert ta.size == tb.size == 25
            sep = np.abs(tb - ta)
            assert np.all((sep > 110e-6) & (sep < 170e-6))            # the forced pair: 0.7 of a pulse width apart
            fa = 10 ** (-0.4 * det.effective_magnitude(mag[ka], oa))
            fb = 10 ** (-0.4 * det.effective_magnitude(mag[kb], ob))
            expect = (fa * ta + fb * tb) / (fa + fb)
            got = rows[(sim.set_id[rows] == s) & (sim.slit[rows] == slit)]
            # detected scans: one row each, at the weighted mean; no row of either star alone on this slit
            assert got.size >= 20
            k = np.searchsorted(expect, sim.t_true[got])
            k = np.clip(k, 0, expect.size - 1)
            near = np.where(np.abs(expect[k] - sim.t_true[got]) < np.abs(expect[k - 1] - sim.t_true[got]), k, k - 1)
            assert np.max(np.abs(sim.t_true[got] - expect[near])) < 1e-9
            assert np.unique(near).size == got.size
            alone = [i for i in range(len(sim)) if sim.set_id[i] == s and sim.slit[i] == slit
                     and sim.source[i] in (f"HIP {A}", f"HIP {B}") and not sim.blend[i]]
            assert alone == []
            n_pairs += got.size
    # the recorded times: the weighted mean plus the timing noise (30 us), nothing else
    z = (sim.t[rows] - sim.t_true[rows]) / 30e-6
    assert n_pairs == rows.size and rows.size >= 120
    assert abs(z.mean()) < 4.0 / np.sqrt(z.size) and 0.7 < z.std() < 1.3


def test_blend_groups_chain_on_one_slit_only():
    t = np.array([0.0, 50e-6, 120e-6, 60e-6, 1.0])
    slit = np.array([1, 1, 1, 2, 1])
    src = np.array([0, 1, 2, 3, 0])
    lab, n = blend_groups(t, slit, src, np.full(5, 100e-6))
    assert n == 3 and lab[0] == lab[1] == lab[2] and len({lab[0], lab[3], lab[4]}) == 3
    lab, n = blend_groups(t, slit, np.array([0, 0, 2, 3, 0]), np.full(5, 100e-6))     # one source: no blend
    assert lab[0] != lab[1] and lab[1] == lab[2]


def test_truth_column_round_trip_and_older_truth_files(pair, tmp_path):
    sim, _, _ = pair
    doc = truth_document(sim)
    path = tmp_path / "truth.json"
    write_json(path, doc)
    got = read_truth_blends(path, len(sim))
    assert np.array_equal(got, np.array([bool(m) for m in sim.blend]))
    old = dict(doc, rows=[{k: v for k, v in r.items() if k != "blend"} for r in doc["rows"]])
    path.write_text(json.dumps(old))
    assert not read_truth_blends(path, len(sim)).any()


def test_track_flags_exactly_the_truth_blends(pair):
    sim, _, runs = pair
    res = runs[True]
    truth = np.array([bool(m) for m in sim.blend]) & (sim.kind == "pulse")
    flagged = np.zeros(len(sim), dtype=bool)
    flagged[list(res.blend_rows)] = True
    tp = int(np.sum(flagged & truth))
    assert truth.sum() >= 150
    assert tp / truth.sum() == 1.0                       # recall
    # precision: every flagged source pulse is a truth blend; a noise pulse inside a blend's window (at most
    # 0.5 ms: the pair's separation under a pulse width plus 3 sigma either side) cannot be told from it
    noise = np.array([s is None for s in sim.source]) & (sim.kind == "pulse")
    assert not np.any(flagged & ~truth & ~noise)
    assert tp / np.sum(flagged & ~noise) == 1.0
    mu = sim.truth["noise_rate_hz"] * tp * 0.5e-3
    assert np.sum(flagged & noise) <= poisson.ppf(0.999, mu)
    assert res.n_blends == int(flagged.sum())
    assert not any(truth[u.row] for u in res.updates)
    assert not runs[False].blend_rows
    assert sum(truth[u.row] for u in runs[False].updates) >= 100     # without the test they are taken as transits


def _nis_bounds(n):
    return chi2.ppf(0.005, n) / n, chi2.ppf(0.995, n) / n


def test_mean_nis_within_the_chi_square_bounds_only_with_the_blend_test(pair):
    _, _, runs = pair
    out = {}
    for bt, res in runs.items():
        nis = np.array([u.nis for u in res.updates])
        lo, hi = _nis_bounds(nis.size)
        out[bt] = (nis.mean(), lo, hi)
    m, lo, hi = out[True]
    assert lo <= m <= hi, out
    m, lo, hi = out[False]
    assert m > hi, out


def test_predicted_widths_match_the_simulators():
    """The blend test's closed-form pulse widths against the simulator's (jax autodiff of the transit constraint)."""
    from spintrack.models.sensors.slit_scanner import SlitScanner

    scenario = load_scenario("ats3-day269")
    sensor = SlitScanner()
    params = dict(scenario.attitude)
    rng = np.random.default_rng(5)
    z = np.radians(rng.uniform(55, 75, 40))
    a = rng.uniform(0, 2 * np.pi, 40)
    from spintrack.models.frames import H_matrix

    H = np.asarray(H_matrix(float(params["xi1_deg"]), float(params["xi2_deg"])))
    u = np.stack([np.sin(z) * np.cos(a), np.sin(z) * np.sin(a), np.cos(z)], axis=1)
    dirs = u @ H                                      # S1 directions whose H S are u
    tr = sensor.predict_transits(params, dirs, 0.0, 0.6)
    W = blends.predicted_widths(sensor, params, dirs)
    assert tr["t"].size > 20
    np.testing.assert_allclose(W[tr["source"], tr["slit"] - 1], tr["width_s"], rtol=1e-6)
