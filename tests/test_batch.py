"""Batch least squares (issue 4): Jacobians, truth recovery, outliers, rank, peers, CLI.

References: finite differences (Jacobian), the truth of seeded simulations
(recovery, chi-square of normalised errors), the analytic zero-cone limit of
the precessional model, scipy.optimize.least_squares on the same residual
function (peer). The A/C inertia ratio is tested in tests/test_slit_scanner.py.
"""
import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.stats import chi2, truncnorm

from spintrack.filters.estimation import batch, batch_problem, observations
from spintrack.filters.cli.command import main
from spintrack.filters.io.simulation import simulation_to_tape
from spintrack.filters.io.config import load_config
from spintrack.filters.io.scenarios import load_scenario
from spintrack.filters.io.solution import PARAMETER_KEYS, read_solution
from spintrack.models.attitude import FixedAxis, Precessional
from spintrack.models.frames import H_matrix
from spintrack.models.paths import data_dir
from spintrack.models.sensors.slit_scanner import SlitScanner
from spintrack.models.simulator import simulate

CONFIG = data_dir() / "sensors" / "ats3-scns.toml"
SCAT4 = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]
NINE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3", "gamma_deg", "sigma_deg",
        "epsilon_deg"]
TRUTH = dict(xi1_deg=179.34, xi2_deg=-0.63, s0_deg=263.38, sdot_deg_s=636.94307, sddot_deg_s2=1.4e-4,
             sdddot_deg_s3=0.0, gamma_deg=-11.102, sigma_deg=84.204, epsilon_deg=0.383)


def _truth(sim):
    return {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}


def _diff(key, a, b):
    d = a - b
    return (d + 180.0) % 360.0 - 180.0 if key == "s0_deg" else d


def _one_set(seed, **changes):
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=1, **changes)
    sim = simulate(scenario, seed)
    tape = simulation_to_tape(scenario, sim)
    obs = observations.observations_from_labels(tape, sim.source, sim.slit, load_config(CONFIG))
    return scenario, sim, tape, obs


@pytest.fixture(scope="module")
def day269():
    return _one_set(4269)


def _synthetic(zenith_deg, seed=1, duration_s=14.0, sigma_us=30.0, params=TRUTH):
    """Transits of eight stars at given zenith angles about the truth axis, Gaussian timing noise."""
    rng = np.random.default_rng(seed)
    H = np.asarray(H_matrix(params["xi1_deg"], params["xi2_deg"]))
    z = np.radians(np.broadcast_to(zenith_deg, (8,)))
    a = rng.uniform(0.0, 2 * np.pi, 8)
    stars = np.stack([np.sin(z) * np.cos(a), np.sin(z) * np.sin(a), np.cos(z)], -1) @ H  # S1 = H^T u
    tr = SlitScanner().predict_transits(params, stars, 0.0, duration_s)
    t = tr["t"] + rng.normal(0.0, sigma_us * 1e-6, tr["t"].size)
    return observations.Observations(t=t, directions=stars[tr["source"]], slit=tr["slit"],
                                     source=[f"star {i}" for i in tr["source"]])


def test_jacobian_matches_central_differences(day269):
    _, sim, _, obs = day269
    p = dict(_truth(sim), xi1_deg=_truth(sim)["xi1_deg"] + 0.01, sigma_deg=84.25)  # residuals of ~0.1 s
    r, J, labels = batch_problem.residuals_and_jacobian(obs, p, NINE)
    # steps: ~1e-5 of a turn in angle terms, scaled by t^k for the rate terms; central differences are
    # then good to ~h^2 f'''/6 ~ 1e-9 relative, well above round-off (1e-16 |r| / h)
    span = float(obs.t.max())
    steps = {"sddot_deg_s2": 1e-4 / span, "sdddot_deg_s3": 1e-4 / span ** 2, "sdot_deg_s": 1e-4}
    for i, k in enumerate(labels):
        h = steps.get(k, 1e-4)
        up, down = dict(p), dict(p)
        up[k] += h
        down[k] -= h
        fd = (batch_problem.residuals_and_jacobian(obs, up, NINE)[0] - batch_problem.residuals_and_jacobian(obs, down, NINE)[0]) / (2 * h)
        err = np.max(np.abs(fd - J[:, i])) / np.max(np.abs(J[:, i]))
        assert err < 1e-6, f"{k}: autodiff vs central differences differ by {err:.2e} of the column"


