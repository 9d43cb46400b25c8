"""Benchmark of the batch least-squares solver (issue 4).

* Efficiency: over seeded ``ats3-day269`` data sets, the spread of
  (estimate - truth) / CRB (Cramer-Rao bound at the truth, all identified
  transits, 30 us) and of (estimate - truth) / reported sigma; both should
  be 1 within 10 %. SCAT's four unknowns on one data set (25 scans), and
  nine unknowns on two data sets (~1,800 transits, Table D-I conditions).
  ``SPINTRACK_BENCH_SETS`` seeds per case (default 100; the issue states
  200): the spread of a standard deviation from n seeds is itself
  uncertain by 1/sqrt(2 n) (7 % at 100). With SCAT's rejection at 2 x RMS
  (4.6 % of genuine Gaussian transits dropped, chosen on the residuals of
  the fit itself) the errors grow by 5-20 % over the bound; without
  rejection they sit on it. Both are run.
* Time: 1,000 transits, nine unknowns, after warm-up; a season of 200
  data sets solved per set (SCAT's four unknowns).
* Peer: scipy.optimize.least_squares (method "lm", same jax residual and
  Jacobian) on the same 1,000-transit problem: agreement and speed ratio.
* The report: sigmas for Day 269 with Table 3-VIII's eight unknowns beside
  Table 3-VIII (good geometry, Day 269) and Table 3-V.
"""
from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

SCAT4 = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]
NINE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3", "gamma_deg", "sigma_deg",
        "epsilon_deg"]
TABLE_3_VIII = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3", "gamma_deg",
                "epsilon_deg"]


def _setup(n_sets, seed, **changes):
    from spintrack.filters.estimation import observations
    from spintrack.filters.io.simulation import simulation_to_tape
    from spintrack.filters.io.config import load_config
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.models.paths import data_dir
    from spintrack.models.simulator import simulate

    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=n_sets, **changes)
    sim = simulate(scenario, seed)
    tape = simulation_to_tape(scenario, sim)
    obs = observations.observations_from_labels(tape, sim.source, sim.slit, load_config(data_dir() / "sensors" / "ats3-scns.toml"))
    truth = {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}
    return sim, obs, truth


def _diff(k, a, b):
    d = a - b
    return (d + 180.0) % 360.0 - 180.0 if k == "s0_deg" else d


def efficiency(free, n_sets, seeds, reject_k=2.0):
    from spintrack.filters.estimation import batch, batch_problem

    z_crb = {k: [] for k in free}
    z_rep = {k: [] for k in free}
    n_obs = []
    for seed in seeds:
        _, obs, truth = _setup(n_sets, seed)
        start = dict(truth, xi1_deg=truth["xi1_deg"] + 0.05, xi2_deg=truth["xi2_deg"] - 0.05,
                     s0_deg=truth["s0_deg"] + 0.05)
        sol = batch.solve(obs, start, free, reject_k=reject_k)
        crb, _, labels = batch_problem.cramer_rao(obs, truth, free)
        n_obs.append(len(obs))
        for k in free:
            d = _diff(k, sol.parameters[k], truth[k])
            z_crb[k].append(d / crb[k])
            z_rep[k].append(d / sol.sigma[k])
    return ({k: float(np.sqrt(np.mean(np.square(v)))) for k, v in z_crb.items()},
            {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in z_rep.items()}, float(np.mean(n_obs)))


