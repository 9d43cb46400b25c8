"""Moore's Appendix IV least squares (seed 000) on simulated Explorer XI tapes.

Data come from the sensor models (SunSensor / EarthSensor.predict_transits)
for a known truth with seeded Gaussian noise at the configured sigmas; the
Sun from the same DE421 geometry the solver uses (per 600 s chunk) and the
Earth from the [orbit] elements of data/sensors/explorer11.toml.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import chi2

from spintrack.filters.io.config import load_config
from spintrack.models.attitude_explorer import ExplorerSpin, explorer_params
from spintrack.models.frames import angular_separation_deg, ra_dec_to_axis, xi_from_axis
from spintrack.models.paths import data_dir

EPOCH = "1961-05-10T00:00:00.000000Z"
FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]
TRUTH = explorer_params(ra_deg=100.0, dec_deg=30.0, s0_deg=10.0)


def simulate_tape(truth, config, t_end_s, seed, epoch=EPOCH, chunk_s=600.0):
    """(Tape, true channel per row (-1 sun, 0 horizon, 1 terminator)) from the sensor models."""
    from spintrack.filters.explorer.observations import sun_units
    from spintrack.filters.io.tape import Tape
    from spintrack.models.explorer_orbit import earth_vector_er
    from spintrack.models.sensors.earth_sensor import EarthSensor
    from spintrack.models.sensors.sun_sensor import SunSensor

    orbit = config.orbit.orbit()
    s = config.sensor
    rng = np.random.default_rng(seed)
    earth = lambda t: earth_vector_er(orbit, np.atleast_1d(t))  # noqa: E731
    T, K, A, C = [], [], [], []
    p = {**truth, "sun_gain": s.sun_gain, "sun_gain_drift_per_day": s.sun_gain_drift_per_day,
         "sun_cal_exponent": s.sun_cal_exponent}
    for a in np.arange(0.0, t_end_s, chunk_s):
        b = min(a + chunk_s, t_end_s)
        sun = sun_units(epoch, [0.5 * (a + b)], orbit)[0]
        sp = SunSensor().predict_transits(p, [sun], a, b)
        ed = EarthSensor(field_radius_deg=s.earth_field_radius_deg).predict_transits(truth, earth, a, b, sun_unit=sun)
        T += [sp["t"], ed["t"]]
        K += [np.full(sp["t"].size, "sun"), ed["kind"].astype(str)]
        A += [sp["amplitude"], np.full(ed["t"].size, np.nan)]
        C += [np.full(sp["t"].size, -1), ed["channel"]]
    t, k, amp, ch = (np.concatenate(x) for x in (T, K, A, C))
    is_sun = k == "sun"
    edge_sigma_ms = np.where(ch == 1, s.terminator_sigma_ms, s.earth_sigma_ms)
    t = t + np.where(is_sun, rng.normal(0, s.sun_sigma_ms * 1e-3, t.size), rng.normal(0, edge_sigma_ms * 1e-3))
    amp = np.where(is_sun, amp * (1.0 + rng.normal(0, s.amplitude_sigma, t.size)), np.nan)   # relative error
    o = np.argsort(t, kind="stable")
    tape = Tape(epoch=epoch, metadata={"format": "spintrack-tape/1", "epoch": epoch, "spacecraft": "Explorer XI",
                                       "sensor": "sun-earth"},
                set_id=np.ones(t.size, dtype=np.int64), t=t[o], kind=k[o], width=np.full(t.size, np.nan),
                amplitude=amp[o])
    return tape, ch[o]


@pytest.fixture(scope="module")
def case():
    from spintrack.filters.explorer import observations as seo

    config = load_config(data_dir() / "sensors" / "explorer11.toml")
    tape, ch = simulate_tape(TRUTH, config, 900.0, seed=5)
    data = seo.read_sun_earth_tape(tape, config)
    init = seo.initial_approximation(data, config)
    res = seo.solve_tape(data, config, init.params, FREE, reject_k=None)
    return config, tape, ch, data, init, res


def _axis_chi2(sol, truth):
    i = [sol.labels.index("xi1_deg"), sol.labels.index("xi2_deg")]
    d = np.array([sol.parameters["xi1_deg"] - truth["xi1_deg"], sol.parameters["xi2_deg"] - truth["xi2_deg"]])
    return float(d @ np.linalg.solve(sol.covariance_apriori[np.ix_(i, i)], d))


def test_direct_start_converges_and_axis_error_matches_sigma(case):
    config, tape, ch, data, init, res = case
    sol = res.solution
    start_err = float(angular_separation_deg(init.axis, ExplorerSpin.spin_axis(TRUTH)))
    assert sol.converged, sol.termination
    # 2-dof chi-square of the axis error with the a-priori covariance: 99.9 % bound 13.8
    q = _axis_chi2(sol, TRUTH)
    assert q < chi2.ppf(0.999, 2), f"axis chi2 {q:.2f} (start error {start_err:.3f} deg)"
    # the post-fit variance factor of ~1,000 rows is 1 within a few times sqrt(2/dof)
    dof = sol.n_used - 4
    assert abs(sol.variance_factor - 1.0) < 4.0 * np.sqrt(2.0 / dof), f"variance factor {sol.variance_factor:.3f}"
    # residual units: time rows in ms near their sigmas, amplitudes in cosine near 0.03
    rk = sol.rms_by_kind
    assert abs(rk["sun time"]["rms"] / config.sensor.sun_sigma_ms - 1) < 0.2, rk
    # amplitudes: relative error, so the cosine residuals over their per-row sigmas are unit normal
    from spintrack.filters.estimation import observations

    amp_rows = np.flatnonzero(sol.kind == observations.KIND_SUN_AMPLITUDE)
    z = sol.residual[amp_rows] / np.asarray(res.observations.sigma)[amp_rows]
    assert abs(np.sqrt(np.mean(z ** 2)) - 1) < 0.2, (rk, float(np.sqrt(np.mean(z ** 2))))


def test_horizon_terminator_decision_matches_truth(case):
    """> 99 % of the decidable edges in the true channel. Near the junction of the
    limb and the terminator both channels predict the edge within the noise; such
    an edge (channel predictions at the truth closer than 3 sigma) cannot be
    decided by its residual, and either choice costs less than 3 sigma."""
    from spintrack.filters.explorer import observations as seo

    config, tape, ch, data, init, res = case
    true = ch[np.asarray(tape.kind) != "sun"]
    at_truth = seo.earth_channel_residuals({**seo.sensor_parameters(config), **TRUTH}, data)
    decidable = np.abs(at_truth[:, 0] - at_truth[:, 1]) > 3.0 * config.sensor.terminator_sigma_ms * 1e-3
    agree = float(np.mean(res.channels[decidable] == true[decidable]))
    assert (true == 1).sum() > 10, "the case should contain terminator edges"
    assert agree > 0.99, f"{agree:.4f} of {decidable.sum()} decidable edges as the truth ({res.n_terminator} " \
                         f"terminator, truth {(true == 1).sum()}; all edges {np.mean(res.channels == true):.4f})"
    assert res.stable, res.changed_per_pass


@pytest.mark.parametrize("offset_deg", [25.0])
def test_converges_from_large_starting_error(case, offset_deg):
    from spintrack.filters.explorer import observations as seo

    config, tape, ch, data, init, res = case
    axis = ExplorerSpin.spin_axis(TRUTH)
    perp = np.cross(axis, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    a = np.radians(offset_deg)
    start_axis = np.cos(a) * axis + np.sin(a) * perp
    x1, x2 = xi_from_axis(start_axis)
    start = dict(init.params, xi1_deg=float(x1), xi2_deg=float(x2), s0_deg=init.params["s0_deg"] + 20.0)
    r2 = seo.solve_tape(data, config, start, FREE, reject_k=None)
    sig = np.sqrt(np.trace(r2.solution.covariance_apriori[:2, :2]))
    d = float(angular_separation_deg(ExplorerSpin.spin_axis(r2.solution.parameters),
                                     ExplorerSpin.spin_axis(res.solution.parameters)))
    assert r2.solution.converged and d < 0.1 * sig, f"from {offset_deg} deg: {d:.2e} deg from the direct-start " \
                                                      f"solution (sigma {sig:.2e} deg)"


def test_lagrange_multiplier_form_matches_minimal(case):
    """Appendix IV as printed (9 direction cosines + omega, six orthonormality
    constraints) against the minimal (xi1, xi2, s0, sdot) solve, on the same rows
    (sun + horizon: smooth residuals)."""
    from spintrack.filters.estimation import batch, observations
    from spintrack.filters.explorer import moore_lagrange as ml
    from spintrack.filters.explorer import observations as seo

    config, tape, ch, data, init, res = case
    obs = res.observations.select(res.observations.kind != observations.KIND_EARTH_TERMINATOR)
    minimal = batch.solve(obs, res.solution.parameters, FREE, model=ExplorerSpin, reject_k=None, xtol=1e-6)
    start = dict(minimal.parameters, xi1_deg=minimal.parameters["xi1_deg"] + 0.3)
    lg = ml.solve_lagrange(obs, start, seo.sensor_parameters(config))
    assert lg.converged and lg.orthonormality_error < 1e-9, (lg.iterations, lg.orthonormality_error)
    cov_min = ml.minimal_axis_covariance(minimal)
    sig = float(np.sqrt(np.trace(cov_min)))
    d = float(np.linalg.norm(lg.axis - ExplorerSpin.spin_axis(minimal.parameters)))
    assert d < 0.01 * sig, f"axes differ by {d:.2e} (sigma {sig:.2e})"
    rel = float(np.linalg.norm(lg.axis_covariance - cov_min) / np.linalg.norm(cov_min))
    assert rel < 1e-3, f"axis covariances differ by {rel:.2e} (relative Frobenius)"
    assert abs(lg.omega_deg_s - minimal.parameters["sdot_deg_s"]) < 0.01 * minimal.sigma_apriori["sdot_deg_s"]


def test_cli_solve_writes_solution(case, tmp_path):
    from spintrack.filters.cli.command import main
    from spintrack.filters.io.tape import write_tape

    config, tape, ch, data, init, res = case
    tp = tmp_path / "x.csv"
    write_tape(tp, tape)
    out = tmp_path / "sol.json"
    rc = main(["solve", str(tp), "--config", str(data_dir() / "sensors" / "explorer11.toml"), "--out", str(out),
               "--reject-k", "0", "--quiet"])
    assert rc == 0
    doc = json.loads(out.read_text())
    from spintrack.filters.estimation import parameters

    assert doc["format"] == "spintrack-solution/1" and doc["model"] == "explorer-spin" and doc["method"] == "batch"
    assert set(parameters.model_parameters(ExplorerSpin)) <= set(doc["parameters"]), sorted(doc["parameters"])
    assert set(doc["sigma"]) == set(FREE) and all(v > 0 for v in doc["sigma"].values())
    names = {d["source"]: d["n"] for d in doc["identified"]}
    left_out = doc["earth_edges"]["grazing"] + doc["earth_edges"]["ambiguous"]
    assert names["Sun"] == data.t_sun.size
    assert names["Earth horizon"] + names["Earth terminator"] + left_out == data.t_earth.size, (names, left_out)
    p = doc["parameters"]
    err = float(angular_separation_deg(ra_dec_to_axis(p["ra_deg"], p["dec_deg"]), ExplorerSpin.spin_axis(TRUTH)))
    sig = float(np.hypot(doc["sigma"]["xi1_deg"] * np.cos(np.radians(TRUTH["xi2_deg"])), doc["sigma"]["xi2_deg"]))
    assert err < 4.0 * sig, f"CLI axis error {err:.4f} deg, sigma {sig:.4f}"
    assert doc["rms_by_kind"]["sun amplitude"]["unit"] == "cosine"
