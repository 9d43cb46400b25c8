"""The four-hour pass with the eclipse spin-up (issue 14, "Long pass"; ``make bench``, not CI).

A seeded pass of ``data/scenarios/ats3-longpass.toml`` (936 data sets, 4 h; Table 3-VI Day 269's spin-up: sddot
1.37e-4 deg/s^2 and its jerk 2.2e-9 deg/s^3) is simulated once and tracked by the EKF with the default process
noise (the spin acceleration a random walk, :class:`spintrack.filters.scanner.state.ProcessNoise`) and without it
(the engine before), identification and the first set's batch starting both, as ``spintrack track``. Reported:
divergence alarms, segments, updates, pulses per second of the whole tape (association included), the final
state against the truth (error / sigma) and against the batch over the same pulses with the cubic azimuth
(difference / combined sigma), at the time of the final state (tests/long_pass.py).

    python -m tests.benchmarks.bench_long_pass [N_SETS]
    python -m tests.benchmarks.bench_long_pass TAPE.csv TRUTH.json   # the same pass, simulated before:
    spintrack simulate ats3-longpass --seed 5 --out TAPE.csv --truth TRUTH.json
"""
from __future__ import annotations

import dataclasses
import sys
import time

SEED = 5


def _pass(n_sets=None, files=None):
    """``(n_sets, tape, truth parameters, seconds to simulate)``: simulated, or read from ``files`` (tape, truth)."""
    from tests import long_pass as lp

    t0 = time.perf_counter()
    if files is not None:
        import json

        from spintrack.filters.io.tape_reader import read_tape

        tape = read_tape(files[0])
        with open(files[1]) as fh:
            truth = dict(json.load(fh)["parameters"])
        return len(set(tape.set_id.tolist())), tape, truth, float("nan")
    sc, sim, tape = lp.simulate_pass("ats3-longpass", SEED, n_sets)
    return sc.n_sets, tape, dict(sim.truth["parameters"]), time.perf_counter() - t0


def run(n_sets=None, files=None) -> list:
    from spintrack.filters.scanner.state import ProcessNoise
    from tests import long_pass as lp

    sets, tape, truth, t_sim = _pass(n_sets, files)
    out = []
    for name, noise in (("default walk on sddot", ProcessNoise()),
                        ("no walk on sddot", dataclasses.replace(ProcessNoise(), accel_deg_s2_per_sqrt_h=0.0))):
        try:
            res, dt = lp.track(tape, noise)
        except RuntimeError as exc:          # every segment diverged and no acquisition after the last held
            why = str(exc)
            row = {"case": name, "sets": sets, "rows": len(tape), "failed": why[:300],
                   "alarms": why.count("divergence at"), "acquisitions_failed": why.count("acquisition failed")}
            out.append(row)
            print(row, flush=True)
            continue
        row = {"case": name, "sets": sets, "rows": len(tape), "sim_s": t_sim, "track_s": dt,
               "pulses_per_s": res.n_pulses / dt, **lp.summary(res),
               "events": [(e["event"], round(float(e["t"]), 1)) for e in res.events]}
        if row["alarms"] == 0:
            t1 = time.perf_counter()
            sol = lp.batch_same_pulses(res, tape, truth)
            row["batch_s"] = time.perf_counter() - t1
            row["compare"] = lp.compare(res, sol, truth)
        out.append(row)
        print(row, flush=True)
    return out


def bench_long_pass(n_sets=None, files=None) -> list:
    """Rows for run_all's table: (what, result, detail, target)."""
    rows = []
    for r in run(n_sets, files):
        what = (f"Long pass {r['sets']} sets ({r['rows']} rows, seed {SEED}), EKF, {r['case']}")
        if "failed" in r:
            rows.append((what, f"{r['alarms']} alarm(s), then no acquisition held", f"{r['acquisitions_failed']} "
                         f"acquisitions failed: no solution", "0 alarms, 1 segment, < 0.2 sigma of the batch"))
            continue
        result = f"{r['alarms']} alarm(s), {r['segments']} segment(s), {r['pulses_per_s'] / 1e3:.0f}k pulses/s"
        detail = f"{r['updates']} updates of {r['pulses']} pulses"
        if "compare" in r:
            c = {k: v for k, v in r["compare"].items() if k != "t_end"}
            detail += (f"; at t = {r['compare']['t_end']:.0f} s worst |filter - batch| "
                       f"{max(abs(v[0]) for v in c.values()):.3f} combined sigma, worst |error|/sigma "
                       f"{max(abs(v[1]) for v in c.values()):.2f}")
        rows.append((what, result, detail, "0 alarms, 1 segment, < 0.2 sigma of the batch"))
    return rows


if __name__ == "__main__":
    args = sys.argv[1:]
    for row in bench_long_pass(int(args[0]) if len(args) == 1 else None, args if len(args) == 2 else None):
        print(row)
