"""The one tracking engine (issue 13): speed and latency, before and after, in one run.

Before: commit f3e0507 (two engines), checked out once at ``/tmp/spintrack-before`` (``git worktree add --detach``,
or ``git archive | tar -x`` when that fails) and timed in a subprocess with ``PYTHONPATH`` there
(:mod:`tests.benchmarks._engine_before`): its whole-tape scan engine (``filters.scan_filter.track_tape_scan``) and its
streaming path (``filters.sequential.Tracker.push`` row by row, the only engine its ``track -`` had).
After: :func:`spintrack.filters.scanner.scan_engine.track_tape` and :class:`~spintrack.filters.scanner.scan_engine.
ScanTracker` ``push`` row by row, in this process. Both on the same tape: ``ats3-day269``, 8 sets, seed 7 (the
tape and ``initial=`` are built here and handed to the old side, so acquisition is excluded from both and the input
is the same bytes), default settings (EKF / UKF, default process noise), best of ``SPINTRACK_BENCH_REPEATS``
(10) after a warm-up, wall clock (``perf_counter``).

* CLI: ``cat TAPE | spintrack track - --stream`` (and the old ``python -m filters.cli track - --stream``) timed end
  to end (interpreter start, imports, jax compilation, acquisition by identification, parsing, JSON lines out).
* Latency, streaming path: wall time from pushing a pulse to its update reaching ``on_update``, (a) rows pushed as
  fast as possible (8 sets), (b) rows pushed at their tape times (``SPINTRACK_BENCH_REALTIME=0`` skips; a 2-set
  tape, ~30 s per engine); and the processing latency: from the row that ends a set (the next set's first row, or
  ``finish``) to the delivery of the set's last update, and from the set's last row to it.
"""
from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tests.benchmarks.bench_sequential import FREE, _labels_init, _sim

ROOT = Path(__file__).resolve().parents[2]
BEFORE = Path(os.environ.get("SPINTRACK_BENCH_BEFORE_DIR", "/tmp/spintrack-before"))
BEFORE_COMMIT = "f3e0507"
CONFIG = "data/sensors/ats3-scns.toml"


def _checkout_before() -> Path:
    """The old code at :data:`BEFORE` (made once)."""
    if (BEFORE / "filters" / "scan_filter.py").exists():
        return BEFORE
    r = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(BEFORE), BEFORE_COMMIT],
                       capture_output=True, text=True)
    if r.returncode != 0:
        BEFORE.mkdir(parents=True, exist_ok=True)
        arch = subprocess.run(["git", "-C", str(ROOT), "archive", BEFORE_COMMIT], capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", str(BEFORE)], input=arch.stdout, check=True)
    return BEFORE


def _initial(tape, cfg, sim):
    init = _labels_init(cfg, sim)
    rows = np.flatnonzero(tape.set_id == 1)
    (p, cov), info = init(tape.select(rows), rows)
    return (p, cov, info["sources"], info["counts"])


def _tape_dict(tape):
    return {"epoch": tape.epoch, "set_id": np.asarray(tape.set_id), "t": np.asarray(tape.t),
            "kind": np.asarray(tape.kind), "width": np.asarray(tape.width)}


def _push_rows_one_by_one(tape, cfg, settings, initial, on_update=None, pace=False, ends=None):
    """Rows pushed one at a time through :meth:`ScanTracker.push`; ``pace``: each row at its tape time.
    Returns (seconds, arrival wall time of each row, result); ``ends``: filled with the wall time of each push
    that ended a set (the next set's first row) and of ``finish``."""
    from spintrack.filters.scanner.scan_engine import ScanTracker

    eng = ScanTracker(tape.epoch, cfg, FREE, settings, initial=initial, on_update=on_update)
    rows = list(zip(tape.set_id.tolist(), tape.t.tolist(), tape.kind.tolist(), tape.width.tolist()))
    arrive = np.zeros(len(rows))
    pc = time.perf_counter
    t0 = pc()
    tt0 = rows[0][1] if rows else 0.0
    prev = None
    for i, (sid, t, k, w) in enumerate(rows):
        if pace:
            due = t0 + (t - tt0)
            while (now := pc()) < due:
                time.sleep(min(due - now, 0.05))
        arrive[i] = pc()
        if ends is not None and prev is not None and sid != prev:
            ends[prev] = arrive[i]
        prev = sid
        eng.push(sid, t, k, w, i)
    if ends is not None and prev is not None:
        ends[prev] = pc()
    res = eng.finish()
    return pc() - t0, arrive, res


def _latency_new(tape, cfg, settings, initial, pace):
    deliver = {}
    pc = time.perf_counter

    def on_update(u, st):
        deliver[u.row] = pc()

    ends = {}
    wall, arrive, res = _push_rows_one_by_one(tape, cfg, settings, initial, on_update, pace, ends)
    rows = np.array(sorted(deliver), dtype=np.int64)
    lat = np.array([deliver[r] for r in rows.tolist()]) - arrive[rows]
    sid = np.asarray(tape.set_id)
    proc, from_last = [], []
    for s in np.unique(sid).tolist():
        mine = rows[sid[rows] == s]
        if not mine.size:
            continue
        last_delivery = max(deliver[r] for r in mine.tolist())
        proc.append(last_delivery - ends[s])
        from_last.append(last_delivery - arrive[np.flatnonzero(sid == s)[-1]])
    return {"wall_s": wall, "updates": int(rows.size), "lat_s": lat.tolist(), "processing_s": proc,
            "from_last_row_s": from_last}


def _stats(x):
    x = np.asarray(x, dtype=float)
    if not x.size:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(np.max(x)), "n": int(x.size)}