def test_residual_is_time_offset_of_transit():
    """r = g / (dg/dt): a transit moved by dt has residual dt to second order. g is a sinusoid of
    the azimuth (frequency omega = sdot in rad/s) plus a constant, so |g''/g'| <= omega / cos and
    |r - dt| <= omega dt^2 (loosely); a second Newton step leaves only round-off."""
    obs = _synthetic(64.3 + np.linspace(-10, 10, 8), sigma_us=0.0)
    shift = np.linspace(-100e-6, 100e-6, len(obs))
    moved = dataclasses.replace(obs, t=obs.t + shift)
    r, _, _ = batch_problem.residuals_and_jacobian(moved, TRUTH, SCAT4)
    omega = np.radians(TRUTH["sdot_deg_s"])
    err = np.abs(r - shift)
    assert np.all(err <= omega * shift ** 2 + 1e-13), f"max |r - dt| = {err.max() * 1e9:.3f} ns"
    assert err.max() > 1e-10  # the first-order residual is not exact
    r2, _, _ = batch_problem.residuals_and_jacobian(moved, TRUTH, SCAT4, newton_steps=2)
    assert np.max(np.abs(r2 - shift)) < 1e-12, f"two Newton steps: {np.max(np.abs(r2 - shift)) * 1e12:.2f} ps"


def test_truth_recovery_day269_set(day269):
    _, sim, _, obs = day269
    truth = _truth(sim)
    start = dict(truth, xi1_deg=truth["xi1_deg"] + 0.3, xi2_deg=truth["xi2_deg"] - 0.2, s0_deg=truth["s0_deg"] + 0.5,
                 sigma_deg=84.437, epsilon_deg=0.199)
    for free in (SCAT4, NINE):
        sol = batch.solve(obs, start if free == NINE else dict(truth, **{k: start[k] for k in SCAT4}), free)
        assert sol.converged and sol.iterations <= 50, sol.termination
        assert not sol.rank["deficient"]
        for k in free:
            z = _diff(k, sol.parameters[k], truth[k])
            assert abs(z) < 4 * sol.sigma[k], f"{len(free)} free: {k} off by {z / sol.sigma[k]:.2f} sigma"
        # kept residuals: 30 us noise truncated at 2 RMS; mean square and its sampling sd from truncnorm moments
        tn = truncnorm(-2.0, 2.0)
        m2, m4 = tn.moment(2), tn.moment(4)
        expected = 900.0 * m2
        sd = 900.0 * np.sqrt((m4 - m2 ** 2) / sol.n_used)
        ms = sol.rms_residual_us ** 2
        assert abs(ms - expected) < 4 * sd, f"post-fit RMS {sol.rms_residual_us:.1f} us, expected {np.sqrt(expected):.1f}"
        assert abs(sol.variance_factor - 1) < 4 * sd / expected * 1.5, f"variance factor {sol.variance_factor:.3f}"


def test_normalised_errors_are_chi_square_over_seeds():
    """20 seeded sets, SCAT's four unknowns: sum of ((est - truth)/sigma)^2 over seeds is chi^2(20)."""
    z = {k: [] for k in SCAT4}
    for seed in range(20):
        _, sim, _, obs = _one_set(1000 + seed, noise_rate_hz=0.0, moon=False)
        truth = _truth(sim)
        sol = batch.solve(obs, truth, SCAT4)
        for k in SCAT4:
            d = sol.parameters[k] - truth[k]
            if k == "s0_deg":
                d = (d + 180.0) % 360.0 - 180.0
            z[k].append(d / sol.sigma[k])
    lo, hi = chi2.ppf(0.0005, 20), chi2.ppf(0.9995, 20)  # two-sided 0.1 % per parameter
    for k, v in z.items():
        s = float(np.sum(np.square(v)))
        assert lo < s < hi, f"{k}: sum z^2 = {s:.1f} over 20 seeds, chi^2(20) 99.9 % range {lo:.1f}-{hi:.1f}"
        assert abs(np.mean(v)) < 3.3 / np.sqrt(20), f"{k}: mean z = {np.mean(v):.2f} (bias)"


