"""Latency of ``spintrack track - --stream`` from a pulse to its update line, rows written at the pulses' pace.

A 2-set ``ats3-day269`` tape is written into the command's standard input as a live pass would deliver it:
set 1 at once (it is acquired: identification and a batch solve at its end), then set 2 row by row at the tape's
own clock (the rows' time differences, scaled by ``pace``). For every update line the delay is the wall time from
writing its pulse's row to reading the line: provisional lines (the set so far, shown whenever the input pauses)
and final lines (when the set ends). Reference: the writer's clock. Not a test (``make bench``).
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

FREE = "xi1_deg,xi2_deg,s0_deg,sdot_deg_s,sddot_deg_s2,sigma_deg,epsilon_deg"


def latency(seed: int = 2691, pace: float = 1.0, max_rows: int | None = None) -> dict:
    """Delays (s) of the provisional and final lines of set 2, written at ``pace`` x real time."""
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.filters.io.simulation import simulation_to_tape
    from spintrack.filters.io.tape import format_tape
    from spintrack.models.paths import data_dir
    from spintrack.models.simulator import simulate

    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2)
    tape = simulation_to_tape(scenario, simulate(scenario, seed))
    lines = format_tape(tape).splitlines(keepends=True)
    header = len(lines) - len(tape)
    first2 = int(np.flatnonzero(tape.set_id == 2)[0])
    last = len(tape) if max_rows is None else min(len(tape), first2 + max_rows)
    out = tempfile.mkdtemp()
    p = subprocess.Popen([sys.executable, "-m", "spintrack.filters.cli", "track", "-", "--stream", "--config",
                          str(data_dir() / "sensors" / "ats3-scns.toml"), "--free", FREE,
                          "--out", os.path.join(out, "s.json")],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1)
    seen = []

    def read():
        for line in p.stdout:
            seen.append((time.perf_counter(), json.loads(line)))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    p.stdin.write("".join(lines[:header + first2 + 1]))
    p.stdin.flush()
    while not seen:
        time.sleep(0.02)
    written = {}
    start_wall, start_t = time.perf_counter(), float(tape.t[first2])
    for i in range(first2 + 1, last):
        due = start_wall + (float(tape.t[i]) - start_t) / pace
        now = time.perf_counter()
        if due > now:
            time.sleep(due - now)
        p.stdin.write(lines[header + i])
        p.stdin.flush()
        written[i] = time.perf_counter()
    set_end = time.perf_counter()
    p.stdin.write("".join(lines[header + last:]))
    p.stdin.close()
    p.wait()
    reader.join(timeout=10)
    prov = np.array([w - written[x["row"]] for w, x in seen if x["provisional"] and x["row"] in written])
    fin = np.array([w - written[x["row"]] for w, x in seen if not x["provisional"] and x["row"] in written])
    fin_after_end = np.array([w - set_end for w, x in seen if not x["provisional"] and x["row"] in written])

    def stats(a):
        return {"n": int(a.size), "median_s": float(np.median(a)) if a.size else None,
                "p95_s": float(np.percentile(a, 95)) if a.size else None, "max_s": float(a.max()) if a.size else None}

    return {"rows_live": len(written), "pace": pace, "provisional": stats(prov), "final": stats(fin),
            "final_after_set_end": stats(fin_after_end), "set_span_s": float(tape.t[last - 1] - tape.t[first2])}


def bench_stream_latency():
    r = latency()
    p, f, e = r["provisional"], r["final"], r["final_after_set_end"]
    print(f"stream latency, set 2 at real time ({r['rows_live']} rows over {r['set_span_s']:.1f} s): provisional "
          f"median {p['median_s'] * 1e3:.1f} ms, p95 {p['p95_s'] * 1e3:.1f} ms, max {p['max_s'] * 1e3:.1f} ms "
          f"({p['n']} lines); final median {f['median_s']:.2f} s after the pulse, "
          f"{e['median_s'] * 1e3:.0f} ms after the set's last row")
    return [("Streaming latency, pulse to provisional line (`track - --stream`, real-time pace)",
             f"median {p['median_s'] * 1e3:.1f} ms, p95 {p['p95_s'] * 1e3:.1f} ms, max {p['max_s'] * 1e3:.1f} ms "
             f"({p['n']} lines)", "bench_stream_latency.py; final lines when the set ends: median "
             f"{f['median_s']:.1f} s after the pulse, {e['median_s'] * 1e3:.0f} ms after the set's last row", "< 50 ms")]


if __name__ == "__main__":
    bench_stream_latency()
