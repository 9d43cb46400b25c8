"""The old code's side of :mod:`tests.benchmarks.bench_engine` (run in a subprocess, not imported).

Runs with ``PYTHONPATH`` at a checkout of commit f3e0507 (before the one engine), whose modules import as
``filters.*`` and ``models.*``. Reads the tape and the ``initial=`` tuple the new side wrote (``argv[1]``, a pickle),
times the old engines on them and writes the numbers as JSON to ``argv[2]``:

* ``filters.scan_filter.track_tape_scan`` whole tape, EKF and UKF (best of ``repeats`` and the median);
* ``filters.sequential.Tracker.push`` row by row (the only engine the old ``track -`` had), EKF and UKF;
* the latency of the streaming path: rows pushed as fast as possible, and (``realtime``) a 2-set tape pushed at
  its tape clock; the wall time from a pulse's push to its ``on_update``.
"""
from __future__ import annotations

import json
import pickle
import sys
import time

import numpy as np


def _tape(d):
    from filters.tape import Tape

    return Tape(epoch=d["epoch"], metadata={"format": "spintrack-tape/1", "epoch": d["epoch"]},
                set_id=np.asarray(d["set_id"]), t=np.asarray(d["t"]), kind=np.asarray(d["kind"]),
                width=np.asarray(d["width"]), amplitude=np.full(len(d["t"]), np.nan))


def _stream(tape, cfg, free, settings, initial, on_update=None, pace=None):
    """Rows pushed one at a time through the old Tracker; ``pace``: push each row at its tape time (real time).
    Returns (seconds, arrival wall time of each row, tracker)."""
    from filters import sequential as sq

    tr = sq.Tracker(tape.epoch, cfg, free, settings, initial=initial, on_update=on_update)
    rows = list(zip(tape.set_id.tolist(), tape.t.tolist(), tape.kind.tolist(), tape.width.tolist()))
    arrive = np.zeros(len(rows))
    pc = time.perf_counter
    t0 = pc()
    tt0 = rows[0][1] if rows else 0.0
    for i, (sid, t, k, w) in enumerate(rows):
        if pace:
            due = t0 + (t - tt0)
            while (now := pc()) < due:
                time.sleep(min(due - now, 0.05))
        arrive[i] = pc()
        tr.push(sid, t, k, w, i)
    tr.finish()
    return pc() - t0, arrive, tr


def _latency(tape, cfg, free, settings, initial, pace):
    deliver = {}
    pc = time.perf_counter

    def on_update(u, f):
        deliver[u.row] = pc()

    wall, arrive, tr = _stream(tape, cfg, free, settings, initial, on_update, pace)
    rows = np.array(sorted(deliver), dtype=np.int64)
    lat = np.array([deliver[r] for r in rows.tolist()]) - arrive[rows] if rows.size else np.zeros(0)
    return {"wall_s": wall, "updates": int(rows.size), "lat_s": lat.tolist()}


def main():
    from filters import scan_filter as sf
    from filters import sequential as sq
    from filters.config import load_config

    with open(sys.argv[1], "rb") as fh:
        job = pickle.load(fh)
    cfg = load_config(job["config_path"])
    free = job["free"]
    repeats = job["repeats"]
    tape = _tape(job["tape"])
    initial = job["initial"]
    n_p = int(np.sum(tape.kind == "pulse"))
    out = {"pulses": n_p, "rows": len(tape.t)}
    # the old simulator, same scenario and seed: is it the same tape?
    try:
        import dataclasses

        from filters.cli import simulation_to_tape
        from filters.scenarios import load_scenario
        from models.simulator import simulate

        sc = dataclasses.replace(load_scenario("ats3-day269"), n_sets=job["n_sets"])
        old = simulation_to_tape(sc, simulate(sc, job["seed"]))
        out["same_tape"] = bool(np.array_equal(old.t, tape.t) and np.array_equal(old.kind, tape.kind)
                                and np.array_equal(old.set_id, tape.set_id))
    except Exception as exc:  # noqa: BLE001 - reported, not fatal
        out["same_tape"] = f"not checked: {exc}"
    for kind in ("ekf", "ukf"):
        settings = sq.FilterSettings(kind=kind)
        assert sf.scan_supported(settings)
        sf.track_tape_scan(tape, cfg, free, settings, initial=initial)          # warm-up (jit)
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = sf.track_tape_scan(tape, cfg, free, settings, initial=initial)
            walls.append(time.perf_counter() - t0)
        out[f"{kind}_file_best"] = n_p / min(walls)
        out[f"{kind}_file_median"] = n_p / float(np.median(walls))
        out[f"{kind}_file_updates"] = len(res.updates)
        out[f"{kind}_file_params"] = {k: float(v) for k, v in res.parameters.items()}
        _stream(tape, cfg, free, settings, initial)                               # warm-up
        walls = [_stream(tape, cfg, free, settings, initial)[0] for _ in range(job["stream_repeats"])]
        out[f"{kind}_stream_best"] = n_p / min(walls)
        out[f"{kind}_stream_median"] = n_p / float(np.median(walls))
    settings = sq.FilterSettings(kind="ekf")
    out["latency_fast"] = _latency(tape, cfg, free, settings, initial, pace=False)
    if job.get("realtime_tape") is not None:
        rt = _tape(job["realtime_tape"])
        _stream(rt, cfg, free, settings, job["realtime_initial"])                 # warm-up
        out["latency_realtime"] = _latency(rt, cfg, free, settings, job["realtime_initial"], pace=True)
    with open(sys.argv[2], "w") as fh:
        json.dump(out, fh)


if __name__ == "__main__":
    main()