def test_outlier_loop_removes_injected_gross_errors(day269):
    _, sim, _, obs = day269
    truth = _truth(sim)
    rng = np.random.default_rng(7)
    bad = rng.choice(len(obs), 10, replace=False)
    shifted = dataclasses.replace(obs, t=obs.t.copy())
    shifted.t[bad] += rng.choice([-2e-3, 2e-3], 10)
    sol = batch.solve(shifted, truth, NINE, reject_k=2.0)
    assert set(sol.rejected_rows.tolist()) == set(obs.row[bad].tolist()), \
        f"rejected {sorted(sol.rejected_rows.tolist())}, injected {sorted(obs.row[bad].tolist())}"
    clean = batch.solve(obs.select(np.setdiff1d(np.arange(len(obs)), bad)), truth, NINE, reject_k=None)
    for k in NINE:
        assert abs(sol.parameters[k] - clean.parameters[k]) < 1e-6 * clean.sigma[k], \
            f"{k}: after rejection {sol.parameters[k]!r} vs clean {clean.parameters[k]!r}"
    assert {e["row"] for e in sol.rejected} == set(obs.row[bad].tolist())
    assert all(abs(abs(e["residual_us"]) - 2000) < 200 for e in sol.rejected)


def test_precessional_reduces_to_fixed_axis_at_zero_cone():
    obs = _synthetic(64.3 + np.linspace(-10, 10, 8))
    pp = dict(xi1_deg=TRUTH["xi1_deg"], xi2_deg=TRUTH["xi2_deg"], theta_deg=0.0, psi0_deg=200.0, psidot_deg_s=-11.2,
              phi0_deg=TRUTH["s0_deg"] - 200.0, phidot_deg_s=TRUTH["sdot_deg_s"] + 11.2,
              gamma_deg=TRUTH["gamma_deg"], sigma_deg=TRUTH["sigma_deg"], epsilon_deg=TRUTH["epsilon_deg"])
    fa_params = dict(TRUTH, sddot_deg_s2=0.0)
    r_fa, _, _ = batch_problem.residuals_and_jacobian(obs, fa_params, SCAT4)
    r_pr, _, _ = batch_problem.residuals_and_jacobian(obs, pp, ["xi1_deg", "xi2_deg", "phi0_deg", "phidot_deg_s"], Precessional)
    assert np.max(np.abs(r_fa - r_pr)) < 1e-12, f"residuals differ by {np.max(np.abs(r_fa - r_pr)):.2e} s"
    fa = batch.solve(obs, fa_params, SCAT4, reject_k=None)
    pr = batch.solve(obs, pp, ["xi1_deg", "xi2_deg", "phi0_deg", "phidot_deg_s"], model=Precessional, reject_k=None)
    for a, b in (("xi1_deg", "xi1_deg"), ("xi2_deg", "xi2_deg"), ("s0_deg", "phi0_deg"), ("sdot_deg_s", "phidot_deg_s")):
        va = fa.parameters[a]
        vb = pr.parameters[b] + (pr.parameters["psi0_deg"] if b == "phi0_deg" else 0.0) \
            + (pr.parameters["psidot_deg_s"] if b == "phidot_deg_s" else 0.0)
        assert abs(((va - vb) + 180) % 360 - 180) < 1e-6 * fa.sigma[a], f"{a}: {va} vs {vb}"
        assert abs(fa.sigma[a] / pr.sigma[b] - 1) < 1e-6
    # everything free at zero cone: psi and phi are inseparable, and the solver says so
    full = batch.solve(obs, pp, ["xi1_deg", "xi2_deg", "theta_deg", "psi0_deg", "psidot_deg_s", "phi0_deg",
                                 "phidot_deg_s"], model=Precessional, reject_k=None)
    assert full.rank["deficient"], full.rank
    named = set().union(*[set(c) for c in full.rank["null_space"]])
    assert {"psi0_deg", "phi0_deg"} <= named, named


