"""Benchmarks (``make bench``): not tests. Measures and writes docs/performance.md.

``SPINTRACK_BENCH_ONLY=bench_probe,bench_sun_earth`` runs only those (and
prints the rows without touching the document). Each benchmark warms up first (jax compiles, the bright-star cache is
built), then times the best of several repeats. The results replace the
block between the ``bench`` markers in docs/performance.md, with the machine
and the date.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "performance.md"
START, END = "<!-- bench:start -->", "<!-- bench:end -->"


def best_of(fn, repeats=5):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def bench_catalog():
    from spintrack.models import catalog
    from spintrack.models.catalog import load_bright_stars

    def from_disk():                      # a new process: the .npz cache, not this process's memo
        catalog._MEMO.clear()
        return load_bright_stars(4.0)

    with tempfile.TemporaryDirectory() as cache:
        os.environ["SPINTRACK_CACHE"] = cache
        catalog._MEMO.clear()
        t0 = time.perf_counter()
        stars = load_bright_stars(4.0)
        first = time.perf_counter() - t0
        best, median = best_of(from_disk, 10)
        best_m, median_m = best_of(lambda: load_bright_stars(4.0), 10)
    os.environ.pop("SPINTRACK_CACHE", None)
    catalog._MEMO.clear()
    return [("Catalog load, first use (parse hip2.dat, build cache)", f"{first:.3f} s", f"{len(stars)} stars V <= 4.0", "-"),
            ("Catalog load after first use (a new process: the .npz cache)",
             f"{best * 1e3:.1f} ms (median {median * 1e3:.1f})", f"{len(stars)} stars", "< 0.5 s"),
            ("Catalog load again in the same process (memo)", f"{best_m * 1e6:.0f} us (median {median_m * 1e6:.0f})",
             f"{len(stars)} stars", "-")]


def bench_simulation():
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.models.simulator import simulate

    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=4)  # 4 x 25 = 100 scans
    simulate(dataclasses.replace(scenario, n_sets=1), 0)  # warm-up (jit)
    best, median = best_of(lambda: simulate(scenario, 1), 3)
    sim = simulate(scenario, 1)
    return [("Simulate 100 scans of ats3-day269 (4 data sets)", f"{best:.2f} s (median {median:.2f})",
             f"{len(sim.t)} rows, Moon and 28.5 noise pulses/s", "-")]


def bench_transits():
    from scipy.optimize import brentq

    from spintrack.models.frames import B_matrix, H_matrix, ra_dec_to_axis, slit_rho_deg
    from spintrack.models.sensors.slit_scanner import SlitScanner

    p = dict(xi1_deg=179.34523, xi2_deg=-0.80512, s0_deg=-96.22028, sdot_deg_s=636.94307, sddot_deg_s2=1.3682e-4,
             sdddot_deg_s3=2.232e-9, gamma_deg=-11.102, sigma_deg=84.20411, epsilon_deg=0.38259)
    rng = np.random.default_rng(0)
    dirs = ra_dec_to_axis(rng.uniform(0, 360, 100), rng.uniform(-42, -8, 100))
    sc = SlitScanner()
    sc.predict_transits(p, dirs, 0.0, 14.13)
    best, median = best_of(lambda: sc.predict_transits(p, dirs, 0.0, 14.13), 5)
    tr = sc.predict_transits(p, dirs, 0.0, 14.13)
    n = len(tr["t"])
    # peer: scipy brentq on the same constraint, bracketed +-0.2 ms around each transit
    H = np.asarray(H_matrix(p["xi1_deg"], p["xi2_deg"]))
    rho = np.asarray(slit_rho_deg(p["gamma_deg"], p["epsilon_deg"]))
    B2 = np.asarray(B_matrix(p["sigma_deg"], rho))[:, 1, :]

    u = dirs @ H.T  # sources in S3 (numpy, no jax in the peer's loop)

    def f(t, src, slit):
        s = np.radians(p["s0_deg"] + p["sdot_deg_s"] * t + p["sddot_deg_s2"] * t**2 / 2
                       + p["sdddot_deg_s3"] * t**3 / 6)
        c, sn = np.cos(s), np.sin(s)
        x, y, z = u[src]
        return B2[slit - 1] @ np.array([c * x + sn * y, -sn * x + c * y, z])

    k = min(n, 300)
    t0 = time.perf_counter()
    for i in range(k):
        brentq(f, tr["t"][i] - 2e-4, tr["t"][i] + 2e-4, args=(tr["source"][i], tr["slit"][i]), xtol=1e-12)
    peer = (time.perf_counter() - t0) / k * n
    return [("Predict transits: 100 sources x 25 scans (Newton, jax, < 1 ns)",
             f"{best * 1e3:.1f} ms for {n} transits", f"{best / n * 1e6:.2f} us/transit", "-"),
            ("  peer: scipy brentq on the same constraint in numpy, bracketed +-0.2 ms (best case)", f"{peer * 1e3:.0f} ms (extrapolated)",
             f"ratio peer/ours = {peer / best:.0f}", "-")]


def bench_tape():
    from spintrack.filters.io.tape import Tape, write_tape
    from spintrack.filters.io.tape_reader import read_tape

    n = 200_000
    rng = np.random.default_rng(1)
    tape = Tape(epoch="1968-09-25T02:55:26.000000Z",
                metadata={"format": "spintrack-tape/1", "epoch": "1968-09-25T02:55:26.000000Z"},
                set_id=np.repeat(np.arange(1, 101), n // 100), t=np.sort(rng.uniform(0, 1500, n)),
                kind=np.where(rng.random(n) < 0.02, "sun", "pulse"),
                width=rng.uniform(1e-4, 3e-4, n), amplitude=np.full(n, np.nan))
    tape.width[tape.kind == "sun"] = np.nan
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "t.csv"
        wbest, _ = best_of(lambda: write_tape(path, tape), 3)
        rbest, _ = best_of(lambda: read_tape(path), 3)
        size = path.stat().st_size / 1e6
    return [("Write a 200,000-row tape", f"{wbest:.2f} s", f"{size:.1f} MB", "-"),
            ("Read a 200,000-row tape (validated)", f"{rbest:.2f} s", "", "-")]


# every benchmark, in order: (module under tests/benchmarks, function)
BENCHMARKS = (
    ("bench_identify", "bench_identify"),
    ("bench_batch", "bench_batch"),
    ("bench_joint_scaling", "bench_joint_scaling"),
    ("bench_sequential", "bench_sequential"),
    ("bench_engine", "bench_engine"),
    ("bench_stream_latency", "bench_stream_latency"),
    ("bench_consistency", "bench_consistency"),
    ("bench_hard_cases", "bench_hard_cases"),
    ("bench_long_pass", "bench_long_pass"),
    ("bench_navigation", "bench_navigation"),
    ("bench_probe", "bench_probe"),
    ("bench_moon_position", "bench_moon_position"),
    ("bench_orbit_filter", "bench_orbit_filter"),
    ("bench_sun_earth", "bench_sun_earth"),
    ("bench_sun_earth_batch", "bench_sun_earth_batch"),
    ("bench_sun_earth_filter", "bench_sun_earth_filter"),
    ("bench_memory", "bench_memory"),
)


def _selected():
    """All benchmarks, or those named in ``SPINTRACK_BENCH_ONLY`` (comma-separated function names)."""
    import importlib

    only = {x.strip() for x in os.environ.get("SPINTRACK_BENCH_ONLY", "").split(",") if x.strip()}
    out = [f for f in (bench_catalog, bench_simulation, bench_transits, bench_tape)]
    for module, name in BENCHMARKS:
        try:
            out.append(getattr(importlib.import_module(f"tests.benchmarks.{module}"), name))
        except ModuleNotFoundError:
            continue
    return [f for f in out if not only or f.__name__ in only]


def main():
    rows = []
    for bench in _selected():
        print(f"running {bench.__name__} ...", flush=True)
        rows.extend(bench())
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    date = _dt.date.today().isoformat()
    lines = [START, "", f"Measured {date} on {machine} (`make bench`).", "",
             "| what | result | detail | target |", "| --- | --- | --- | --- |"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    lines += ["", END]
    block = "\n".join(lines)
    print(block)
    if os.environ.get("SPINTRACK_BENCH_ONLY"):
        print("SPINTRACK_BENCH_ONLY set: a partial run, docs/performance.md left as it is")
        return
    text = DOC.read_text() if DOC.exists() else "# Measured performance\n\n"
    if START in text and END in text:
        head, rest = text.split(START, 1)
        text = head + block + rest.split(END, 1)[1]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    DOC.write_text(text)
    print(f"updated {DOC}")


if __name__ == "__main__":
    main()
