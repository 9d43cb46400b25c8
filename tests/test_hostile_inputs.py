"""Hostile inputs against the command line (issue 16, "Done when": a hypothesis suite bounded to about a minute).

Generated configurations, solution files and standard-input streams are given to the commands that read
them. Whatever the input, the outcome is one of the documented ones: exit 0 with a valid output; exit 2
with a message naming the file; for ``identify`` exit 1 saying the tape is "not identified"; for ``track``
exit 1 saying tracking never acquired. Never "internal error", never an output left after a non-zero
exit, never an input modified. The references are the exit-status contract of docs/cli.md and the files'
bytes before the call.
"""
from __future__ import annotations

import json
import math
import sys

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from spintrack.filters.cli.command import main
from spintrack.models.paths import data_dir

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

SCOOT = "xi1_deg,xi2_deg,s0_deg,sdot_deg_s,sddot_deg_s2,sigma_deg,epsilon_deg"
SETTINGS = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                       HealthCheck.too_slow])


@pytest.fixture(scope="module")
def pass_files(tmp_path_factory):
    """A short seeded pass (one data set cut to 6 s), its labels-free batch solution: the valid inputs the
    strategies corrupt."""
    from spintrack.filters.io.tape_reader import read_tape

    d = tmp_path_factory.mktemp("hostile")
    assert main(["simulate", "ats3-day269", "--seed", "5", "--sets", "1", "--quiet", "--out", str(d / "full.csv")]) == 0
    lines = (d / "full.csv").read_text().splitlines(keepends=True)
    head = [ln for ln in lines if ln.startswith("#") or ln.startswith("set,")]
    rows = [ln for ln in lines if not (ln.startswith("#") or ln.startswith("set,")) and float(ln.split(",")[1]) < 6.0]
    (d / "tape.csv").write_text("".join(head + rows))
    assert len(read_tape(d / "tape.csv")) == len(rows)
    assert main(["solve", str(d / "tape.csv"), "--config", "ats3-scns", "--out", str(d / "solution.json"),
                 "--quiet"]) == 0
    return d


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def toml_text(doc: dict) -> str:
    """TOML for a two-level document (sections of scalars and lists), as the configurations are."""
    out = []
    for section, items in doc.items():
        out.append(f"[{section}]")
        out.extend(f"{key} = {_toml_value(value)}" for key, value in items.items())
        out.append("")
    return "\n".join(out)


BASE_CONFIG = tomllib.loads((data_dir() / "sensors" / "ats3-scns.toml").read_text())
NUMERIC_KEYS = [(s, k) for s, items in BASE_CONFIG.items() for k, v in items.items()
                if isinstance(v, (int, float)) and not isinstance(v, bool)]
hostile_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-10 ** 400, max_value=10 ** 400),
    st.sampled_from([0, 0.0, -1.0, 1e-300, 1e300, 1e308, -200.0, 30.0]),
    st.text(max_size=8), st.booleans(), st.lists(st.floats(allow_nan=False), max_size=2))


@st.composite
def configurations(draw):
    doc = {s: dict(items) for s, items in BASE_CONFIG.items()}
    for _ in range(draw(st.integers(1, 3))):
        section, key = draw(st.sampled_from(NUMERIC_KEYS))
        action = draw(st.sampled_from(["value", "value", "value", "delete", "unknown"]))
        if action == "value":
            doc[section][key] = draw(hostile_values)
        elif action == "delete":
            doc[section].pop(key, None)
        else:
            doc[section][draw(st.sampled_from(["colour", "sigma", "n"]))] = 1.0
    return toml_text(doc)


def _snapshot(paths):
    return {p: p.read_bytes() for p in paths if p.is_file()}


def _check_outcome(rc, err, outputs, inputs_before, name_in_message, allowed_failure):
    assert "internal error" not in err, err
    for path, data in inputs_before.items():
        assert path.read_bytes() == data, f"{path} was modified"
    if rc == 0:
        return
    assert not [p for p in outputs if p.exists()], f"exit {rc} left {[str(p) for p in outputs if p.exists()]}"
    leftovers = [p for p in outputs[0].parent.iterdir() if p.name.endswith(".tmp")]
    assert not leftovers, leftovers
    if rc == 2:
        assert name_in_message in err, err
    else:
        assert rc == 1 and allowed_failure in err, (rc, err)


@settings(max_examples=14, **SETTINGS)
@given(text=configurations())
def test_generated_configurations(pass_files, tmp_path_factory, text, capsys):
    d = tmp_path_factory.mktemp("cfg")
    cfg, out = d / "cfg.toml", d / "ids.csv"
    cfg.write_text(text)
    before = _snapshot([cfg, pass_files / "tape.csv"])
    rc = main(["identify", str(pass_files / "tape.csv"), "--config", str(cfg), "--out", str(out)])
    err = capsys.readouterr().err
    event(f"exit {rc}")
    _check_outcome(rc, err, [out], before, str(cfg), "not identified")
    if rc == 0:
        assert out.read_text().startswith("source,slit\n")


