"""Ejected-probe navigation (seed 001, Ch. 4 eqs. 5-6, 16, 18; Tables 4-IV, 4-V): simulation and 8-unknown solve.

References independent of the code under test: the closed-form relative
motion of eq. (18) (Clohessy-Wiltshire, :mod:`spintrack.models.orbit.probe`) within
its stated order O(rho^2 / r); central finite differences through the
propagation; the truth of a seeded simulation (noise-free: exact recovery;
40 us noise: chi-square of the error under the reported covariance); the
printed Tables 4-IV / 4-V (transcription, the distance column, the report's
"major error perpendicular to the orbital plane").
"""
import csv
import re
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from spintrack.filters.navigation.differential_correction import rsw_basis
from spintrack.models.jaxconfig import jnp
from spintrack.models.orbit import measurements as M
from spintrack.models.orbit import probe as P
from spintrack.models.orbit import simulate_probe as SP
from spintrack.filters.navigation import probe_experiment as PX
from spintrack.models.orbit.forces import GM_EARTH_KM3_S2
from spintrack.models.orbit.integrate import interpolate_state, propagate_orbit
from spintrack.models.seed_tables import load_table, table_path

PERTURB = np.array([30.0, -20.0, 15.0, 1e-3, -2e-3, 1e-3])     # km, km/s a-priori error
SEED = Path(__file__).resolve().parents[2] / "shared" / "seeds" / "001_bf28f4c9a2b9c5a7.txt"


@pytest.fixture(scope="module")
def sim():
    """Table 4-IV geometry, 5 min - 6 h, one 6-scan data set every 30 min (216 transits), noise-free."""
    return SP.simulate_probe_navigation(SP.table_4_iv_scenario(sigma_us=0.0, set_interval_s=1800.0), 7)


def _design_start(s):
    return SP.ejection_ra_dec_deg(s.truth_state, *SP.DESIGN_EJECTION_DEG)


def test_simulated_geometry_matches_the_closed_form(sim):
    """The spacecraft-to-probe vector at each transit in R (Figure 4-7) vs eq. (18) to O(rho^2/r); each transit
    puts the eq.-(18) direction in the slit plane to O(rho/r) and the numerical one to round-off.

    Measured: 0.20 rho^2/r, 0.17 rho/r, 4.9e-11 rad."""
    a = np.linalg.norm(sim.truth_state[:3])
    n = np.sqrt(GM_EARTH_KM3_S2 / a**3)
    A0, E0 = np.radians(sim.scenario.azimuth_deg), np.radians(sim.scenario.elevation_deg)
    worst_pos, worst_plane_cf, worst_plane = 0.0, 0.0, 0.0
    for i in range(0, len(sim), 5):
        tau = sim.tau_s[i]                          # noise-free: t == t_true
        x1 = np.asarray(interpolate_state(sim.truth_trajectory, tau))
        x2 = np.asarray(interpolate_state(sim.probe_trajectory, tau))
        basis = np.asarray(P.rsz_basis(jnp.asarray(x1[:3]), jnp.asarray(x1[3:])))
        rel = basis @ (x2[:3] - x1[:3])
        cf = np.asarray(P.probe_rsz(sim.speed_km_s, A0, E0, n * tau, n))
        rho = np.linalg.norm(rel)
        worst_pos = max(worst_pos, np.linalg.norm(rel - cf) / (rho**2 / a))
        att = np.array([sim.attitude_true[int(sim.set_key[i])][k] for k in M.ATTITUDE_KEYS])
        nj = np.asarray(M.slit_normal(jnp.asarray(att), sim.t[i], int(sim.slit[i]) - 1))
        worst_plane_cf = max(worst_plane_cf, abs(nj @ (basis.T @ cf)) / np.linalg.norm(cf) / (rho / a))
        worst_plane = max(worst_plane, abs(nj @ (x2[:3] - x1[:3])) / rho)
    assert worst_pos < 1.0, f"|numerical - eq. 18| reaches {worst_pos:.2f} rho^2/r"
    assert worst_plane_cf < 1.0, f"eq.-18 direction off the slit plane by {worst_plane_cf:.2f} rho/r"
    # Newton leaves the time at round-off: spin rate x a few ulp of t (~1.5e-10 rad at 6 h)
    bound = 4 * np.radians(sim.scenario.attitude["sdot_deg_s"]) * np.spacing(sim.t.max())
    assert worst_plane < bound, f"numerical direction off the slit plane by {worst_plane:.1e} rad (bound {bound:.1e})"
    # the ejection direction handed to the estimator is (A0, E0) in R at ejection
    u = np.asarray(M.probe_direction_unit(np.radians(sim.ejection_ra_deg), np.radians(sim.ejection_dec_deg)))
    local = np.asarray(P.rsz_basis(jnp.asarray(sim.truth_state[:3]), jnp.asarray(sim.truth_state[3:]))) @ u
    assert np.degrees(np.arctan2(local[1], local[0])) == pytest.approx(9.0, abs=1e-9)
    assert np.degrees(np.arcsin(local[2])) == pytest.approx(-40.0, abs=1e-9)
    # 108 transits per hour, the report's rate (n = 324 at 3 h ... 639 at 6 h: 105 per hour)
    assert len(sim) == 12 * 18, len(sim)


