"""The sequential filters on hard cases against the Cramer-Rao bound (issue 14; ``make bench``, not CI).

For each case a seeded 2-set ``ats3-day269`` pass is simulated and tracked by the EKF and the UKF (labels from the
truth for the acquisition, as tests/test_blends.py), with the blend test on and off. The bound is
:func:`spintrack.filters.estimation.batch_problem.cramer_rao` at the truth over the clean star transits (blends
excluded: their times belong to no source). Reported per parameter: error / CRB and reported sigma / CRB; the worst
|error| / CRB and the mean NIS against its 95 % bounds.

Cases: ``nominal`` (the bundled pass), ``blend-pair`` (Adhara moved 0.09 deg from Fomalhaut: a blend of two
comparable stars on every scan), ``slits-off`` (true sigma and epsilon 0.25 deg from the configuration's).
Not here yet: the axis far from the pole (dec +35 deg), whose batch acquisition does not converge (issue 14).

    python -m tests.benchmarks.bench_hard_cases
"""
from __future__ import annotations

import contextlib
import dataclasses
import time

import numpy as np

FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]
SEED = 2691


@contextlib.contextmanager
def _blend_pair():
    from tests.test_blends import _close_pair_catalogue

    from spintrack.models import catalog

    original = catalog.load_bright_stars
    catalog.load_bright_stars = _close_pair_catalogue(original)
    try:
        yield
    finally:
        catalog.load_bright_stars = original


def run_case(name: str) -> list:
    from spintrack.filters.estimation import batch_problem, observations
    from spintrack.filters.estimation.consistency import mean_bounds95
    from spintrack.filters.io.config import load_config
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.filters.io.simulation import simulation_to_tape
    from spintrack.filters.scanner.scan_engine import track_tape
    from spintrack.filters.scanner.state import FilterSettings
    from spintrack.filters.scanner.tracker import batch_initializer
    from spintrack.models.paths import data_dir
    from spintrack.models.simulator import simulate

    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2)
    if name == "slits-off":
        att = dict(scenario.attitude)
        att["sigma_deg"] += 0.25
        att["epsilon_deg"] -= 0.25
        scenario = dataclasses.replace(scenario, attitude=att)
    cfg = load_config(data_dir() / "sensors" / "ats3-scns.toml")
    rows = []
    with (_blend_pair() if name == "blend-pair" else contextlib.nullcontext()):
        sim = simulate(scenario, SEED)
        tape = simulation_to_tape(scenario, sim)
        src, sl = list(sim.source), np.asarray(sim.slit)
        clean = [s if (s and s.startswith("HIP ") and not b) else None for s, b in zip(src, sim.blend)]
        obs = observations.observations_from_labels(tape, clean, sl, cfg)
        truth = {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}
        crb, _, _ = batch_problem.cramer_rao(obs, truth, FREE, sigma_us=cfg.sensor.transit_sigma_us)
        init = batch_initializer(cfg, FREE, labels=lambda r: ([src[i] for i in r], sl[r]))
        for kind in ("ekf", "ukf"):
            for blend_test in (True, False):
                t0 = time.perf_counter()
                res = track_tape(tape, cfg, FREE, FilterSettings(kind=kind, blend_test=blend_test), initializer=init)
                err = {k: res.parameters[k] - truth[k] for k in FREE}
                err["s0_deg"] = (err["s0_deg"] + 180.0) % 360.0 - 180.0
                nis = np.array([u.nis for u in res.updates])
                lo, hi = mean_bounds95(nis.size)
                rows.append({"case": name, "filter": kind, "blend_test": blend_test,
                             "blends": int(sum(1 for b in sim.blend if b)), "updates": int(nis.size),
                             "err_crb": {k: err[k] / crb[k] for k in FREE},
                             "sigma_crb": {k: res.sigma()[k] / crb[k] for k in FREE},
                             "nis": (float(nis.mean()), lo, hi), "seconds": time.perf_counter() - t0})
    return rows


def bench_hard_cases() -> list:
    """Rows for run_all's table: (what, result, detail, target)."""
    rows = []
    for case in ("nominal", "blend-pair", "slits-off"):
        for r in run_case(case):
            worst = max(abs(v) for v in r["err_crb"].values())
            sig = r["sigma_crb"]
            m, lo, hi = r["nis"]
            rows.append((f"Hard case {r['case']}, {r['filter'].upper()}, blend test {'on' if r['blend_test'] else 'off'} "
                         f"({r['blends']} truth blends, {r['updates']} updates, seed {SEED})",
                         f"worst |error|/CRB {worst:.2f}, sigma/CRB {min(sig.values()):.2f}-{max(sig.values()):.2f}",
                         f"mean NIS {m:.3f} (95 % {lo:.3f}-{hi:.3f})", "|error|/CRB < 3, sigma/CRB 1-1.2"))
            print(rows[-1], flush=True)
    return rows


if __name__ == "__main__":
    bench_hard_cases()
