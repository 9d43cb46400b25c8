"""Outlying rows and the live stream (issue 16, items 2 and 6) and the ``spintrack-stream/1`` lines (issue 18, item 4).

References: inputs constructed by hand (the rows a reader must give back are those of the same text without the
bad lines, read by :func:`read_tape`); the same tape without the outlying rows (identification's labels, the batch
solution and the filter's solution must be those of the tape without them, exactly); the truth of a seeded
simulation (the streamed azimuth s(t) = s0 + sdot t + sddot t^2/2 + sdddot t^3/6 at each line's time); the JSON
Schema of docs/schemas/stream-line.schema.json, checked with the ``jsonschema`` package.
"""
from __future__ import annotations

import dataclasses
import io
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from spintrack.filters.estimation.kalman import wrap180
from spintrack.filters.io.tape import (ISOLATED_MAX_ROWS, ISOLATION_GAP_S, Tape, format_tape, isolated_rows,
                                       write_tape)
from spintrack.filters.io.tape_reader import JUMP_CONFIRM_ROWS, LiveRows, iter_tape

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = ROOT / "docs" / "schemas" / "stream-line.schema.json"
HEADER = "# format: spintrack-tape/1\n# epoch: 1968-09-25T02:55:26.000000Z\nset,t,kind,width,amplitude\n"
FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]


def _rows(n=1000, set_id=1, t0=0.0, dt=0.01):
    return [f"{set_id},{t0 + dt * i!r},pulse,0.0002," for i in range(n)]


def _live(lines, raw=None):
    """The rows, counts and warnings of LiveRows over HEADER + lines (``raw``: bytes lines by index)."""
    body = [line.encode() for line in lines]
    for i, b in (raw or {}).items():
        body[i] = b
    data = HEADER.encode() + b"\n".join(body) + b"\n"
    warns = []
    live = LiveRows(iter_tape(io.BytesIO(data)), lambda line, msg: warns.append((line, msg)))
    return [(r.set_id, r.t, r.kind, r.line) for r in live], live, warns


def _reference(lines):
    """The rows read_tape gives for HEADER + lines (a valid tape)."""
    tape = read_tape_text(HEADER + "\n".join(lines) + "\n")
    return [(int(s), float(t), str(k)) for s, t, k in zip(tape.set_id, tape.t, tape.kind)]


def read_tape_text(text):
    return iter_tape(io.StringIO(text)).read_all()


def _no_line(rows):
    return [r[:3] for r in rows]


# ---------------------------------------------------------------- the rule for rows isolated in time (16.2)

def test_isolated_rows_rule_on_constructed_sets():
    gap, k = ISOLATION_GAP_S, ISOLATED_MAX_ROWS
    t1 = np.arange(100) * 0.01                                   # set 1: a 1 s body
    stray = [1e7]                                                # one row far ahead
    few = list(2e3 + np.arange(k - 1) * 0.01)                     # k-1 rows together, far away: isolated
    many = list(5e3 + np.arange(k) * 0.01)                        # k rows: a run of the set, kept
    near = [t1[-1] + gap]                                        # exactly the gap: not split
    t = np.concatenate([t1, near, few, many, stray, 30.0 + t1])
    s = np.array([1] * (t.size - t1.size) + [2] * t1.size)
    got = isolated_rows(s, t)
    want = np.zeros(t.size, dtype=bool)
    a = t1.size + 1
    want[a:a + k - 1] = True                                     # the k-1 rows
    want[a + k - 1 + k] = True                                   # the stray row
    assert got.tolist() == want.tolist()
    # a stray row before the body, and nothing isolated in a tape without gaps
    assert isolated_rows([1, 1, 1, 1, 1, 1], [-1e5, 0.0, 0.1, 0.2, 0.3, 0.4]).tolist() == [True] + [False] * 5
    assert not isolated_rows(np.ones(100), t1).any()


# ---------------------------------------------------------------- the live reader (16.6)

def test_live_rows_skip_a_non_utf8_line_with_its_line_number_and_read_on():
    lines = _rows(2604)
    bad = 509 - 4                                     # physical line 509 (3 header lines)
    rows, live, warns = _live(lines, raw={bad: b"1,5.05,pul\xffse,0.0002,"})
    assert len(rows) == 2603 and live.n_rows == 2603
    assert live.dropped == {"not valid UTF-8": 1}
    assert [w[0] for w in warns] == [509] and ":509: cannot read: not UTF-8 text (byte 0xFF at column 11)" in warns[0][1]
    assert _no_line(rows) == _reference(lines[:bad] + lines[bad + 1:])
    assert rows[-1][3] == 3 + 2604                     # the last row keeps its physical line


