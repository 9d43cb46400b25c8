"""Benchmark of the orbit + attitude EKF over the 8-day arc, 25 Sept - 3 Oct 1968 (issue 6; seed 001 Ch. 4).

The Moon-egress simulation of bench_navigation.py (Table 4-VIII windows, data sets of 25 scans every
120 s, propagated orbit) plus simulated star transits of the same sets (Hipparcos to V 3.0, the
simulator's detection model, Moon blanking), with seeded noise: 5 us on the Moon, 30 us on the stars.
The filter is given per-set attitudes perturbed by its priors (azimuth 0.05 deg, spin rate 1e-3 deg/s,
axis 0.02 deg) and the orbit 30 km / 2 m/s off (bench_navigation's PERTURB) with that sigma.

Rows: the filter with stars (attitude estimated), filtered and RTS-smoothed, one pass and two
(the second linearised about the first's smoothed estimate); the filter on the Moon transits alone
with the true attitude (as the batch takes it), no process noise, one and two passes; the batch
(spintrack.filters.navigation.differential_correction.solve_orbit, true attitude) on the same Moon transits.  Position errors true -
estimated at the transit times (inside the windows: radial/along/cross worst), at the final transit,
the final reported sigma, the NIS mean against its 95 % bounds, run time.
"""
from __future__ import annotations

import time

import numpy as np

PERTURB = np.array([30.0, -20.0, 15.0, 1e-3, -2e-3, 1e-3])
P0 = np.diag([30.0 ** 2] * 3 + [2e-3 ** 2] * 3)


def _rsw_worst(rsw):
    m = np.max(np.abs(rsw), axis=0)
    return f"{m[0]:.2f}/{m[1]:.2f}/{m[2]:.2f}"


def _row(label, res, elapsed, sigma_note=True):
    from spintrack.filters.estimation.consistency import mean_bounds95

    fin = res.position_error_rsw_km[-1]
    sig = np.sqrt(np.diag(res.final_covariance))[:3]
    lo, hi = mean_bounds95(res.nis.size, 1)
    parts = [f"n={res.nis.size} updates ({int(res.is_moon.sum())} Moon)",
             f"filtered worst radial/along/cross in windows {_rsw_worst(res.position_error_rsw_km)} km",
             f"final R/S/W {fin[0]:.2f}/{fin[1]:.2f}/{fin[2]:.2f} km (sigma x,y,z {sig[0]:.2f}, {sig[1]:.2f}, "
             f"{sig[2]:.2f} km)"]
    if res.smoothed is not None:
        parts.append(f"smoothed worst {_rsw_worst(res.smoothed_position_error_rsw_km)} km")
    parts.append(f"NIS mean {res.nis.mean():.3f} (95 % [{lo:.3f}, {hi:.3f}])")
    parts.append(f"{res.references} reference propagations, {res.relinearisations} re-linearisations")
    return (label, f"{elapsed:.1f} s", "; ".join(parts), "km-level, NIS inside bounds; < 5 min")