def test_rank_deficiency_gamma_sigma_in_narrow_zenith_band():
    free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "gamma_deg", "sigma_deg"]
    narrow = batch.solve(_synthetic(64.3 + np.linspace(-0.01, 0.01, 8)), TRUTH, free, reject_k=None)
    assert narrow.rank["deficient"] and narrow.rank["rank"] == 5, narrow.rank
    assert set(narrow.rank["null_space"][0]) == {"gamma_deg", "sigma_deg"}, narrow.rank["null_space"]
    assert narrow.sigma["gamma_deg"] is None and narrow.sigma["sigma_deg"] is None
    assert narrow.sigma["xi1_deg"] is not None
    assert any("rank deficient" in w for w in narrow.warnings)
    # left at the start, not noise: the undetermined combination did not move
    assert abs(narrow.parameters["gamma_deg"] - TRUTH["gamma_deg"]) < 0.05
    wide = batch.solve(_synthetic(64.3 + np.linspace(-10, 10, 8)), TRUTH, free, reject_k=None)
    assert not wide.rank["deficient"] and wide.rank["condition_number"] < 100, wide.rank["condition_number"]
    i, j = wide.labels.index("gamma_deg"), wide.labels.index("sigma_deg")
    assert wide.correlation[i, j] > 0.9, f"Gamma/sigma correlation {wide.correlation[i, j]:.3f} (Appendix D locus)"


def test_agrees_with_scipy_least_squares(day269):
    from scipy.optimize import least_squares

    _, sim, _, obs = day269
    truth = _truth(sim)
    start = dict(truth, xi1_deg=truth["xi1_deg"] + 0.05, s0_deg=truth["s0_deg"] + 0.05, sigma_deg=84.3)
    fun, jac, x0, labels = batch_problem.residual_function(obs, start, NINE)
    peer = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    ours = batch.solve(obs, start, NINE, reject_k=None)
    x_ours = np.array([ours.parameters[k] for k in labels])
    # both at the minimum: our sum of squares no larger than scipy's beyond its round-off. A residual is a
    # difference of times ~|t| s, good to ~eps |t|, so sum r^2 is good to ~2 eps sqrt(sum (r t)^2) (random
    # signs; 4.3e-12 of the sum here, and a 1e-15 relative change of x moves it by ~2e-12); 4 of those.
    # scipy 1.18's LM (Python 3.13) ends 1.4e-12 of the sum below ours, 0.34 of one such unit (issue 17)
    r_ours = fun(x_ours)
    cost_ours, cost_peer = float(np.sum(r_ours ** 2)), float(np.sum(fun(peer.x) ** 2))
    round_off = 2.0 * np.finfo(float).eps * math.sqrt(float(np.sum((r_ours * obs.t) ** 2)))
    assert cost_ours <= cost_peer + 4.0 * round_off, (cost_ours, cost_peer, round_off)
    # in units of each parameter's sigma: a step of d sigma changes chi-square by d^2, and chi-square
    # (~N = 892 here) is computed to ~N eps sqrt(N) ~ 6e-12, so no minimiser can place the minimum better
    # than d ~ sqrt(6e-12) ~ 2.4e-6 sigma; 1e-5 sigma leaves a factor 4 (scipy 1.17's LM stops ~1e-6 away)
    n = len(obs)
    floor = math.sqrt(n * np.finfo(float).eps * math.sqrt(n))
    for i, k in enumerate(labels):
        d = _diff(k, ours.parameters[k], peer.x[i])
        assert abs(d) < 4.0 * floor * ours.sigma[k], f"{k}: ours {ours.parameters[k]!r}, scipy {peer.x[i]!r}, " \
                                                     f"{abs(d) / ours.sigma[k]:.1e} sigma"


