"""Benchmark of the sun/earth EKF and UKF over one day (~15 orbits) of Explorer XI data (issue 7).

Data as in tests/test_sun_earth_filter.py: the truth follows the filter's
process model (default :class:`SunEarthProcessNoise`) about a mean precession
of 1 deg/day (Moore's expectation) and 10 deg/day (Explorer IV); solar
transits (2 ms), amplitudes (0.03 in cosine) and lit horizon edges (5 ms) on
the nominal orbit, every second rotation (7,200 rotations, ~30,000 rows).
The initial error is drawn from the initial covariance (axis 0.3 deg, rate
2 deg/day at 1 deg/day, 10 deg/day at 10 deg/day). For each case and each
filter: the axis error on the sky (arcsec) at the end of each orbit
(largest over the day, last) against the reported 1-sigma, the NEES mean over
the run against the two-sided 95 % bounds of a mean of chi2(6) (indicative:
consecutive NEES values are correlated), the final NEES, the NIS mean against
its bounds, the EKF-UKF difference of the final state in sigmas, and the time
per update (kernels compiled by a warm-up run first).
"""
from __future__ import annotations

import math
import time

import numpy as np

DURATION_ORBITS = 15.0          # one day: 15 x 97.3 min = 24.3 h
EVERY = 2


def _axis_track(res, truth, t_marks):
    """Sky error (arcsec) and 1-sigma (arcsec, the larger axis) of the posterior at the updates nearest t_marks."""
    h = res.history
    t = np.asarray(h["t"])
    out = []
    for tm in t_marks:
        k = int(np.clip(np.searchsorted(t, tm), 1, t.size - 1))
        x, P = np.asarray(h["x_post"][k]), np.asarray(h["P_post"][k])
        e = x[:2] - truth(t[k])[:2]
        c = math.cos(math.radians(x[1]))
        J = np.diag([c, 1.0])
        sig = math.sqrt(float(np.linalg.eigvalsh(J @ P[:2, :2] @ J).max())) * 3600.0
        out.append((math.hypot(e[0] * c, e[1]) * 3600.0, sig))
    return np.array(out)


def _case(precession_deg_day, seed=7):
    from spintrack.filters.estimation.consistency import mean_bounds95
    from spintrack.filters.explorer.sun_earth_filter import SunEarthSettings, consistency, state_errors, track_rows
    from spintrack.filters.explorer.sun_earth_model import DEFAULT_FREE
    from tests import test_sun_earth_filter as T

    settings = SunEarthSettings()
    duration = DURATION_ORBITS * T.ORBIT.period_s
    rng = np.random.default_rng(seed)
    truth = T.make_truth(rng, duration, precession_deg_day, settings.process)
    t0 = time.perf_counter()
    events = T.simulate_events(truth, duration, T.SUN, T.ORBIT, every=EVERY)
    t_sim = time.perf_counter() - t0
    rows = T.noisy_rows(rng, events, T.SUN, T.ORBIT, settings)
    sig0 = T.P0_SIGMA.copy()
    sig0[2:4] = max(2.0, precession_deg_day)
    P0 = np.diag(sig0 ** 2)
    start = T.initial(rng, truth, P0)
    marks = T.ORBIT.period_s * np.arange(1, int(DURATION_ORBITS) + 1)
    out, results = [], {}
    for kind in ("ekf", "ukf"):
        s = SunEarthSettings(kind=kind)
        res = track_rows(rows, DEFAULT_FREE, start, P0, s, t0=0.0)
        results[kind] = res
        errs, covs = state_errors(res, truth)
        cons = consistency(res, errs, covs)
        e = res.final_x - truth(res.final_t)
        e[4] = (e[4] + 180.0) % 360.0 - 180.0
        nees_final = float(e @ np.linalg.solve(res.final_P, e))
        track = _axis_track(res, truth, marks)
        lo, hi = mean_bounds95(len(errs), 6)
        out.append((f"sun/earth {kind.upper()}, {precession_deg_day:g} deg/day, 1 day ({len(rows)} rows)",
                    f"axis error at orbit ends: max {track[:, 0].max():.0f}, last {track[-1, 0]:.0f} arcsec "
                    f"(1-sigma last {track[-1, 1]:.0f}); rate error {e[2]:+.2f}, {e[3]:+.2f} deg/day "
                    f"(sigma {math.sqrt(res.final_P[2, 2]):.2f}, {math.sqrt(res.final_P[3, 3]):.2f})",
                    f"NEES mean {cons['nees_mean']:.2f} (95 % of a mean of chi2(6) [{lo:.2f}, {hi:.2f}], indicative), "
                    f"final {nees_final:.2f}; NIS mean {cons['nis_mean']:.3f} [{cons['nis_bounds95'][0]:.3f}, "
                    f"{cons['nis_bounds95'][1]:.3f}]; {res.n_rejected} gated; "
                    f"{res.seconds_per_update * 1e6:.0f} us/update; simulation {t_sim:.1f} s",
                    "axis within 3 sigma, NEES near 6, NIS in bounds"))
    ekf, ukf = results["ekf"], results["ukf"]
    d = (ukf.final_x - ekf.final_x)
    d[4] = (d[4] + 180.0) % 360.0 - 180.0
    d /= np.sqrt(np.diag(ekf.final_P))
    out.append((f"sun/earth EKF vs UKF, {precession_deg_day:g} deg/day", f"max |final difference| {np.abs(d).max():.3f} sigma",
                "per state term: " + ", ".join(f"{v:+.3f}" for v in d), "< 0.2 sigma"))
    return out