def _set(doc, path, value):
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


@st.composite
def solution_texts(draw, base: dict):
    doc = json.loads(json.dumps(base))
    kind = draw(st.sampled_from(["value", "value", "delete", "nest", "truncate", "bytes"]))
    paths = [("epoch",), ("format",), ("sigma",), ("parameters",), ("free",), ("rms_residual_us",)] + \
        [("parameters", k) for k in base["parameters"]] + [("sigma", k) for k in base["sigma"]]
    if "covariance" in base:
        paths += [("covariance",), ("covariance", "matrix"), ("covariance", "labels")]
    if kind == "value":
        _set(doc, draw(st.sampled_from(paths)), draw(st.one_of(
            hostile_values, st.just("yesterday"), st.just(12345), st.just([1.0, 2.0]), st.none(),
            st.just({"labels": ["xi1_deg"], "matrix": [[-1.0]]}))))
        return json.dumps(doc, allow_nan=True).encode()
    if kind == "delete":
        path = draw(st.sampled_from(paths))
        node = doc
        for key in path[:-1]:
            node = node[key]
        node.pop(path[-1], None)
        return json.dumps(doc).encode()
    if kind == "nest":
        depth = draw(st.sampled_from([50, 5000, 100_000]))
        return ("[" * depth + "]" * depth).encode()
    text = json.dumps(doc).encode()
    if kind == "truncate":
        return text[: draw(st.integers(0, len(text) - 1))]
    i = draw(st.integers(0, len(text) - 1))
    return text[:i] + b"\xff\xfe" + text[i:]


@settings(max_examples=12, **SETTINGS)
@given(data=st.data())
def test_generated_solution_files(pass_files, tmp_path_factory, data, capsys):
    base = json.loads((pass_files / "solution.json").read_text())
    d = tmp_path_factory.mktemp("sol")
    sol, aem = d / "s.json", d / "s.aem"
    sol.write_bytes(data.draw(solution_texts(base)))
    before = _snapshot([sol])
    rc = main(["export", str(sol), "--aem", str(aem), "--duration", "2", "--step", "0.5"])
    err = capsys.readouterr().err
    event(f"exit {rc}")
    _check_outcome(rc, err, [aem], before, str(sol), "\0never")
    if rc == 0:
        text = aem.read_text()
        assert "nan" not in text.lower() and "inf" not in text.lower().replace("info", ""), text[:400]


@st.composite
def streams(draw, lines: list):
    """The pass's rows with bad lines, undecodable bytes, isolated time jumps, gaps and bursts."""
    head = [ln for ln in lines if ln.startswith(b"#") or ln.startswith(b"set,")]
    rows = [ln for ln in lines if ln not in head]
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(rows)))
        kind = draw(st.sampled_from(["garbage", "bytes", "jump", "gap", "burst", "blank"]))
        if kind == "garbage":
            rows.insert(i, draw(st.binary(max_size=30)).replace(b"\n", b"") + b"\n")
        elif kind == "bytes":
            rows.insert(i, b"1,\xff\xfe,pulse,0.0002,\n")
        elif kind == "jump":
            rows.insert(i, b"1," + str(draw(st.sampled_from([1e3, 1e5, 1e7, -5.0]))).encode() + b",pulse,0.0002,\n")
        elif kind == "gap":
            rows = rows[:i] + rows[min(len(rows), i + draw(st.integers(1, 200))):]
        elif kind == "burst":
            t0 = float(rows[min(i, len(rows) - 1)].split(b",")[1]) if rows else 0.0
            rows[i:i] = [f"1,{t0 + k * 1e-4:.6f},pulse,0.0002,\n".encode() for k in range(draw(st.integers(5, 80)))]
        else:
            rows.insert(i, b"\n")
    if draw(st.booleans()):
        rows = rows[: draw(st.integers(0, len(rows)))]
    return b"".join(head + rows)


@settings(max_examples=10, **SETTINGS)
@given(data=st.data())
def test_generated_standard_input_streams(pass_files, tmp_path_factory, data, capsys, monkeypatch):
    lines = (pass_files / "tape.csv").read_bytes().splitlines(keepends=True)
    d = tmp_path_factory.mktemp("stream")
    feed, out = d / "feed.csv", d / "track.json"
    feed.write_bytes(data.draw(streams(lines)))
    with feed.open("rb") as handle:
        monkeypatch.setattr(sys, "stdin", handle)
        rc = main(["track", "-", "--config", "ats3-scns", "--free", SCOOT, "--out", str(out)])
    err = capsys.readouterr().err
    event(f"exit {rc}")
    _check_outcome(rc, err, [out], {}, "<stdin>", "never acquired")
    if rc == 0:
        doc = json.loads(out.read_text())
        assert doc["format"] == "spintrack-solution/1" and all(math.isfinite(v) for v in doc["parameters"].values())