def bench_orbit_filter():
    from spintrack.filters.navigation import differential_correction as N
    from spintrack.filters.navigation import orbit_filter as OF
    from spintrack.filters.navigation import orbit_transits as OT
    from spintrack.filters.navigation.transit_kernels import interp_rows
    from spintrack.models.orbit import simulate_nav as S
    from spintrack.models.timescales import time_from_utc

    rows = []
    t0 = time.perf_counter()
    sim = S.simulate_moon_navigation(S.NavScenario(sigma_us=0.0), 2024)
    stars = OT.simulate_star_transits(sim, 5, sigma_us=30.0, magnitude_limit=3.0)
    rows.append(("Simulate the 8-day arc: Moon egress + star transits", f"{time.perf_counter() - t0:.1f} s",
                 f"{len(sim)} Moon, {stars['t'].size} star transits, {len(sim.attitude_true)} data sets", "-"))
    epoch = time_from_utc(sim.orbit_epoch_utc)
    rng = np.random.default_rng(7)
    moon_t = sim.t + rng.normal(0.0, 5e-6, len(sim))

    # filter with stars, attitude estimated from perturbed per-set priors
    obs = OT.transits_from_simulation(sim, stars, attitude="true", moon_sigma_us=5.0, moon_t=moon_t)
    from tests.test_orbit_filter import _given_attitude     # the same draws as the test (its ATT_SIGMA)

    obs.set_attitude = _given_attitude(sim, obs, rng)
    t0 = time.perf_counter()
    for it in (1, 2):
        t0 = time.perf_counter()
        res = OF.track_orbit(obs, sim.truth_state + PERTURB, P0, epoch, force_model=sim.force_model,
                             tables=sim.tables, truth=sim.truth_trajectory, smooth=True, iterations=it)
        rows.append(_row(f"Orbit EKF 8-day arc: stars + Moon, attitude estimated, RTS, {it} pass(es)", res,
                         time.perf_counter() - t0))
        del res

    # Moon only, true attitude, no process noise (the batch's problem plus the prior)
    obs_m = OT.transits_from_simulation(sim, None, attitude="true", moon_sigma_us=5.0, moon_t=moon_t)
    moon_only = {}
    for it in (1, 2):
        t0 = time.perf_counter()
        moon_only[it] = OF.track_orbit(obs_m, sim.truth_state + PERTURB, P0, epoch, force_model=sim.force_model,
                                       tables=sim.tables, truth=sim.truth_trajectory, smooth=True, iterations=it,
                                       settings=OF.OrbitFilterSettings(estimate_attitude=False,
                                                                       accel_noise_km_s2_sqrt_s=0.0))
        rows.append(_row(f"Orbit EKF 8-day arc: Moon only, true attitude, no process noise, {it} pass(es)",
                         moon_only[it], time.perf_counter() - t0))

    # batch on the same Moon transits
    nav = N.observations_from_simulation(sim, attitude="true", sigma_us=5.0)
    nav.t = moon_t
    nav.tau_s = sim.tau_s + (moon_t - sim.t)
    t0 = time.perf_counter()
    sol = N.solve_orbit(nav, sim.truth_state + PERTURB, epoch, force_model=sim.force_model, tables=sim.tables)
    el_b = time.perf_counter() - t0
    _, rsw_b = N.position_errors(sol.trajectory, sim.truth_trajectory, obs_m.tau_s)
    xb = interp_rows(sol.trajectory, obs_m.tau_s[-1:])[0][0]
    # batch combined with the filter's prior (information form), compared with the Moon-only EKF
    from spintrack.models.orbit.integrate import interpolate_stm

    Ib, Ip = np.linalg.inv(sol.covariance[:6, :6]), np.linalg.inv(P0)
    Pe = np.linalg.inv(Ib + Ip)
    xe = Pe @ (Ib @ sol.state + Ip @ (sim.truth_state + PERTURB))
    Phi = np.asarray(interpolate_stm(sol.trajectory, float(obs_m.tau_s[-1])))
    Pk = Phi @ Pe @ Phi.T
    agree = []
    for it, res_m in moon_only.items():
        d = res_m.final_state - (xb + Phi @ (xe - sol.state))
        maha = float(np.sqrt(d @ np.linalg.solve(Pk, d)))
        ratio = np.sqrt(np.diag(res_m.final_covariance)[:3] / np.diag(Pk)[:3])
        agree.append(f"{it} pass(es) {maha:.3f} sigma, position sigma ratios {ratio[0]:.3f}, {ratio[1]:.3f}, "
                     f"{ratio[2]:.3f}")
    fin = rsw_b[-1]
    rows.append(("Batch solve_orbit 8-day arc, same Moon transits, true attitude", f"{el_b:.1f} s",
                 f"worst radial/along/cross in windows {_rsw_worst(rsw_b)} km; final R/S/W {fin[0]:.2f}/{fin[1]:.2f}/"
                 f"{fin[2]:.2f} km; sigma(x0) {sol.sigma[0]:.2f}, {sol.sigma[1]:.2f}, {sol.sigma[2]:.2f} km; "
                 f"Moon-only EKF vs batch+prior at the last transit: " + "; ".join(agree),
                 "agreement a fraction of sigma"))
    return rows


if __name__ == "__main__":
    for row in bench_orbit_filter():
        print(" | ".join(row))
