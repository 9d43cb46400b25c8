"""Consistency of the sequential EKF and UKF over seeded passes (issue 5), on the one engine
(:func:`spintrack.filters.scanner.scan_engine.track_tape`, a data set tracked when it ends): mean NIS and mean NEES
against their two-sided 95 % chi-square bounds, with spurious pulses at 50 per second and the
scenario's spin acceleration.

The textbook Monte-Carlo test (Bar-Shalom, Li & Kirubarajan, ch. 5.4): each pass draws its initial
state from the filter's initial distribution, ``x0 = truth + chol(P0) z`` with ``P0`` = 100 x the
covariance of a batch solve of the pass's first data set (the tracker's own start, and its
inflation), and the filter runs from the first pulse with ``(x0, P0)``. With the tracker's own start
instead (the batch estimate of set 1, re-filtered with a 100x prior), the first data set's pulses
are explained by an estimate that already fits them and the NIS runs ~0.4 % low; this is why the
benchmark draws the prior.

* NIS: pooled over every update of every pass. Each update was accepted inside its acceptance
  region ``NIS <= nis_limit`` (the 0.999 chi-square gate, narrowed by the clutter test), so the
  reference is the truncated chi-square: :func:`spintrack.filters.estimation.consistency.gated_mean_bounds95`. The
  plain chi-square(n) bounds are printed beside it.
* NEES: final state error against the truth over passes, bounds ``chi2.ppf([0.025, 0.975], m n)/m``.
* ``SPINTRACK_BENCH_PASSES`` passes (default 100, as the issue asks).
"""
from __future__ import annotations

import os
import time

import numpy as np

from tests.benchmarks.bench_sequential import FREE, _d, _labels_init, _sim


def consistency_mc(n_passes=100, noise_rate=50.0, inflate=100.0, seed0=1000, kinds=("ekf", "ukf")):
    from scipy.stats import chi2

    from spintrack.filters.estimation.consistency import gated_mean_bounds95, mean_bounds95
    from spintrack.filters.scanner.scan_engine import track_tape
    from spintrack.filters.scanner.state import FilterSettings, Layout, ProcessNoise

    rng = np.random.default_rng(5)
    runs = {k: {"nis": [], "lim": [], "nees": [], "noise": 0, "div": 0} for k in kinds}
    t0 = time.perf_counter()
    for seed in range(n_passes):
        sim, tape, cfg = _sim(2, seed0 + seed, noise_rate_hz=noise_rate)
        truth = sim.truth["parameters"]
        rows = np.flatnonzero(np.asarray(tape.set_id) == 1)
        (params, cov), info = _labels_init(cfg, sim)(tape.select(rows), rows)
        layout = Layout(FREE)
        P0 = cov * inflate
        x = np.array([truth[k] for k in layout.free]) + np.linalg.cholesky(P0) @ rng.standard_normal(layout.n)
        p0 = {**params, **{k: float(v) for k, v in zip(layout.free, x)}}
        p0.update({k: truth[k] for k in truth if k not in layout.free and k in p0})
        for kind in kinds:
            r = runs[kind]
            res = track_tape(tape, cfg, FREE, FilterSettings(kind=kind, process=ProcessNoise.none()),
                             initial=(p0, P0, info["sources"], info["counts"]), inflate=1.0)
            r["nis"] += [u.nis for u in res.updates]
            r["lim"] += [u.nis_limit for u in res.updates]
            r["noise"] += sum(1 for u in res.updates if sim.source[u.row] is None)
            r["div"] += sum(1 for e in res.events if e["event"] == "divergence")
            e = np.array([_d(k, res.parameters[k], truth[k]) for k in FREE])
            r["nees"].append(float(e @ np.linalg.solve(res.covariance, e)))
    out = {"elapsed_s": time.perf_counter() - t0}
    for kind, r in runs.items():
        nis = np.array(r["nis"])
        expected, bounds = gated_mean_bounds95(r["lim"])
        out[kind] = {"passes": n_passes, "updates": int(nis.size), "nis_mean": float(nis.mean()),
                     "nis_gated_expected": expected, "nis_gated_bounds95": bounds,
                     "nis_plain_bounds95": mean_bounds95(nis.size), "noise_fraction": r["noise"] / nis.size,
                     "divergences": r["div"], "nees_mean": float(np.mean(r["nees"])),
                     "nees_bounds95": [float(v) for v in chi2.ppf([0.025, 0.975], n_passes * len(FREE)) / n_passes]}
    return out


def bench_consistency():
    n = int(os.environ.get("SPINTRACK_BENCH_PASSES", "100"))
    c = consistency_mc(n)
    rows = []
    for kind in ("ekf", "ukf"):
        k = c[kind]
        lo, hi = k["nis_gated_bounds95"]
        nlo, nhi = k["nees_bounds95"]
        rows.append((f"{kind.upper()} consistency, {n} seeded 2-set passes, 50 noise pulses/s, sddot free: mean NIS",
                     f"{k['nis_mean']:.4f}",
                     f"gated expectation {k['nis_gated_expected']:.4f}; {k['updates']} updates, "
                     f"{100 * k['noise_fraction']:.2f} % noise pulses, {k['divergences']} divergences; "
                     f"plain chi2 bounds {k['nis_plain_bounds95'][0]:.4f}-{k['nis_plain_bounds95'][1]:.4f}",
                     f"gated 95 % {lo:.4f}-{hi:.4f} ({'met' if lo <= k['nis_mean'] <= hi else 'NOT met'})"))
        rows.append((f"{kind.upper()} same passes: mean final NEES ({len(FREE)} states)", f"{k['nees_mean']:.3f}",
                     f"initial state drawn from the filter's prior; {c['elapsed_s']:.0f} s for both filters",
                     f"95 % {nlo:.3f}-{nhi:.3f} ({'met' if nlo <= k['nees_mean'] <= nhi else 'NOT met'})"))
    return rows


if __name__ == "__main__":
    for row in bench_consistency():
        print(" | ".join(row))