def bench_batch():
    from scipy.optimize import least_squares

    from spintrack.filters.estimation import batch, batch_problem

    n_seeds = int(os.environ.get("SPINTRACK_BENCH_SETS", "100"))
    rows = []
    # ---------------------------------------------------------------- efficiency
    for free, n_sets, k, name in ((SCAT4, 1, 2.0, "SCAT 4 unknowns, 1 set, 2-sigma rejection"),
                                  (NINE, 2, 2.0, "9 unknowns, 2 sets, 2-sigma rejection"),
                                  (NINE, 2, None, "9 unknowns, 2 sets, no rejection")):
        t0 = time.perf_counter()
        crb, rep, n_obs = efficiency(free, n_sets, range(5000, 5000 + n_seeds), reject_k=k)
        worst_crb = max(abs(v - 1) for v in crb.values())
        worst_rep = max(abs(v - 1) for v in rep.values())
        detail = "; ".join(f"{k.split('_')[0]} {crb[k]:.3f}/{rep[k]:.3f}" for k in free)
        rows.append((f"Efficiency, {name} ({n_seeds} seeds, ~{n_obs:.0f} transits): RMS of error/CRB and error/reported sigma",
                     f"worst |ratio-1| {worst_crb:.3f} (CRB), {worst_rep:.3f} (reported)", detail,
                     f"< 0.10 (+-{1 / np.sqrt(2 * n_seeds):.2f} statistical)"))
        print(rows[-1], f"{time.perf_counter() - t0:.0f} s", flush=True)
    # ---------------------------------------------------------------- 1,000 transits, nine unknowns
    _, obs2, truth = _setup(2, 77)
    sub = obs2.select(np.arange(1000))
    start = dict(truth, xi1_deg=truth["xi1_deg"] + 0.05, s0_deg=truth["s0_deg"] + 0.05, sigma_deg=84.3)
    batch.solve(sub, start, NINE)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        sol = batch.solve(sub, start, NINE)
        times.append(time.perf_counter() - t0)
    rows.append(("Solve 1,000 transits, nine unknowns (with 2-sigma rejection pass)",
                 f"{min(times) * 1e3:.0f} ms (median {np.median(times) * 1e3:.0f})",
                 f"{sol.iterations} iterations, RMS {sol.rms_residual_us:.1f} us", "< 0.2 s"))
    # ---------------------------------------------------------------- peer
    fun, jac, x0, labels = batch_problem.residual_function(sub, start, NINE)
    least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    t0 = time.perf_counter()
    peer = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    t_peer = time.perf_counter() - t0
    batch.solve(sub, start, NINE, reject_k=None)
    t0 = time.perf_counter()
    ours = batch.solve(sub, start, NINE, reject_k=None)
    t_ours = time.perf_counter() - t0
    sig = np.array([ours.sigma[k] for k in labels])
    x_ours = np.array([peer.x[i] + _diff(k, ours.parameters[k], peer.x[i]) for i, k in enumerate(labels)])
    rel = max(abs(x_ours[i] - peer.x[i]) / max(abs(peer.x[i]), sig[i]) for i in range(len(labels)))
    # distance of each answer from the stationary point: the Gauss-Newton step there, in sigmas
    gn = {name: float(np.max(np.abs(np.linalg.lstsq(jac(x), -fun(x), rcond=None)[0]) / sig))
          for name, x in (("scipy", peer.x), ("ours", x_ours))}
    rows.append(("  peer: scipy least_squares (lm, same jax residual/Jacobian), no rejection",
                 f"{t_peer * 1e3:.0f} ms vs ours {t_ours * 1e3:.0f} ms", f"ratio peer/ours {t_peer / t_ours:.1f}; "
                 f"max difference {rel:.1e} of the value (or of sigma if larger), "
                 f"{float(np.max(np.abs(x_ours - peer.x) / sig)):.1e} sigma; GN step left at scipy's answer "
                 f"{gn['scipy']:.1e} sigma, at ours {gn['ours']:.1e} sigma", "same answer to 1e-9"))
    # ---------------------------------------------------------------- a season, per set
    t0 = time.perf_counter()
    _, season, truth = _setup(200, 2024, noise_rate_hz=28.5)
    t_setup = time.perf_counter() - t0
    batch.solve_per_set(season.select(season.set_id <= 2), truth, SCAT4)
    t0 = time.perf_counter()
    per = batch.solve_per_set(season, truth, SCAT4)
    t_season = time.perf_counter() - t0
    rows.append(("Season: 200 data sets solved per set (SCAT 4 unknowns)", f"{t_season:.1f} s",
                 f"{len(season)} transits; simulation + directions {t_setup:.0f} s (not counted); "
                 f"{sum(s.converged for s in per.values())}/200 converged", "< 30 s"))
    # ---------------------------------------------------------------- the report's sigmas
    _, obs8, truth = _setup(8, 269)
    sol8 = batch.solve(obs8, truth, TABLE_3_VIII)
    one = batch.solve(obs8.select(obs8.set_id == 1), truth, TABLE_3_VIII)
    printed = {"xi1_deg": 5.5, "xi2_deg": 4.8, "s0_deg": 16, "sdot_deg_s": 0.29, "sddot_deg_s2": 0.008,
               "sdddot_deg_s3": 0.0001, "gamma_deg": 35.7, "epsilon_deg": 12.0}
    detail = "; ".join(f"{k.split('_')[0]} {printed[k]:g} / {one.sigma[k] * 3600:.3g} / {sol8.sigma[k] * 3600:.3g}"
                       for k in TABLE_3_VIII)
    rows.append(("Report Table 3-VIII (Day 269, 8 unknowns) vs ours: printed / 1 set / 8 sets, arcsec (per s^n)",
                 f"1 set: {one.n_used} transits, RMS {one.rms_residual_us:.1f} us; 8 sets: {sol8.n_used}, "
                 f"{sol8.rms_residual_us:.1f} us", detail, "a few arcsec on the axis"))
    return rows


if __name__ == "__main__":
    for row in bench_batch():
        print(" | ".join(row))