def test_joint_solution_shares_axis_and_refers_sets_to_epoch():
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2)
    sim = simulate(scenario, 17)
    obs = observations.observations_from_labels(simulation_to_tape(scenario, sim), sim.source, sim.slit, load_config(CONFIG))
    truth = _truth(sim)
    free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sigma_deg"]
    joint = batch.solve(obs, truth, free, joint=True)
    assert [e["set"] for e in joint.set_terms] == [1, 2]
    assert len(joint.labels) == 3 + 2 * 2
    for e in joint.set_terms:  # each set's azimuth, referred to the tape epoch, recovers the truth
        d = ((e["s0_deg"] - truth["s0_deg"]) + 180) % 360 - 180
        assert abs(d) < 4 * e["sigma_s0_deg"], f"set {e['set']}: s0 off by {d / e['sigma_s0_deg']:.1f} sigma"
    for k in ("xi1_deg", "xi2_deg", "sigma_deg"):
        assert abs(joint.parameters[k] - truth[k]) < 4 * joint.sigma[k]
    per = batch.solve_per_set(obs, truth, free)
    # shared terms: the joint sigma is about 1/sqrt(2) of one set's
    ratio = joint.sigma["xi1_deg"] / per[1].sigma["xi1_deg"]
    assert 0.55 < ratio < 0.85, f"joint/per-set sigma(xi1) = {ratio:.2f}, expected ~0.71 for two sets"


def test_mean_of_date_frame_matches_rotated_truth(day269):
    from spintrack.models.ephemeris import mean_of_date_rotation
    from spintrack.models.timescales import time_from_utc

    _, sim, tape, obs = day269
    P = mean_of_date_rotation(time_from_utc(tape.epoch))
    mod = dataclasses.replace(obs, directions=obs.directions @ P.T, frame="mean-of-date")
    truth_mod = {k: v for k, v in sim.truth["parameters_scenario_frame"].items() if k not in ("ra_deg", "dec_deg")}
    sol = batch.solve(mod, truth_mod, SCAT4)
    assert sol.frame == "mean-of-date"
    for k in SCAT4:
        d = sol.parameters[k] - truth_mod[k]
        d = (d + 180) % 360 - 180 if k == "s0_deg" else d
        assert abs(d) < 4 * sol.sigma[k], f"{k}: {d / sol.sigma[k]:.1f} sigma from the Table 3-VI (mean-of-date) truth"


def test_cli_solve_with_truth_labels(tmp_path, capsys):
    tape, truth = tmp_path / "t.csv", tmp_path / "truth.json"
    assert main(["simulate", "ats3-day269", "--seed", "11", "--sets", "1", "--out", str(tape),
                 "--truth", str(truth), "--quiet"]) == 0
    out = tmp_path / "sol.json"
    rc = main(["solve", str(tape), "--config", str(CONFIG), "--out", str(out), "--truth", str(truth),
               "--free", "xi1_deg,xi2_deg,s0_deg,sdot_deg_s,sddot_deg_s2,sigma_deg,epsilon_deg", "--per-set"])
    err = capsys.readouterr().err
    assert rc == 0, err
    doc = read_solution(out)
    assert set(PARAMETER_KEYS) <= set(doc["parameters"]) and 0 <= doc["parameters"]["s0_deg"] < 360
    assert set(doc["sigma"]) == set(doc["free"]) and doc["method"] == "batch" and doc["consistency"] == {}
    true = json.loads(truth.read_text())["parameters"]
    for k in doc["free"]:
        d = _diff(k, doc["parameters"][k], true[k])
        assert abs(d) < 5 * doc["sigma"][k], f"{k}: {d / doc['sigma'][k]:.1f} sigma (start from config a priori)"
    assert doc["n_used"] < doc["n_pulses"] and doc["identified"] and doc["sets"][0]["set"] == 1
    rows = json.loads(truth.read_text())["rows"]
    n_obs = sum(1 for r in rows if r["source"] not in (None, "Moon", "Sun"))
    assert len(doc["rejected"]) == n_obs - doc["n_used"] > 0
    assert "arcsec" in err and "RMS residual" in err and "rejected transits" in err
    # bad input: exit 2, no output written
    bad = tmp_path / "bad.json"
    assert main(["solve", str(tape), "--config", str(CONFIG), "--out", str(bad), "--truth", str(truth),
                 "--free", "xi1_deg,warp_deg"]) == 2
    assert not bad.exists()
