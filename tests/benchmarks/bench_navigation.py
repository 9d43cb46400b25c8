"""Benchmark of Moon navigation over the 8-day arc, 25 Sept - 3 Oct 1968 (issue 6; seed 001 Ch. 4 II.B.3).

One noise-free simulation of the Table 4-VIII sightings on a propagated
orbit (data sets of 25 scans every 120 s inside each window), then, with
seeded errors added to the measured times / given attitudes:

* A: 5 us timing noise, true attitudes;
* B: A + per-set attitude errors (xi1 1.5e-3, xi2 1.3e-3, s0 1e-3 deg,
  the size of a single-set star solution: formats.md's example sigmas);
* C: B + Table 4-IX's corrections as uncorrected biases;
* D: C with the 24 per-(day, slit) corrections estimated (100 us a-priori);
* E: B + Table-4-IX-like biases from the Ch. 2 E phase law (its 6
  coefficients fitted to Table 4-IX: 31 us rms residual), estimated with the
  phase model (``correction_model="phase"``, no a-priori).

For each: position error true - estimated over the arc (GCRS x, y, z as
Figures 4-17/4-18, and radial/along/cross), during the sighting windows
and at most over the 8 days, the reported 1-sigma, and the time to converge
from a (30 km, 2 m/s) a-priori error.  The report: 9 <= dx, dy <= 27 km
during the observations, -6..58 km over the 8 days, |dz| ~ |dr| dominating.
"""
from __future__ import annotations

import time

import numpy as np

PERTURB = np.array([30.0, -20.0, 15.0, 1e-3, -2e-3, 1e-3])
ATT_SIGMA = {"xi1_deg": 1.5e-3, "xi2_deg": 1.3e-3, "s0_deg": 1e-3}