def test_live_rows_isolated_time_jump_is_dropped_and_counted():
    lines = _rows(2604)
    lines[500] = "1,1000.0,pulse,0.0002,"              # one corrupt time far in the future (line 504)
    rows, live, warns = _live(lines)
    assert live.dropped == {"isolated time jump": 1}
    assert [w[0] for w in warns] == [504] and "isolated time jump" in warns[0][1]
    assert _no_line(rows) == _reference(lines[:500] + lines[501:])
    # a jump of fewer rows than confirm a new clock, then back: all of them dropped
    lines = _rows(2000)
    n = JUMP_CONFIRM_ROWS - 1
    lines[700:700 + n] = [f"1,{900.0 + 0.01 * i!r},pulse,," for i in range(n)]
    rows, live, warns = _live(lines)
    assert live.dropped == {"isolated time jump": n} and [w[0] for w in warns] == list(range(704, 704 + n))
    assert _no_line(rows) == _reference(lines[:700] + lines[700 + n:])


def test_live_rows_clock_change_and_new_set_are_kept():
    # a real clock change: the rows go on from the new time (confirmed after JUMP_CONFIRM_ROWS rows)
    lines = _rows(500) + _rows(500, t0=1000.0)
    rows, live, warns = _live(lines)
    assert live.dropped == {} and not warns and _no_line(rows) == _reference(lines)
    # a new data set later in time, and a last row far ahead (held, then given on at the end of the input)
    lines = _rows(300) + _rows(300, set_id=2, t0=30.0) + ["2,1e7,pulse,,"]
    rows, live, warns = _live(lines)
    assert live.dropped == {} and _no_line(rows) == _reference(lines) and live.n_rows == 601
    # a row that goes backwards is dropped alone
    lines = _rows(300)
    lines[100] = "1,0.5,sun,,"
    rows, live, warns = _live(lines)
    assert live.dropped == {"t goes backwards": 1} and [w[0] for w in warns] == [104]
    assert _no_line(rows) == _reference(lines[:100] + lines[101:])


def test_live_rows_count_every_reason():
    lines = _rows(1200)
    lines[200] = "1,abc,pulse,,"                        # a bad number
    lines[300] = "1,2,3"                                 # a wrong field count
    lines[400] = "1,1000.0,pulse,,"                      # an isolated jump
    rows, live, warns = _live(lines, raw={600: b"\xfe\xff"})
    assert live.dropped == {"unparsable line": 2, "isolated time jump": 1, "not valid UTF-8": 1}
    assert [w[0] for w in warns] == [204, 304, 404, 604]
    assert len(rows) == 1196 == live.n_rows


# ---------------------------------------------------------------- a seeded pass with an outlying row (16.2)

@pytest.fixture(scope="module")
def sim2(tmp_path_factory):
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.filters.io.simulation import simulation_to_tape, truth_document, write_json
    from spintrack.models.simulator import simulate

    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2)
    sim = simulate(scenario, 1602)
    tape = simulation_to_tape(scenario, sim)
    d = tmp_path_factory.mktemp("stream")
    write_tape(d / "tape.csv", tape)
    write_json(d / "truth.json", truth_document(sim))
    return sim, tape, d


def _with_row(tape, t, set_id=None):
    """The tape with one pulse appended at time ``t`` (in the last set)."""
    sid = int(tape.set_id[-1]) if set_id is None else set_id
    return Tape(tape.epoch, dict(tape.metadata), np.append(tape.set_id, sid), np.append(tape.t, t),
                np.append(tape.kind, "pulse"), np.append(tape.width, 2e-4), np.append(tape.amplitude, np.nan))


def test_identification_ignores_a_far_outlying_row(sim2):
    from spintrack.filters.identify.pipeline import identify_tape
    from spintrack.filters.io.config import load_config

    _, tape, _ = sim2
    cfg = load_config("ats3-scns")
    base = identify_tape(tape, cfg)
    assert base.status == "identified" and base.isolated == []
    n = len(tape)
    for t_far in (1e7, 1e5):
        ident = identify_tape(_with_row(tape, t_far), cfg)
        assert ident.status == "identified", (t_far, ident.status)
        assert ident.isolated == [n]
        assert ident.source[:n] == base.source and ident.source[n] is None
        assert np.array_equal(ident.slit[:n], base.slit) and ident.slit[n] == 0
        assert ident.period_s == base.period_s


