"""Speed of the sun/earth batch (Moore Appendix IV, :func:`spintrack.filters.explorer.observations.solve_tape`; issue 15).

Seeded Explorer XI tapes from tests/test_sun_earth_batch.py's ``simulate_tape``
(axis RA 100, Dec 30, no precession; the sigmas of data/sensors/explorer11.toml)
of about 800 and 2,000 rows. Each is solved from the default start (the
Appendix III direct solution, its rival axes, the horizon/terminator passes, the
final solve with every row) twice: the first call includes jax's compilation
of the kernels for the tape's row buckets, the second is the warm time (best of
``REPEATS``). Reported: wall and CPU seconds, the Gauss-Newton iterations of
every fit the solve ran (the sum of :class:`BatchSolution.iterations` over its
``batch.solve`` calls) and of the final fit, the number of jax compilations
(``jax_log_compiles``) in the warm calls (0: nothing recompiles per
iteration), and the axis error over its reported 1-sigma.
"""
from __future__ import annotations

import logging
import os
import time

import numpy as np

DURATIONS_S = (2700.0, 6300.0)      # ~800 and ~2,000 tape rows
REPEATS = int(os.environ.get("SPINTRACK_BENCH_REPEATS", "3"))
SEED = 5


class _CompileCounter(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.n = 0

    def emit(self, record):
        msg = record.getMessage()
        if "Compiling" in msg or "compiling" in msg:
            self.n += 1


def _solve_counted(data, config, free):
    """(result, total GN iterations over every batch.solve, wall s, cpu s)."""
    from spintrack.filters.estimation import batch
    from spintrack.filters.explorer import observations as seo

    its = []
    orig = batch.solve

    def counted(*a, **k):
        sol = orig(*a, **k)
        its.append(int(sol.iterations))
        return sol

    batch.solve = counted
    try:
        w, c = time.perf_counter(), time.process_time()
        res = seo.solve_tape(data, config, None, free, reject_k=None)
        return res, sum(its), time.perf_counter() - w, time.process_time() - c
    finally:
        batch.solve = orig


def case(duration_s: float, seed: int = SEED):
    from spintrack.filters.explorer import observations as seo
    from spintrack.filters.io.config import load_config
    from spintrack.models.attitude_explorer import ExplorerSpin
    from spintrack.models.frames import angular_separation_deg
    from spintrack.models.jaxconfig import jax
    from spintrack.models.paths import data_dir
    from tests.test_sun_earth_batch import FREE, TRUTH, simulate_tape

    config = load_config(data_dir() / "sensors" / "explorer11.toml")
    tape, _ = simulate_tape(TRUTH, config, duration_s, seed=seed)
    data = seo.read_sun_earth_tape(tape, config)
    counter = _CompileCounter()
    jax.config.update("jax_log_compiles", True)
    loggers = [logging.getLogger(n) for n in ("jax._src.interpreters.pxla", "jax._src.dispatch", "jax")]
    for lg in loggers:
        lg.addHandler(counter)
        lg.setLevel(logging.DEBUG)
        lg.propagate = False
    try:
        res, its, first_wall, first_cpu = _solve_counted(data, config, FREE)
        compiles_first = counter.n
        counter.n = 0
        warm = [_solve_counted(data, config, FREE) for _ in range(REPEATS)]
        compiles_warm = counter.n
    finally:
        jax.config.update("jax_log_compiles", False)
        for lg in loggers:
            lg.removeHandler(counter)
            lg.propagate = True
    best = min(warm, key=lambda w: w[2])
    sol = best[0].solution
    i = [sol.labels.index("xi1_deg"), sol.labels.index("xi2_deg")]
    c = np.cos(np.radians(TRUTH["xi2_deg"]))
    sd = np.sqrt(np.diag(sol.covariance_apriori)[i])
    sig = float(np.hypot(sd[0] * c, sd[1]))
    err = float(angular_separation_deg(ExplorerSpin.spin_axis(sol.parameters), ExplorerSpin.spin_axis(TRUTH)))
    return dict(rows=len(tape), obs=len(best[0].observations), first_wall=first_wall, first_cpu=first_cpu,
                compiles_first=compiles_first, wall=best[2], cpu=best[3], median_wall=float(np.median([w[2] for w in warm])),
                iterations=best[1], final_iterations=int(sol.iterations), compiles_warm=compiles_warm,
                err_sigma=err / sig, converged=bool(sol.converged))


def bench_sun_earth_batch():
    rows = []
    for d in DURATIONS_S:
        r = case(d)
        rows.append((f"sun/earth batch from the default start, {r['rows']} tape rows ({r['obs']} observations)",
                     f"warm {r['wall']:.2f} s wall (median {r['median_wall']:.2f}), {r['cpu']:.2f} s CPU; "
                     f"{r['iterations']} GN iterations in all, {r['final_iterations']} in the final fit",
                     f"first call (jax compiles, {r['compiles_first']} compilations) {r['first_wall']:.1f} s wall, "
                     f"{r['first_cpu']:.1f} s CPU; {r['compiles_warm']} compilations in {REPEATS} warm calls; "
                     f"axis error {r['err_sigma']:.2f} sigma, converged {r['converged']}",
                     "< 1 s at 2,000 rows, < 15 iterations"))
    return rows


if __name__ == "__main__":
    for row in bench_sun_earth_batch():
        print(" | ".join(row))
