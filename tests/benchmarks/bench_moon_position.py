"""Benchmark: the Moon's position from egress transits, spacecraft known (issue 6; seed 001 Ch. 4 II.B.4).

Simulated Table 4-VIII sightings (:mod:`spintrack.models.orbit.simulate_nav`, data
sets of 25 scans every 120 s) on the propagated orbit; the Moon of the
simulation is DE421, so the error of a solution is its estimated
correction to DE421.  Every solve starts 3000 km off (the report: "initial
guesses, several 1000 km from the solution led to the right solution").

* A: 8-day arc (25 Sept - 3 Oct), 5 us noise, true attitudes, the true
  spacecraft orbit, the "orbit" model (a correction to the Moon's state);
* B: A with the "per-day" model (an offset per night);
* C: A with Table 4-IX's corrections as uncorrected biases (Figure 4-24);
* D: A with the spacecraft's trajectory from an orbit solution
  (:func:`spintrack.filters.navigation.differential_correction.solve_orbit`) of an *independent* set of the
  same transits (another 5 us noise draw, per-set attitude errors of a
  star solution), as the report's three independent transit sets;
* E: all ten days of Table 4-VIII (5 Sept - 3 Oct, the report's single
  28-day solution; sets every 600 s), orbit model.

Each: the Moon's position error (DE421 - estimate, GCRS x, y, z) at the
start, middle and end of the interval (Figure 4-23's three days) and at
most over hourly samples, the reported 1-sigma, time.  Report: "the
difference lies between -50 and 40 kms" (corrected times), -50..480 km
uncorrected (Figure 4-24).
"""
from __future__ import annotations

import time

import numpy as np

START_KM = np.array([2000.0, -1500.0, 1500.0])
PERTURB = np.array([30.0, -20.0, 15.0, 1e-3, -2e-3, 1e-3])


def _start(model, n_days=None):
    if model == "orbit":
        return np.concatenate([START_KM, np.zeros(3)])
    if model == "per-day":
        return np.tile(START_KM, n_days)
    return START_KM.copy()