def _cli(*args, stdin=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "spintrack.filters.cli", *map(str, args)], stdin=stdin,
                          capture_output=True, text=True, timeout=timeout)


def test_solve_with_a_far_outlying_row_gives_the_solution_without_it(sim2):
    _, tape, d = sim2
    write_tape(d / "far.csv", _with_row(tape, 1e7))
    r1 = _cli("solve", d / "tape.csv", "--config", "ats3-scns", "--out", d / "sol.json", "--quiet")
    r2 = _cli("solve", d / "far.csv", "--config", "ats3-scns", "--out", d / "sol_far.json", "--quiet")
    assert r1.returncode == 0 and r2.returncode == 0, (r1.stderr, r2.stderr)
    a, b = (json.loads((d / n).read_text()) for n in ("sol.json", "sol_far.json"))
    assert b["skipped"].pop("isolated in time") == 1
    for key in ("parameters", "sigma", "n_used", "n_pulses", "rms_residual_us", "skipped", "identified"):
        assert a[key] == b[key], key


# ---------------------------------------------------------------- track -: a live feed with bad rows (16.6, 18.4)

def _truth_azimuth(p, t):
    return p["s0_deg"] + p["sdot_deg_s"] * t + p["sddot_deg_s2"] * t * t / 2 + p.get("sdddot_deg_s3", 0.0) * t ** 3 / 6