def test_table_4_v_distance_column_is_eq_18():
    """Table 4-V's Dist. (max distance in 0.5 h..T) is eq. (18) with A0 = -2 deg 19', E0 = -40 deg, 3 ft/s, within
    the printed rounding plus the 24 h vs sidereal-day ambiguity (2 %)."""
    t = load_table("4-V")
    n = 2 * np.pi / 86164.0905
    A0, E0 = np.radians(SP.TABLE_4_V_EJECTION_DEG[0]), np.radians(SP.TABLE_4_V_EJECTION_DEG[1])
    for row in t[t["T_h"] <= 6]:
        hours = np.linspace(0.5, row["T_h"], 200)
        d = max(np.linalg.norm(np.asarray(P.probe_rsz(SP.EJECTION_SPEED_M_S * 1e-3, A0, E0, n * h * 3600, n)))
                for h in hours)
        assert abs(d / row["dist_km"] - 1) < 0.02, f"T {row['T_h']}: eq. 18 {d:.2f} km, printed {row['dist_km']}"


@pytest.mark.skipif(not SEED.is_file(), reason="shared/seeds not beside the repository")
@pytest.mark.parametrize("name", ["table_4-IV", "table_4-V"])
def test_table_transcription_is_printed_in_the_cited_lines(name):
    """Every number of the CSV occurs in the cited seed lines (the OCR detaches minus signs: '- 9.0')."""
    lines = table_path(name).read_text(encoding="utf-8").split("\n")
    a, b = map(int, re.search(r"lines (\d+)-(\d+)", next(l for l in lines if l.startswith("# source:"))).groups())
    text = "\n".join(SEED.read_text(encoding="utf-8").split("\n")[a - 1:b])
    text = re.sub(r"-\s+(?=[\d.])", "-", text)
    printed = {Decimal(tok) for tok in re.findall(r"(?<![\d.])-?\d*\.?\d+", text)}
    rows = csv.DictReader([l for l in lines if not l.startswith("#")])
    cells = [c for row in rows for k, c in row.items() if k != "converged" and c]
    assert len(cells) >= 39, len(cells)          # 4-IV: 3 rows of 12 numbers + T, n, dist of "No convergence"
    missing = [c for c in cells if Decimal(c) not in printed]
    assert not missing, f"{name}: not printed in lines {a}-{b}: {missing}"


def test_probe_partials_match_finite_differences(sim):
    """dt_c/d(X1(t0), a, e) of eq. (16) vs central differences through both propagations."""
    obs = PX.probe_observations(sim, attitude="true", mask=np.arange(len(sim)) % 9 == 0)
    traj = sim.truth_trajectory
    n_steps = traj.t_s.shape[0] - 1
    ra, dec = np.radians(sim.ejection_ra_deg), np.radians(sim.ejection_dec_deg)

    def tc(p):
        u = np.asarray(M.probe_direction_unit(p[6], p[7]))
        x2 = p[:6] + np.concatenate([np.zeros(3), sim.speed_km_s * u])
        t1 = propagate_orbit(sim.force_model, 0.0, jnp.asarray(p[:6]), 300.0, n_steps, True)
        t2 = propagate_orbit(sim.force_model, 0.0, jnp.asarray(x2), 300.0, n_steps, True)
        return M.probe_transit_and_partials(t1, t2, obs.attitude, obs.t, obs.tau_s, obs.slit - 1, sim.speed_km_s,
                                            p[6], p[7])[0]

    _, dtc, _ = M.probe_transit_and_partials(traj, sim.probe_trajectory, obs.attitude, obs.t, obs.tau_s,
                                             obs.slit - 1, sim.speed_km_s, ra, dec)
    p0 = np.concatenate([sim.truth_state, [ra, dec]])
    steps = [0.1] * 3 + [1e-5] * 3 + [1e-5] * 2
    fd = np.stack([(tc(p0 + h * e) - tc(p0 - h * e)) / (2 * h) for h, e in zip(steps, np.eye(8))], axis=1)
    for block in (slice(0, 3), slice(3, 6), slice(6, 8)):
        scale = np.max(np.abs(dtc[:, block]))
        err = np.max(np.abs(fd[:, block] - dtc[:, block])) / scale
        # t_c round-off ~1e-12 s over the steps; the O(h^2) truncation is far below
        assert err < 1e-4, f"partials differ from differences by {err:.2e} (block {block})"


