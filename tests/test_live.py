"""``spintrack track --live`` (issue 18): the dashboard of a pass (spintrack.filters.report.live).

Reference: the solution file of the same run (its ``parameters``, ``sigma``, counts and consistency block), which
the view never reads -- it is fed only by the engine's update and event callbacks -- so what the view shows at the
end must be the solution's values in the shown units (angles' sigmas in arcsec, rates in deg/s with sigmas in
arcsec/s). The tape is test_stream's seeded two-set pass with one row far in time appended (isolated: one rejected
row). The runs are in-process (warm jit); the first pays for the compilation.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import re
import sys
import threading
import time

import pytest

from spintrack.filters.io.tape import format_tape, write_tape
from spintrack.filters.report import live as live_mod
from tests.test_stream import FREE, _with_row, sim2  # noqa: F401  (the seeded pass, a module fixture)

ARCSEC = 3600.0
COMMON = ["--config", "ats3-scns", "--free", ",".join(FREE), "--labels-from-truth"]


def _track(tape, out, truth, *extra, stdin_bytes=None):
    """Run ``spintrack track`` in this process with standard error captured (not a terminal); returns
    (exit code, stderr text, the LiveView instances it made)."""
    from spintrack.filters.cli import main

    views = []

    class Recorded(live_mod.LiveView):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            views.append(self)

    err = io.StringIO()
    saved_stdin = sys.stdin
    mp = pytest.MonkeyPatch()
    mp.setattr(live_mod, "LiveView", Recorded)
    try:
        if stdin_bytes is not None:
            r, w = os.pipe()

            def feed():
                with os.fdopen(w, "wb") as f:
                    f.write(stdin_bytes)

            threading.Thread(target=feed, daemon=True).start()
            sys.stdin = os.fdopen(r, "rb")
        with contextlib.redirect_stderr(err):
            rc = main(["track", str(tape), "--out", str(out), "--truth", str(truth), *COMMON, *extra])
    finally:
        if stdin_bytes is not None:
            sys.stdin.close()
        sys.stdin = saved_stdin
        mp.undo()
    return rc, err.getvalue(), views


@pytest.fixture(scope="module")
def runs(sim2):  # noqa: F811
    _, tape, d = sim2
    far = _with_row(tape, 1e7)
    write_tape(d / "far.csv", far)
    truth = d / "truth.json"
    rc0, err0, _ = _track(d / "far.csv", d / "plain.json", truth)
    assert rc0 == 0, err0
    t0 = time.perf_counter()
    rc1, err1, views = _track(d / "far.csv", d / "live.json", truth, "--live", "--replay-speed", "10")
    wall = time.perf_counter() - t0
    assert rc1 == 0, err1
    assert len(views) == 1
    return {"dir": d, "far": far, "truth": truth, "err": err1, "wall": wall, "view": views[0],
            "sol": json.loads((d / "plain.json").read_text())}


def test_view_ends_on_the_solutions_estimate_and_sigma_in_report_units(runs):
    sol, snap = runs["sol"], runs["view"].snapshot()
    assert snap["status"] == "done"
    assert sorted(snap["parameters"]) == sorted(sol["free"]) == sorted(FREE)
    for k in FREE:
        assert snap["parameters"][k] == pytest.approx(sol["parameters"][k], rel=1e-12, abs=1e-9), k   # deg, deg/s^n
        assert snap["sigma"][k] == pytest.approx(sol["sigma"][k] * ARCSEC, rel=1e-6), k             # arcsec(/s^n)
    # the azimuth's sigma as transit time: sigma(s0) / sdot, in microseconds
    assert snap["s0_sigma_us"] == pytest.approx(sol["sigma"]["s0_deg"] / sol["parameters"]["sdot_deg_s"] * 1e6,
                                                rel=1e-6)


def test_view_counts_are_the_solutions(runs):
    sol, snap = runs["sol"], runs["view"].snapshot()
    c = snap["counts"]
    assert c["used"] == sol["n_used"] > 1000
    assert c["noise"] == sol["n_noise"] > 0
    assert c["pulses"] == sol["n_pulses"]
    assert c["rejected"] == sol.get("isolated_rows", 0) + sum((sol.get("input_dropped") or {}).values()) == 1
    assert snap["divergences"] == sol["divergences"]
    assert snap["reacquisitions"] == sum(1 for e in sol["events"] if e["event"] == "start") - 1
    # the NIS windows: the consistency block's (windows of 100 updates of the last segment)
    cons = sol["consistency"]
    w = snap["nis"]["windows"]
    assert snap["nis"]["window"] == cons["nis_window"] and len(w) == sol["n_used"] // cons["nis_window"]
    assert snap["nis"]["bounds95"] == pytest.approx(cons["nis_window_bounds95"], rel=1e-12)
    assert min(w) == pytest.approx(cons["nis_window_min"], rel=1e-9)
    assert max(w) == pytest.approx(cons["nis_window_max"], rel=1e-9)
    inside = sum(cons["nis_window_bounds95"][0] <= v <= cons["nis_window_bounds95"][1] for v in w) / len(w)
    assert inside == pytest.approx(cons["nis_windows_inside95"], abs=1e-12)
    lat = snap["latency_s"]
    assert lat["final"] is not None and 0 <= lat["median"] <= lat["max"] < runs["wall"]


def test_non_terminal_stderr_gets_rate_limited_plain_lines_and_the_same_solution_bytes(runs):
    d = runs["dir"]
    assert (d / "live.json").read_bytes() == (d / "plain.json").read_bytes()
    lines = [x for x in runs["err"].splitlines() if x.startswith("spintrack: live:")]
    assert "\x1b[" not in runs["err"]                              # no terminal control sequences
    # the replay at 10x of a ~29.5 s pass lasts > 2.9 s: a few lines, at most one a second plus the final one
    assert runs["wall"] > 2.9
    assert 2 <= len(lines) <= int(runs["wall"] / live_mod.PLAIN_EVERY_S) + 1, lines
    stamps = [float(re.search(r"wall (\d+\.\d) s$", x).group(1)) for x in lines]
    assert all(b - a >= 0.9 for a, b in zip(stamps[:-2], stamps[1:-1])), stamps  # 0.1 s rounding
    sol = runs["sol"]
    last = lines[-1]
    assert last.startswith("spintrack: live: done") and f"used {sol['n_used']} noise {sol['n_noise']} rejected 1" in last
    assert f"xi1_deg {sol['parameters']['xi1_deg']:.6f} deg ± {sol['sigma']['xi1_deg'] * ARCSEC:.3f} arcsec" in last


def test_plain_lines_at_most_one_a_second_and_only_on_change():
    from spintrack.filters.scanner.state import Layout

    clock = [0.0]
    view = live_mod.LiveView(Layout(FREE), clock=lambda: clock[0])
    out = io.StringIO()
    pl = live_mod.PlainLines(view, out, every=1.0, clock=lambda: clock[0])
    written = []
    for t in (0.0, 0.3, 0.99, 1.0, 1.5, 2.25, 2.9, 3.5, 3.6, 4.0):
        clock[0] = t
        view.set_counts(int(t * 10))                 # something changes at every tick
        if pl.tick():
            written.append(t)
    assert written == [0.0, 1.0, 2.25, 3.5]
    clock[0] = 10.0
    assert pl.tick()                                # the changes at 3.6 and 4.0 s not shown yet
    clock[0] = 11.5
    assert not pl.tick()                            # nothing changed since: no line ...
    view.set_counts(999)
    assert pl.tick()                                # ... until something does
    pl.final()
    assert out.getvalue().count("\n") == 7 and "used 0 noise 999" in out.getvalue().splitlines()[-1]


def test_track_stdin_live_gives_the_file_runs_solution(runs):
    d = runs["dir"]
    rc, err, views = _track("-", d / "stdin.json", runs["truth"], "--live",
                            stdin_bytes=format_tape(runs["far"]).encode())
    assert rc == 0, err
    a, b = (json.loads((d / n).read_text()) for n in ("plain.json", "stdin.json"))
    for key in ("parameters", "sigma", "covariance", "filter_parameters", "n_used", "n_pulses", "n_noise",
                "consistency", "identified", "divergences", "isolated_rows"):
        assert a[key] == b[key], key
    snap = views[0].snapshot()
    assert snap["counts"]["used"] == a["n_used"] and snap["counts"]["rejected"] == 1
    assert [x for x in err.splitlines() if x.startswith("spintrack: live:")][-1].startswith("spintrack: live: done")


def test_rendered_view_shows_the_solutions_numbers(runs):
    from rich.console import Console

    sol, view = runs["sol"], runs["view"]
    console = Console(record=True, width=100, file=io.StringIO())
    console.print(view.render())
    text = console.export_text()
    p, s = sol["parameters"], sol["sigma"]
    for k in ("xi1_deg", "xi2_deg", "s0_deg", "sigma_deg", "epsilon_deg"):
        assert re.search(rf"{k}\s*│\s*{p[k]:.6f}\s*│\s*deg\s*│\s*{s[k] * ARCSEC:.3f}\s*│\s*arcsec", text), (k, text)
    assert re.search(rf"sdot_deg_s\s*│\s*{p['sdot_deg_s']:.8f}\s*│\s*deg/s\s*│\s*{s['sdot_deg_s'] * ARCSEC:.4f}"
                     rf"\s*│\s*arcsec/s", text), text
    assert f"{p['sddot_deg_s2']:.4e}" in text and f"{s['sddot_deg_s2'] * ARCSEC:.5f}" in text
    assert f"used {sol['n_used']}   noise {sol['n_noise']}   rejected 1   of {sol['n_pulses']} pulses" in text
    assert f"divergences {sol['divergences']}" in text
    lo, hi = sol["consistency"]["nis_window_bounds95"]
    assert f"(95 %: {lo:.3f}-{hi:.3f})" in text
    assert f"{s['s0_deg'] / p['sdot_deg_s'] * 1e6:.1f}" in text     # sigma(s0) as time, µs
    assert "done" in text and "latency pulse -> update: last" in text