def multi_seed_nees(precession_deg_day, n_seeds=20, kind="ekf"):
    """Final NEES over ``n_seeds`` independent seeded records (3 orbits each, truth drawn from the
    filter's process model, initial state from its prior): the mean against the two-sided 95 %
    bounds of a mean of chi2(6) (scipy.stats.chi2), the issue's NEES test."""
    from spintrack.filters.estimation.consistency import mean_bounds95
    from tests import test_sun_earth_filter as T

    final = []
    for seed in range(n_seeds):
        rows, truth, res = T.run(100 + seed, kind=kind, precession_deg_day=precession_deg_day)
        e = res.final_x - truth(res.final_t)
        e[4] = (e[4] + 180.0) % 360.0 - 180.0
        final.append(float(e @ np.linalg.solve(res.final_P, e)))
    lo, hi = mean_bounds95(n_seeds, 6)
    return float(np.mean(final)), (lo, hi)


def bench_sun_earth_filter():
    from spintrack.filters.explorer.sun_earth_filter import SunEarthSettings, track_rows
    from spintrack.filters.explorer.sun_earth_model import DEFAULT_FREE
    from tests import test_sun_earth_filter as T

    # warm-up: compile the EKF and UKF kernels on a short run
    rows, truth, _ = T.run(0, duration_s=600.0)
    P0 = np.diag(T.P0_SIGMA ** 2)
    track_rows(rows, DEFAULT_FREE, dict(zip(DEFAULT_FREE, truth(0.0))), P0, SunEarthSettings(kind="ukf"), t0=0.0)
    out = []
    for rate in (1.0, 10.0):
        out.extend(_case(rate))
    for rate in (1.0, 10.0):
        for kind in ("ekf", "ukf"):
            m, (lo, hi) = multi_seed_nees(rate, kind=kind)
            out.append((f"sun/earth {kind.upper()}, {rate:g} deg/day: final NEES over 20 seeded records (3 orbits)",
                        f"mean {m:.2f}", "truth drawn from the process model, start from the prior",
                        f"95 % {lo:.2f}-{hi:.2f} ({'met' if lo <= m <= hi else 'NOT met'})"))
    return out


if __name__ == "__main__":
    for row in bench_sun_earth_filter():
        print(" | ".join(row))