def test_noise_free_sightings_recover_the_truth(sim):
    """6 h of noise-free transits, from 30 km / 2 m/s off and the design ejection (A0 0, E0 -45: 9.5 deg off):
    state and ejection direction back to the Newton level, each parameter < 1e-5 of its 40 us sigma."""
    obs = PX.probe_observations(sim, attitude="true", sigma_us=40.0)
    sol = PX.solve_probe(sim, obs, sim.truth_state + PERTURB, _design_start(sim))
    assert sol.converged, sol.reason
    truth = np.concatenate([sim.truth_state, [sim.ejection_ra_deg, sim.ejection_dec_deg]])
    rel = np.abs(sol.values - truth) / sol.sigma
    assert rel.max() < 1e-5, f"error / sigma {rel.max():.1e} ({sol.names[int(rel.argmax())]}); sigma {sol.sigma}"
    assert sol.rms_residual_us < 1e-3, f"rms {sol.rms_residual_us:.2e} us"


def test_40us_noise_error_within_reported_covariance(sim):
    """40 us Gaussian errors (seeded): the position error's chi-square (3 dof) under the reported covariance
    below the 3-sigma probability (99.73 %), the 8-vector's below chi2(8) 99.73 %; post-fit RMS consistent
    with 40 us; the largest sigma is cross-track (the report: "the major error is in the direction
    perpendicular to the orbital plane")."""
    rng = np.random.default_rng(2024)
    obs = PX.probe_observations(sim, sigma_us=40.0, noise_s=rng.normal(0.0, 40e-6, len(sim)))
    sol = PX.solve_probe(sim, obs, sim.truth_state + PERTURB, _design_start(sim))
    assert sol.converged, sol.reason
    e = PX.probe_errors(sol, sim)
    p3 = stats.chi2.cdf(9.0, 1)                       # the probability of 3 sigma in one dimension
    assert e["q_pos"] < stats.chi2.ppf(p3, 3), f"q {e['q_pos']:.2f}; dr {e['dr_km']} km, sigma {e['sigma_r_km']}"
    truth = np.concatenate([sim.truth_state, [sim.ejection_ra_deg, sim.ejection_dec_deg]])
    d = truth - sol.values
    q8 = float(d @ np.linalg.solve(sol.covariance, d))
    assert q8 < stats.chi2.ppf(p3, 8), f"8-parameter q {q8:.2f}"
    dof = sol.n_used - 8
    assert abs(sol.rms_residual_us**2 * sol.n_used / dof / 40.0**2 - 1) < 3 * np.sqrt(2.0 / dof), sol.rms_residual_us
    R = rsw_basis(sim.truth_state)
    sig_rsw = np.sqrt(np.diag(R @ sol.covariance[:3, :3] @ R.T))
    assert sig_rsw[2] > max(sig_rsw[:2]), f"sigma radial/along/cross {sig_rsw} km"


def test_cli_writer_tape_and_truth_agree_with_the_simulation(sim, tmp_path):
    """`spintrack simulate-nav --scenario probe`: the tape re-reads to the simulated
    transits of the same seed and interval, with 40 us noise, one truth row per pulse."""
    import json

    from spintrack.filters.io.tape_reader import read_tape

    from spintrack.filters.cli.command import main

    assert main(["simulate-nav", "--scenario", "probe", "--table", "4-IV", "--seed", "7", "--out", str(tmp_path),
                 "--interval", "1800", "--quiet"]) == 0
    tape = read_tape(tmp_path / "probe-1968-07-20.csv")
    doc = json.loads((tmp_path / "probe-1968-07-20.truth.json").read_text())
    assert len(tape) == len(doc["rows"]) == len(sim)
    t_true = np.array([r["t_true"] for r in doc["rows"]])
    assert np.max(np.abs(t_true - np.sort(sim.t_true))) < 1e-9
    noise_us = (np.asarray(tape.t) - t_true) * 1e6
    # 216 N(0, 40 us) draws: sample sigma within 4 standard errors (40 / sqrt(2 n))
    assert abs(noise_us.std() - 40.0) < 4 * 40.0 / np.sqrt(2 * noise_us.size), noise_us.std()
    assert doc["probe"]["ra_deg"] == pytest.approx(sim.ejection_ra_deg, abs=1e-12)