def _case(label, obs, traj, sim, model, epoch, target="-50..+40 km (Fig. 4-23); < 60 s"):
    from spintrack.filters.navigation import moon_position as MP

    t0 = time.perf_counter()
    corr = MP.make_correction(model, obs, epoch)
    sol = MP.solve_moon_position(obs, traj, epoch, tables=sim.tables, correction=corr,
                                 p0=_start(model, len(corr.days)))
    elapsed = time.perf_counter() - t0
    lo, hi = float(np.min(obs.tau_s)), float(np.max(obs.tau_s))
    if model == "per-day":
        taus, days = obs.tau_s, obs.day
    else:
        taus, days = np.arange(lo, hi, 3600.0), None
    err = -sol.offset_km(taus, days)            # DE421 (truth) - estimate
    sig = np.sqrt(np.einsum("nii->ni", sol.position_covariance(taus, days)))
    # three instants: first, middle, last sighting (Figure 4-23's beginning, middle and end)
    pick = [int(np.argmin(np.abs(obs.tau_s - x))) for x in (lo, obs.tau_s[len(obs) // 2], hi)]
    e3 = -sol.offset_km(obs.tau_s[pick], obs.day[pick])
    three = "; ".join(f"{obs.day[i]}: ({e[0]:+.1f}, {e[1]:+.1f}, {e[2]:+.1f})" for i, e in zip(pick, e3))
    detail = (f"n={sol.n_used}, rms {sol.rms_residual_us:.2f} us, {sol.iterations} it; error x,y,z in "
              f"[{err.min():+.1f}, {err.max():+.1f}] km over the arc (max |.| {np.max(np.abs(err), axis=0).round(1)}), "
              f"1-sigma up to {np.max(sig, axis=0).round(1)} km; at {three}")
    return (f"Moon position, {label}", f"{'converged' if sol.converged else 'NOT converged: ' + sol.reason} "
            f"in {elapsed:.1f} s", detail, target)


def bench_moon_position():
    from spintrack.filters.navigation import differential_correction as N
    from spintrack.models.orbit import simulate_nav as S
    from spintrack.models.timescales import time_from_utc

    rows = []
    t0 = time.perf_counter()
    sim = S.simulate_moon_navigation(S.NavScenario(sigma_us=0.0), 2024)
    rows.append(("Simulate the 8-day Moon arc (Table 4-VIII windows)", f"{time.perf_counter() - t0:.1f} s",
                 f"{len(sim)} egress transits, {len(sim.attitude_true)} data sets", "-"))
    epoch = time_from_utc(sim.orbit_epoch_utc)
    rng = np.random.default_rng(7)
    a = N.observations_from_simulation(sim, attitude="true", sigma_us=5.0)
    noise = rng.normal(0.0, 5e-6, len(a))
    a.t = a.t + noise
    a.tau_s = a.tau_s + noise
    rows.append(_case("A: 8-day arc, 5 us noise, true orbit, orbit model", a, sim.truth_trajectory, sim, "orbit",
                      epoch))
    rows.append(_case("B: A, per-day offsets", a, sim.truth_trajectory, sim, "per-day", epoch))
    c = a.select(np.ones(len(a), dtype=bool))
    bias = np.array([S.TABLE_4_IX_US[d][s - 1] for d, s in zip(c.day, c.slit)]) * 1e-6
    c.t = a.t - bias
    rows.append(_case("C: A + Table 4-IX biases uncorrected", c, sim.truth_trajectory, sim, "orbit", epoch,
                      "-50..+480 km (Fig. 4-24)"))
    from spintrack.models.orbit.measurements import ATTITUDE_KEYS

    other = N.observations_from_simulation(sim, attitude="true", sigma_us=5.0)
    noise2 = np.random.default_rng(9).normal(0.0, 5e-6, len(other))
    other.t, other.tau_s = other.t + noise2, other.tau_s + noise2
    for name, sig in {"xi1_deg": 1.5e-3, "xi2_deg": 1.3e-3, "s0_deg": 1e-3}.items():
        off = {int(k): sig * rng.standard_normal() for k in np.unique(other.set_key)}
        other.attitude[:, ATTITUDE_KEYS.index(name)] += np.array([off[int(k)] for k in other.set_key])
    t0 = time.perf_counter()
    orbit = N.solve_orbit(other, sim.truth_state + PERTURB, epoch, force_model=sim.force_model, tables=sim.tables)
    from spintrack.filters.navigation.differential_correction import position_errors

    d_sc, _ = position_errors(orbit.trajectory, sim.truth_trajectory, a.tau_s[::50])
    rows.append(_case(f"D: A, spacecraft from an orbit solution of independent transits (its error up to "
                      f"{np.max(np.abs(d_sc), axis=0).round(1)} km in the windows, {time.perf_counter() - t0:.0f} s)",
                      a, orbit.trajectory, sim, "orbit", epoch))

    t0 = time.perf_counter()
    sim28 = S.simulate_moon_navigation(S.NavScenario(orbit_epoch_utc="1968-09-05T00:00:00Z",
                                                     windows=S.TABLE_4_VIII, set_interval_s=600.0,
                                                     sigma_us=0.0), 2025)
    t_sim = time.perf_counter() - t0
    e = N.observations_from_simulation(sim28, attitude="true", sigma_us=5.0)
    noise = np.random.default_rng(8).normal(0.0, 5e-6, len(e))
    e.t, e.tau_s = e.t + noise, e.tau_s + noise
    rows.append(_case(f"E: 28 days (all of Table 4-VIII, sim {t_sim:.0f} s), orbit model", e,
                      sim28.truth_trajectory, sim28, "orbit", time_from_utc(sim28.orbit_epoch_utc)))
    return rows


if __name__ == "__main__":
    for row in bench_moon_position():
        print(" | ".join(row))