def _cli(cmd, tape_path, env, cwd, repeats):
    """``cat TAPE | cmd`` end to end: best wall time of ``repeats`` and the JSON lines it printed."""
    best, lines = np.inf, 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        with open(tape_path, "rb") as fh:
            cat = subprocess.Popen(["cat"], stdin=fh, stdout=subprocess.PIPE)
            r = subprocess.run(cmd, stdin=cat.stdout, capture_output=True, env=env, cwd=cwd)
            cat.stdout.close()
            cat.wait()
        dt = time.perf_counter() - t0
        if r.returncode != 0:
            raise RuntimeError(f"{cmd[:4]} failed: {r.stderr.decode()[-500:]}")
        best = min(best, dt)
        lines = r.stdout.count(b"\n")
    return best, lines


def engine_bench(seed=7, n_sets=8, repeats=None, stream_repeats=3, cli_repeats=2, realtime=None):
    from spintrack.filters.io.tape import write_tape
    from spintrack.filters.scanner.scan_engine import track_tape
    from spintrack.filters.scanner.state import FilterSettings

    repeats = repeats or int(os.environ.get("SPINTRACK_BENCH_REPEATS", "10"))
    realtime = realtime if realtime is not None else os.environ.get("SPINTRACK_BENCH_REALTIME", "1") != "0"
    before = _checkout_before()
    sim, tape, cfg = _sim(n_sets, seed)
    initial = _initial(tape, cfg, sim)
    n_p = int(np.sum(tape.kind == "pulse"))
    rt = rt_initial = None
    if realtime:
        sim2, rt, _ = _sim(2, seed)
        rt_initial = _initial(rt, cfg, sim2)
    out = {"pulses": n_p, "rows": len(tape.t), "load_before": os.getloadavg(), "repeats": repeats,
           "stream_repeats": stream_repeats, "cli_repeats": cli_repeats}
    tmp = Path(tempfile.mkdtemp(prefix="spintrack-bench-engine-"))
    try:
        tape_path = tmp / "tape.csv"
        write_tape(tape_path, tape)
        # ---------------------------------------------------------------- before (old code, subprocess)
        job = {"config_path": str(before / CONFIG), "free": FREE, "repeats": repeats, "stream_repeats": stream_repeats,
               "tape": _tape_dict(tape), "initial": initial, "n_sets": n_sets, "seed": seed,
               "realtime_tape": _tape_dict(rt) if rt is not None else None, "realtime_initial": rt_initial}
        with open(tmp / "job.pkl", "wb") as fh:
            pickle.dump(job, fh)
        env_old = {**os.environ, "PYTHONPATH": str(before)}
        script = tmp / "engine_before.py"
        shutil.copy(Path(__file__).with_name("_engine_before.py"), script)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, str(script), str(tmp / "job.pkl"), str(tmp / "old.json")], env=env_old,
                       cwd=str(tmp), check=True)
        out["old_elapsed_s"] = time.perf_counter() - t0
        old = json.loads((tmp / "old.json").read_text())
        out["old"] = old
        # ---------------------------------------------------------------- after (this process)
        new = {}
        for kind in ("ekf", "ukf"):
            settings = FilterSettings(kind=kind)
            track_tape(tape, cfg, FREE, settings, initial=initial)                 # warm-up (jit)
            walls = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                res = track_tape(tape, cfg, FREE, settings, initial=initial)
                walls.append(time.perf_counter() - t0)
            new[f"{kind}_file_best"] = n_p / min(walls)
            new[f"{kind}_file_median"] = n_p / float(np.median(walls))
            new[f"{kind}_file_updates"] = len(res.updates)
            sig = res.sigma()
            op = old[f"{kind}_file_params"]
            new[f"{kind}_vs_old_sigma"] = max(abs(((res.parameters[k] - op[k] + 180) % 360 - 180) if k == "s0_deg"
                                                  else res.parameters[k] - op[k]) / sig[k] for k in FREE)
            _push_rows_one_by_one(tape, cfg, settings, initial)                     # warm-up
            walls = []
            for _ in range(stream_repeats):
                dt, _, res_s = _push_rows_one_by_one(tape, cfg, settings, initial)
                walls.append(dt)
            new[f"{kind}_stream_best"] = n_p / min(walls)
            new[f"{kind}_stream_median"] = n_p / float(np.median(walls))
            new[f"{kind}_stream_identical"] = (res_s.parameters == res.parameters
                                               and np.array_equal(res_s.covariance, res.covariance))
        settings = FilterSettings(kind="ekf")
        new["latency_fast"] = _latency_new(tape, cfg, settings, initial, pace=False)
        if rt is not None:
            _push_rows_one_by_one(rt, cfg, settings, rt_initial)                     # warm-up
            new["latency_realtime"] = _latency_new(rt, cfg, settings, rt_initial, pace=True)
        out["new"] = new
        # ---------------------------------------------------------------- the CLI, old and new, end to end
        cli_args = ["track", "-", "--config", None, "--filter", "ekf", "--out", None, "--stream", "--free", ",".join(FREE)]

        def args(cfg_path, out_path):
            a = list(cli_args)
            a[3], a[7] = str(cfg_path), str(out_path)
            return a

        spintrack = shutil.which("spintrack", path=str(Path(sys.executable).parent)) or "spintrack"
        env_new = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        cli = {}
        cli["new"] = _cli([spintrack] + args(ROOT / CONFIG, tmp / "new.json"), tape_path, env_new, str(tmp),
                          cli_repeats)
        cli["old"] = _cli([sys.executable, "-m", "filters.cli"] + args(before / CONFIG, tmp / "old_sol.json"),
                          tape_path, env_old, str(tmp), cli_repeats)
        out["cli"] = cli
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out["load_after"] = os.getloadavg()
    return out


