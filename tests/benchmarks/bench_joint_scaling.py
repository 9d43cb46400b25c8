"""Benchmark of the joint solution's scaling with the number of data sets (issue 19). Not run by CI.

Data: one ``spintrack simulate ats3-day269 --sets K_max --truth`` tape (seed 19), cut to its first K sets
(tape and a labels CSV from the truth), for K in ``SPINTRACK_BENCH_JOINT_SETS`` (default 8,32,128).
Each K runs in fresh processes:

* the command: ``spintrack solve TAPE --labels LABELS --config ats3-scns --joint --quiet`` (the
  configuration's default free set; identification is not timed, the labels are given): wall time and
  the process's peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``; jax and the catalogue included);
* the solver alone: ``batch.solve(..., joint=True)`` on the same rows with SCAT's four unknowns
  (xi1, xi2, s0, sdot) from a start 0.03 deg off: wall
  time and the peak of ``tracemalloc`` (numpy's allocations) during the solve, timed on a second solve
  (the first, also reported, includes jax's compilation for the row bucket).

``SPINTRACK_BENCH_JOINT_DIR``: keep the simulated tape there (re-used by later runs).
``SPINTRACK_BENCH_JOINT_PYTHON``: another interpreter to time (e.g. an older checkout's venv), same data.
Run: ``python -m tests.benchmarks.bench_joint_scaling`` (prints the rows and a JSON line per K), or
through ``make bench`` (tests/benchmarks/run_all.py).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SEED = 19
FREE4 = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]

_CHILD_CLI = r"""
import resource, sys
from spintrack.filters.cli.command import main
rc = main(sys.argv[1:])
print("MAXRSS_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "RC", rc)
"""

_CHILD_SOLVE = r"""
import json, resource, sys, time, tracemalloc
import numpy as np
from spintrack.filters.estimation import batch, observations
from spintrack.filters.io.config import load_config
from spintrack.filters.io.labels import read_labels
from spintrack.filters.io.tape_reader import read_tape
from spintrack.models.paths import data_dir

tape_path, labels_path, truth_json = sys.argv[1:4]
truth = json.loads(truth_json)
tape = read_tape(tape_path)
sources, slits = read_labels(labels_path, len(tape))
obs = observations.observations_from_labels(tape, sources, slits, load_config(data_dir() / "sensors" / "ats3-scns.toml"))
free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]
start = dict(truth, xi1_deg=truth["xi1_deg"] + 0.03, xi2_deg=truth["xi2_deg"] - 0.03, s0_deg=truth["s0_deg"] + 0.03)
t0 = time.perf_counter()
batch.solve(obs, start, free, joint=True)      # first solve: jax compiles for this row bucket
first = time.perf_counter() - t0
tracemalloc.start()
t0 = time.perf_counter()
sol = batch.solve(obs, start, free, joint=True)
dt = time.perf_counter() - t0
peak = tracemalloc.get_traced_memory()[1]
tracemalloc.stop()
print("RESULT", json.dumps({"solve_s": dt, "first_solve_s": first, "tracemalloc_peak_mb": peak / 1e6, "n_obs": len(obs),
                            "n_used": sol.n_used, "n_free": len(sol.labels), "iterations": sol.iterations,
                            "converged": sol.converged, "sigma_xi1_arcsec": sol.sigma["xi1_deg"] * 3600,
                            "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _sets():
    return [int(k) for k in os.environ.get("SPINTRACK_BENCH_JOINT_SETS", "8,32,128").split(",") if k.strip()]


def _simulate(k_max: int, directory: Path):
    """The tape and truth of ``k_max`` sets (made once, kept in ``directory``)."""
    tape, truth = directory / f"day269-{k_max}sets-seed{SEED}.csv", directory / f"day269-{k_max}sets-seed{SEED}.json"
    if not (tape.exists() and truth.exists()):
        subprocess.run([sys.executable, "-m", "spintrack.filters.cli.command", "simulate", "ats3-day269", "--seed",
                        str(SEED), "--sets", str(k_max), "--out", str(tape), "--truth", str(truth), "--quiet"],
                       check=True)
    return tape, truth


def _subset(tape_path: Path, truth_path: Path, k: int, directory: Path):
    """The first ``k`` sets of the tape and their labels CSV (from the truth)."""
    from spintrack.filters.io.labels import read_truth_labels
    from spintrack.filters.io.tape import Tape, write_tape
    from spintrack.filters.io.tape_reader import read_tape

    tape = read_tape(tape_path)
    sources, slits = read_truth_labels(truth_path, len(tape))
    keep = tape.set_id <= k
    sub = Tape(epoch=tape.epoch, metadata=dict(tape.metadata), set_id=tape.set_id[keep], t=tape.t[keep],
               kind=tape.kind[keep], width=tape.width[keep], amplitude=tape.amplitude[keep])
    out_tape, out_labels = directory / f"tape-{k}.csv", directory / f"labels-{k}.csv"
    write_tape(out_tape, sub)
    lines = ["source,slit"] + [f"{'' if s is None else s},{int(sl)}" for s, sl, kp in zip(sources, slits, keep) if kp]
    out_labels.write_text("\n".join(lines) + "\n")
    return out_tape, out_labels


def _truth_parameters(truth_path: Path) -> dict:
    doc = json.loads(truth_path.read_text())
    return {k: v for k, v in doc["parameters"].items() if k not in ("ra_deg", "dec_deg")}


def measure(python: str | None = None) -> list[dict]:
    """One dict per K: command wall time and peak RSS, solver time and tracemalloc peak."""
    python = python or sys.executable
    keep_dir = os.environ.get("SPINTRACK_BENCH_JOINT_DIR")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(keep_dir) if keep_dir else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        sets = _sets()
        tape_path, truth_path = _simulate(max(sets), work)
        truth = _truth_parameters(truth_path)
        out = []
        for k in sets:
            sub_tape, labels = _subset(tape_path, truth_path, k, Path(tmp))
            t0 = time.perf_counter()
            cli = subprocess.run([python, "-c", _CHILD_CLI, "solve", str(sub_tape), "--labels", str(labels),
                                  "--config", "ats3-scns", "--joint", "--quiet", "--out", str(Path(tmp) / f"sol-{k}.json")],
                                 capture_output=True, text=True, cwd=tmp)   # cwd: not this checkout's spintrack/
            wall = time.perf_counter() - t0
            if cli.returncode != 0 or "MAXRSS_KB" not in cli.stdout:
                raise RuntimeError(f"solve --joint on {k} sets failed: {cli.stderr[-2000:]}")
            rss_kb = int(cli.stdout.split("MAXRSS_KB")[1].split()[0])
            solver = subprocess.run([python, "-c", _CHILD_SOLVE, str(sub_tape), str(labels), json.dumps(truth)],
                                    capture_output=True, text=True, cwd=tmp)
            if solver.returncode != 0 or "RESULT" not in solver.stdout:
                raise RuntimeError(f"batch.solve on {k} sets failed: {solver.stderr[-2000:]}")
            res = json.loads(solver.stdout.split("RESULT", 1)[1])
            res.update(sets=k, cli_wall_s=wall, cli_maxrss_mb=rss_kb / 1024.0, python=python)
            print(json.dumps(res), flush=True)
            out.append(res)
    return out


def bench_joint_scaling():
    rows = []
    for r in measure():
        rows.append((f"Joint solve, {r['sets']} data sets ({r['n_obs']} transits): `solve --joint` / batch.solve",
                     f"{r['cli_wall_s']:.1f} s, peak RSS {r['cli_maxrss_mb']:.0f} MB / {r['solve_s']:.2f} s, "
                     f"tracemalloc peak {r['tracemalloc_peak_mb']:.0f} MB",
                     f"{r['n_free']} free parameters (SCAT's four, per-set s0, sdot), {r['iterations']} iterations, "
                     f"Schur complement", "linear in K"))
    return rows


if __name__ == "__main__":
    alt = os.environ.get("SPINTRACK_BENCH_JOINT_PYTHON")
    for row in (bench_joint_scaling() if not alt else []):
        print(" | ".join(row))
    if alt:
        measure(alt)