def test_track_stdin_survives_bad_bytes_and_time_jumps_and_streams_valid_lines(sim2):
    """``track -`` fed by a slow writer: the tape with a non-UTF-8 line, an isolated time jump (t = 1000 s in set
    1) and a last row at t = 1e7 s. The solution is that of ``track FILE`` on the tape without them (parameters,
    covariance, updates), the drops are counted per reason on stderr and in the solution, and every stream line,
    provisional or final, is valid spintrack-stream/1 with ``s_deg`` the azimuth at the line's time."""
    import jsonschema

    sim, tape, d = sim2
    common = ["--config", "ats3-scns", "--free", ",".join(FREE), "--truth", d / "truth.json", "--labels-from-truth"]
    r1 = _cli("track", d / "tape.csv", "--out", d / "file.json", *common)
    assert r1.returncode == 0, r1.stderr
    lines = format_tape(_with_row(tape, 1e7)).encode().splitlines(keepends=True)
    head = len(lines) - len(tape) - 1
    jump_at = head + int(np.flatnonzero(tape.t > 10.0)[0])          # set 1, t ~ 10 s
    assert tape.set_id[jump_at - head] == 1
    feed = lines[:508] + [b"1,5.0,pul\xffse,0.0002,\n"] + lines[508:jump_at] + [b"1,1000.0,pulse,0.0002,\n"] \
        + lines[jump_at:]
    bad_line, jump_line = 509, jump_at + 2                          # 1-based physical lines of the feed
    first2 = len(feed) - int(np.sum(tape.set_id == 2)) - 1               # the feed's first line of set 2
    p = subprocess.Popen([sys.executable, "-m", "spintrack.filters.cli", "track", "-", "--stream", "--out",
                          str(d / "stdin.json"), *map(str, common)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    seen = []
    reader = threading.Thread(target=lambda: seen.extend(p.stdout), daemon=True)
    reader.start()
    p.stdin.write(b"".join(feed[:first2 + 1]))        # set 1 (with the bad lines) and the first row of set 2
    p.stdin.flush()
    deadline = time.perf_counter() + 300.0
    while not seen and time.perf_counter() < deadline:
        time.sleep(0.05)
    for k in range(first2 + 1, len(feed), 40):        # then set 2 as a live feed: 40 rows every 0.1 s
        p.stdin.write(b"".join(feed[k:k + 40]))
        p.stdin.flush()
        time.sleep(0.1)
    p.stdin.close()
    p.wait(timeout=600)
    reader.join(timeout=30)
    r2 = subprocess.CompletedProcess(p.args, p.returncode, b"".join(seen).decode(), p.stderr.read().decode())
    assert r2.returncode == 0, r2.stderr
    assert f"<stdin>:{bad_line}: cannot read: not UTF-8 text" in r2.stderr, r2.stderr
    assert f"<stdin>:{jump_line}: t = 1000.0" in r2.stderr and "isolated time jump" in r2.stderr
    assert "<stdin>: 2 rows dropped: 1 isolated time jump, 1 not valid UTF-8" in r2.stderr, r2.stderr
    a, b = (json.loads((d / n).read_text()) for n in ("file.json", "stdin.json"))
    assert b.pop("input_dropped") == {"isolated time jump": 1, "not valid UTF-8": 1}
    assert b.pop("isolated_rows") == 1 and "isolated_rows" not in a
    assert any("2 rows dropped" in x for x in b["warnings"]) and any("isolated in time" in x for x in b["warnings"])
    for key in ("parameters", "sigma", "covariance", "filter_parameters", "n_used", "n_pulses", "consistency",
                "identified", "divergences"):
        assert a[key] == b[key], key
    assert b["n_pulses"] == int(np.sum(tape.kind == "pulse"))

    schema = json.loads(SCHEMA.read_text())
    validator = jsonschema.Draft202012Validator(schema, format_checker=jsonschema.FormatChecker())
    streamed = [json.loads(x) for x in r2.stdout.splitlines()]
    for x in streamed:
        validator.validate(x)
    final = [x for x in streamed if not x["provisional"]]
    assert len(final) == a["n_used"] > 1000 and any(x["provisional"] for x in streamed)
    # the azimuth at the line's time against the truth; s0_deg, the epoch's, against the truth's s0
    truth = sim.truth["parameters"]
    z_t = np.array([wrap180(x["state"]["s_deg"] - _truth_azimuth(truth, x["t"])) / x["sigma"]["s_deg"] for x in final])
    z_0 = np.array([wrap180(x["s0_deg"] - truth["s0_deg"]) for x in final])
    assert np.mean(np.abs(z_t) < 3) > 0.95 and abs(z_t[-1]) < 4, z_t[-1]
    assert abs(z_0[-1]) < 4 * a["sigma"]["s0_deg"] and z_0[-1] == pytest.approx(wrap180(a["parameters"]["s0_deg"] - truth["s0_deg"]), abs=1e-9)
    # the mislabelled field is gone: s(t) drifts by sdot t away from s0 (e.g. 264.6 deg at t = 0.002 s)
    assert all("s0_deg" not in x["state"] for x in streamed)
    assert abs(wrap180(final[-1]["state"]["s_deg"] - final[-1]["s0_deg"])) > 1.0


def test_header_only_stdin_says_no_pulses(tmp_path):
    out = tmp_path / "sol.json"
    p = subprocess.run([sys.executable, "-m", "spintrack.filters.cli", "track", "-", "--config", "ats3-scns",
                        "--out", str(out)], input=HEADER, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines()[-1] == "spintrack: error: <stdin>: no pulses read from stdin", p.stderr
    assert not out.exists()


def test_sun_earth_stream_lines_are_valid_and_name_the_azimuth_at_t(tmp_path):
    """``track --stream`` on an Explorer XI tape: every line is valid spintrack-sun-earth-stream/1
    (docs/schemas/sun-earth-stream-line.schema.json), ``state.s_deg`` is the truth's s(t) = s0 + sdot t at the line's
    time within its sigma, and the last line's ``s0_deg`` is the solution's."""
    import jsonschema

    r = _cli("simulate", "explorer11", "--seed", 3, "--sets", 6, "--out", tmp_path / "t.csv", "--truth",
             tmp_path / "truth.json", "--quiet")
    assert r.returncode == 0, r.stderr
    r = _cli("track", tmp_path / "t.csv", "--config", "explorer11", "--out", tmp_path / "trk.json", "--stream")
    assert r.returncode == 0, r.stderr
    schema = json.loads((ROOT / "docs" / "schemas" / "sun-earth-stream-line.schema.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    for x in lines:
        validator.validate(x)
    sol = json.loads((tmp_path / "trk.json").read_text())
    assert len(lines) == sol["n_used"] > 50
    truth = json.loads((tmp_path / "truth.json").read_text())["parameters"]
    z = np.array([wrap180(x["state"]["s_deg"] - truth["s0_deg"] - truth["sdot_deg_s"] * x["t"]) / x["sigma"]["s_deg"]
                  for x in lines])
    assert np.mean(np.abs(z) < 3) > 0.95 and abs(z[-1]) < 3, z[-1]
    assert lines[-1]["s0_deg"] == pytest.approx(sol["parameters"]["s0_deg"], abs=1e-9)
    assert lines[-1]["t"] > 8000 and abs(wrap180(lines[-1]["state"]["s_deg"] - lines[-1]["s0_deg"])) > 1.0