def _errors(sol, sim):
    from spintrack.filters.navigation.differential_correction import position_errors

    tau_all = np.arange(0.0, float(sim.truth_trajectory.t_s[-1]) - 600.0, 1800.0)
    d_all, rsw_all = position_errors(sol.trajectory, sim.truth_trajectory, tau_all)
    d_obs, rsw_obs = position_errors(sol.trajectory, sim.truth_trajectory, sim.tau_s[:: max(1, len(sim) // 200)])
    return d_all, rsw_all, d_obs, rsw_obs


def _case(label, sim, obs, truth_coef=None, **kw):
    from spintrack.filters.navigation import differential_correction as N
    from spintrack.models.timescales import time_from_utc

    t0 = time.perf_counter()
    sol = N.solve_orbit(obs, sim.truth_state + PERTURB, time_from_utc(sim.orbit_epoch_utc),
                        force_model=sim.force_model, tables=sim.tables, **kw)
    elapsed = time.perf_counter() - t0
    d_all, rsw_all, d_obs, rsw_obs = _errors(sol, sim)
    mx = np.max(np.abs(d_all), axis=0)
    ob = np.max(np.abs(d_obs), axis=0)
    rsw = np.max(np.abs(rsw_all), axis=0)
    detail = (f"n={sol.n_used}, rms {sol.rms_residual_us:.2f} us, {sol.iterations} it, "
              f"max |dx,dy,dz| over 8 d {mx[0]:.1f}, {mx[1]:.1f}, {mx[2]:.1f} km; in windows {ob[0]:.1f}, "
              f"{ob[1]:.1f}, {ob[2]:.1f} km; max radial/along/cross {rsw[0]:.1f}/{rsw[1]:.1f}/{rsw[2]:.1f} km; "
              f"sigma(x0) {sol.sigma[0]:.1f}, {sol.sigma[1]:.1f}, {sol.sigma[2]:.1f} km")
    if sol.nonlinearity is not None:
        detail += f"; nonlinearity index {sol.nonlinearity['max']:.2f} (linear below 0.3)"
    if sol.phase_coefficients_us:
        detail += "; phase law " + ", ".join(f"{k} {v:.1f}+-{e:.1f}" for k, (v, e) in sol.phase_coefficients_us.items())
        if truth_coef is not None:
            detail += " (true " + ", ".join(f"a{j} {a:.1f}, b{j} {b:.1f}" for j, (a, b) in truth_coef.items()) + ") us"
    return (f"Moon navigation 8-day arc, {label}", f"converged in {elapsed:.1f} s" if sol.converged
            else f"NOT converged ({sol.reason}) {elapsed:.1f} s", detail,
            "tens of km, dz dominant (Figs 4-17/18); < 30 s")


def bench_navigation():
    from spintrack.filters.navigation import differential_correction as N
    from spintrack.models.orbit import simulate_nav as S

    t0 = time.perf_counter()
    sim = S.simulate_moon_navigation(S.NavScenario(sigma_us=0.0), 2024)
    t_sim = time.perf_counter() - t0
    rng = np.random.default_rng(7)
    from spintrack.models.orbit.measurements import ATTITUDE_KEYS

    base = N.observations_from_simulation(sim, attitude="true", sigma_us=5.0)
    noise = rng.normal(0.0, 5e-6, len(base))
    rows = []

    a = N.observations_from_simulation(sim, attitude="true", sigma_us=5.0)
    a.t = a.t + noise
    rows.append(_case("A: 5 us noise, true attitude", sim, a))

    b = N.observations_from_simulation(sim, attitude="true", sigma_us=5.0)
    b.t = a.t.copy()
    offsets = {int(k): {n: s * rng.standard_normal() for n, s in ATT_SIGMA.items()} for k in np.unique(b.set_key)}
    for n, s in ATT_SIGMA.items():
        col = ATTITUDE_KEYS.index(n)
        b.attitude[:, col] += np.array([offsets[int(k)][n] for k in b.set_key])
    rows.append(_case("B: A + per-set attitude errors", sim, b))

    c = N.observations_from_simulation(sim, attitude="true", sigma_us=5.0)
    c.attitude = b.attitude.copy()
    bias = np.array([S.TABLE_4_IX_US[d][s - 1] for d, s in zip(c.day, c.slit)]) * 1e-6
    c.t = b.t - bias
    rows.append(_case("C: B + Table 4-IX biases uncorrected", sim, c))
    rows.append(_case("D: C, 24 corrections estimated (100 us a-priori)", sim, c, estimate_corrections=True,
                      correction_apriori_us=100.0))
    coef, fit_rows = S.fit_phase_law_to_table_4_ix([d for d, _, _ in S.ARC_1968])
    e = N.observations_from_simulation(sim, attitude="true", sigma_us=5.0)
    e.attitude = b.attitude.copy()
    from spintrack.models.orbit.integrate import interpolate_state
    from spintrack.models.timescales import time_from_utc

    r_sc = np.array([np.asarray(interpolate_state(sim.truth_trajectory, float(t)))[:3] for t in e.tau_s])
    phase = S.moon_phase_angle_deg(time_from_utc(sim.orbit_epoch_utc), e.tau_s, r_sc)
    e.t = b.t - 1e-6 * S.phase_law_correction_us(phase, e.slit, coef)
    fit_rms = float(np.sqrt(np.mean([r["residual_us"] ** 2 for r in fit_rows])))
    rows.append(_case(f"E: B + phase-law biases (fit to Table 4-IX, rms {fit_rms:.1f} us), phase law estimated",
                      sim, e, truth_coef=coef, correction_model="phase", nonlinearity_check=True))
    rows.insert(0, ("Simulate the 8-day Moon arc (Table 4-VIII windows, propagated orbit)", f"{t_sim:.1f} s",
                    f"{len(sim)} egress transits, {len(sim.attitude_true)} data sets", "-"))
    return rows


if __name__ == "__main__":
    for row in bench_navigation():
        print(" | ".join(row))