def _r(new, old):
    return f"{new / old:.2f}x" if old else "-"


def _ms(s):
    return f"{s['median'] * 1e3:.1f} / {s['p95'] * 1e3:.1f} / {s['max'] * 1e3:.1f} ms"


def _sec(s):
    return f"{s['median']:.2f} / {s['p95']:.2f} / {s['max']:.2f} s"


def rows_of(r):
    o, n = r["old"], r["new"]
    P = r["pulses"]
    rows = []
    for kind, target in (("ekf", ">= 200,000"), ("ukf", ">= 100,000")):
        rows.append((f"One engine: whole tape, {kind.upper()} (`track_tape`; before: old `track_tape_scan`)",
                     f"{n[kind + '_file_best']:.0f} pulses/s (median {n[kind + '_file_median']:.0f}); before "
                     f"{o[kind + '_file_best']:.0f} (median {o[kind + '_file_median']:.0f}); ratio "
                     f"{_r(n[kind + '_file_best'], o[kind + '_file_best'])} (medians "
                     f"{_r(n[kind + '_file_median'], o[kind + '_file_median'])})",
                     f"ats3-day269 8 sets seed 7, {P} pulses, initialisation excluded, best of {r['repeats']}; "
                     f"{n[kind + '_file_updates']} updates (before {o[kind + '_file_updates']}); estimates within "
                     f"{n[kind + '_vs_old_sigma']:.4f} sigma of the old scan engine's", target))
    for kind in ("ekf", "ukf"):
        rows.append((f"One engine: streaming, {kind.upper()}, rows pushed one at a time (`ScanTracker.push`; before: "
                     f"old per-pulse `Tracker.push`)",
                     f"{n[kind + '_stream_best']:.0f} pulses/s (median {n[kind + '_stream_median']:.0f}); before "
                     f"{o[kind + '_stream_best']:.0f} (median {o[kind + '_stream_median']:.0f}); ratio "
                     f"{_r(n[kind + '_stream_best'], o[kind + '_stream_best'])}",
                     f"same tape, best of {r['stream_repeats']}; result bit-identical to the whole tape: "
                     f"{'yes' if n[kind + '_stream_identical'] else 'NO'}", ">= 100,000"))
    cn, co = r["cli"]["new"], r["cli"]["old"]
    rows.append(("One engine: `cat TAPE | spintrack track - --stream` end to end (EKF; before: old `track -`, "
                 "per-pulse)", f"{P / cn[0]:.0f} pulses/s ({cn[0]:.2f} s); before {P / co[0]:.0f} ({co[0]:.2f} s); "
                 f"ratio {_r(co[0], cn[0])}",
                 f"process start, imports, jax compilation, acquisition by identification, parsing, {cn[1]} JSON lines "
                 f"(before {co[1]}); best of {r['cli_repeats']}", ">= 100,000"))
    lf_n, lf_o = _stats(n["latency_fast"]["lat_s"]), _stats(o["latency_fast"]["lat_s"])
    rows.append(("One engine: latency pulse -> update (on_update), rows pushed as fast as possible (EKF): "
                 "median / 95 % / max", f"{_ms(lf_n)}; before {_ms(lf_o)}",
                 f"8 sets, {lf_n['n']} updates (before {lf_o['n']}); an update is delivered when its set is tracked "
                 f"(the next set's first row); set processing (that row -> last update of the set) "
                 f"{_ms(_stats(n['latency_fast']['processing_s']))}", "< 50 ms"))
    if "latency_realtime" in n:
        ln, lo = _stats(n["latency_realtime"]["lat_s"]), _stats(o["latency_realtime"]["lat_s"])
        rows.append(("One engine: latency pulse -> update, rows pushed in real time at their tape times (EKF, 2 sets, "
                     f"{n['latency_realtime']['wall_s']:.0f} s): median / 95 % / max",
                     f"{_sec(ln)}; before {_ms(lo)}",
                     f"{ln['n']} updates (before {lo['n']}); a set's pulses wait for the set to end (14 s of pulses, "
                     f"then the 1.3 s gap to the next set's first row); processing from the row that ends the set "
                     f"{_ms(_stats(n['latency_realtime']['processing_s']))}, from the set's last row "
                     f"{_sec(_stats(n['latency_realtime']['from_last_row_s']))}", "< 50 ms (not met by design)"))
    return rows


def bench_engine():
    """Rows for run_all.py (docs/performance.md)."""
    r = engine_bench()
    for row in rows_of(r):
        print(" | ".join(row))
    print(f"load average before {r['load_before']}, after {r['load_after']}; old tape from the old simulator "
          f"identical: {r['old'].get('same_tape')}")
    return rows_of(r)


if __name__ == "__main__":
    res = engine_bench()
    for row in rows_of(res):
        print(" | ".join(row))
    print(json.dumps({k: v for k, v in res.items() if k not in ("old", "new")}, default=str))
    print("same tape:", res["old"].get("same_tape"))
