"""Benchmark of Moore's Appendix IV solution on Explorer XI data (issue 7b; seed 000).

(a) one day of simulated sun/earth data (precessing axis, 1 deg/day, rates
    free): axis error against 3x the Cramer-Rao bound and the telescope's
    20 deg field;
(b) the convergence basin: success rate vs the starting axis error (5..60 deg)
    on a 15 min tape;
(c) the Appendix III direct solution over seeded single rotations with the
    Sun and the Earth more than 20 deg apart: how often the truth is among
    the candidates that fit the transit separation, and the degenerate cases.
"""
from __future__ import annotations

import time

import numpy as np


def _direct_success(n=2000, seed=1):
    from spintrack.filters.explorer.moore_direct import RotationData, separation_about_deg, solve_rotation
    from spintrack.models.frames import angular_separation_deg

    rng = np.random.default_rng(seed)
    found, reasons = 0, {}
    for _ in range(n):
        while True:
            p, s, e = (v / np.linalg.norm(v) for v in rng.normal(size=(3, 3)))
            sep = angular_separation_deg(s, e)
            if 20.0 < sep < 160.0 and abs(p @ s) < 0.85 and abs(p @ e) < 0.5:
                break
        b = p @ e
        half = np.degrees(np.arccos(np.cos(np.radians(70.0)) / np.sqrt(1.0 - b * b)))
        t2 = separation_about_deg(p, s, e) / 60.0
        data = RotationData(t_sun=0.0, sun_cos=float(np.sqrt(1 - (p @ s) ** 2)), t_earth_in=t2 - half / 60.0,
                            t_earth_out=t2 + half / 60.0, spin_rate_deg_s=60.0, sun_unit=s, earth_unit=e,
                            earth_rho_deg=65.0)
        sol = solve_rotation(data)
        fit = np.abs(sol.separation_residual_deg) < 1e-6
        found += bool(np.any(angular_separation_deg(sol.candidates[fit], p) < 1e-6))
        for r in sol.reasons:
            key = r.split(":")[0].split(" within")[0][:60]
            reasons[key] = reasons.get(key, 0) + 1
    return found / n, reasons


def _basin(offsets=(5, 10, 20, 30, 40, 50, 60), trials=4, seed=3):
    from spintrack.filters.explorer import observations as seo
    from spintrack.filters.io.config import load_config
    from spintrack.models.attitude_explorer import ExplorerSpin
    from spintrack.models.frames import angular_separation_deg, xi_from_axis
    from spintrack.models.paths import data_dir
    from tests.test_sun_earth_batch import FREE, TRUTH, simulate_tape

    config = load_config(data_dir() / "sensors" / "explorer11.toml")
    tape, _ = simulate_tape(TRUTH, config, 900.0, seed=seed)
    data = seo.read_sun_earth_tape(tape, config)
    init = seo.initial_approximation(data, config)
    ref = seo.solve_tape(data, config, init.params, FREE, reject_k=None).solution
    axis = ExplorerSpin.spin_axis(ref.parameters)
    sig = float(np.sqrt(np.trace(ref.covariance_apriori[:2, :2])))
    rng = np.random.default_rng(seed)
    out = {}
    for off in offsets:
        ok = 0
        for _ in range(trials):
            v = rng.normal(size=3)
            v -= (v @ axis) * axis
            v /= np.linalg.norm(v)
            a = np.radians(off)
            x1, x2 = xi_from_axis(np.cos(a) * axis + np.sin(a) * v)
            start = dict(init.params, xi1_deg=float(x1), xi2_deg=float(x2),
                         s0_deg=init.params["s0_deg"] + rng.uniform(-30, 30))
            try:
                s = seo.solve_tape(data, config, start, FREE, reject_k=None).solution
                d = float(angular_separation_deg(ExplorerSpin.spin_axis(s.parameters), axis))
                ok += bool(s.converged and d < 0.5 * sig)
            except Exception:  # noqa: BLE001 - a failed start counts as a failure
                pass
        out[off] = ok / trials
    return out, float(angular_separation_deg(init.axis, axis))


def _one_day(seed=7):
    from spintrack.filters.estimation import batch_problem
    from spintrack.filters.explorer import observations as seo
    from spintrack.filters.io.config import load_config
    from spintrack.models.attitude_explorer import ExplorerSpin, explorer_params
    from spintrack.models.frames import angular_separation_deg
    from spintrack.models.paths import data_dir
    from tests.test_sun_earth_batch import simulate_tape

    config = load_config(data_dir() / "sensors" / "explorer11.toml")
    truth = explorer_params(ra_deg=100.0, dec_deg=30.0, precession_deg_day=1.0, precession_direction_deg=40.0,
                            s0_deg=10.0)
    free = ["xi1_deg", "xi2_deg", "xi1dot_deg_day", "xi2dot_deg_day", "s0_deg", "sdot_deg_s"]
    t0 = time.perf_counter()
    tape, _ = simulate_tape(truth, config, 86400.0, seed=seed)
    t_sim = time.perf_counter() - t0
    data = seo.read_sun_earth_tape(tape, config)
    t0 = time.perf_counter()
    res = seo.solve_tape(data, config, None, free, reject_k=None)
    t_solve = time.perf_counter() - t0
    sol = res.solution
    crb, cov, labels = batch_problem.cramer_rao(res.observations, {**seo.sensor_parameters(config), **truth}, free,
                                                model=ExplorerSpin)
    err = float(angular_separation_deg(ExplorerSpin.spin_axis(sol.parameters), ExplorerSpin.spin_axis(truth)))
    crb_axis = float(np.hypot(crb["xi1_deg"] * np.cos(np.radians(truth["xi2_deg"])), crb["xi2_deg"]))
    return err, crb_axis, len(res.observations), res.n_terminator, t_sim, t_solve, sol


def bench_sun_earth():
    rows = []
    t0 = time.perf_counter()
    rate, reasons = _direct_success()
    rows.append(("Appendix III direct solution, 2000 single rotations (Sun-Earth > 20 deg)",
                 f"truth among fitting candidates {100 * rate:.2f} %",
                 f"{time.perf_counter() - t0:.1f} s; reported degenerate: "
                 + "; ".join(f"{k} ({v})" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])),
                 ">= 99 %"))
    basin, init_err = _basin()
    rows.append(("Appendix IV convergence basin (15 min tape, 4 starts per offset)",
                 ", ".join(f"{k} deg: {100 * v:.0f} %" for k, v in basin.items()),
                 f"direct-solution start error {init_err:.3f} deg", "Moore: within ~30 deg"))
    err, crb_axis, n, n_term, t_sim, t_solve, sol = _one_day()
    rows.append(("Appendix IV one day (1 deg/day precession, rates free)",
                 f"axis error {err:.4f} deg vs 3 CRB {3 * crb_axis:.4f} deg",
                 f"{n} rows, {n_term} terminator edges, simulate {t_sim:.0f} s, solve {t_solve:.0f} s, "
                 f"variance factor {sol.variance_factor:.3f}; the telescope field is 20 deg",
                 "error < 3 CRB << 20 deg"))
    return rows


if __name__ == "__main__":
    for r in bench_sun_earth():
        print(" | ".join(r))
