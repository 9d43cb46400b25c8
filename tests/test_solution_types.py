"""Typed solutions (issue 17) and solution files that are not trusted (issue 16, item 5).

* Round trip: ``AttitudeSolution.from_json(text).to_text()`` is the file, byte for byte, for the
  documents the real solvers write on simulated tapes (batch, joint, per set; the sun-earth batch of
  Explorer XI). The orbit's round trip on ``spintrack navigate`` output is in test_navigate_cli.py.
* Each finding of item 5 through the command line (``spintrack report`` and ``spintrack export
  --aem``): exit 2, the message names the file, the key and the reason, the solution file is
  unchanged and no output is left; and through the API: ``InputError`` with the same reason.
* A NaN never reaches an AEM.
"""
import json

import pytest

from spintrack.filters.cli.command import main
from spintrack.models.paths import data_dir

SCNS = str(data_dir() / "sensors" / "ats3-scns.toml")


@pytest.fixture(scope="module")
def pass_(tmp_path_factory):
    """One simulated Day 269 data set (seed 4), its truth and the batch solution with truth labels."""
    d = tmp_path_factory.mktemp("soltypes")
    tape, truth, sol = d / "t.csv", d / "t.json", d / "batch.json"
    assert main(["simulate", "ats3-day269", "--seed", "4", "--sets", "2", "--quiet", "--out", str(tape),
                 "--truth", str(truth)]) == 0
    assert main(["solve", str(tape), "--config", SCNS, "--truth", str(truth), "--out", str(sol), "--quiet",
                 "--free", "xi1_deg,xi2_deg,s0_deg,sdot_deg_s"]) == 0
    return d, tape, truth, sol


def _roundtrip(path):
    from spintrack.filters.io.solution import AttitudeSolution

    text = path.read_text()
    sol = AttitudeSolution.from_json(text, path=path)
    assert sol.to_text() == text, f"{path.name}: to_text() differs from the file"
    assert sol.to_json() == json.loads(text)
    assert AttitudeSolution.from_json(sol.to_json(), path=path) == sol
    assert AttitudeSolution.read(path) == sol
    return sol


def test_batch_joint_per_set_round_trip(pass_):
    d, tape, truth, sol = pass_
    one = _roundtrip(sol)
    assert one.free == ("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s") and one.covariance.labels == one.free
    assert one.parameters["xi1_deg"] == json.loads(sol.read_text())["parameters"]["xi1_deg"]
    precessional = ["--model", "precessional", "--free",
                    "xi1_deg,xi2_deg,theta_deg,psi0_deg,psidot_deg_s,phi0_deg,phidot_deg_s"]
    for name, opts, extension in (("joint", ["--joint"], "set_terms"), ("per-set", ["--per-set"], "sets"),
                                  ("precessional", precessional, "model_parameters")):
        out = d / f"{name}.json"
        assert main(["solve", str(tape), "--config", SCNS, "--truth", str(truth), "--out", str(out), *opts,
                     "--quiet"]) == 0
        sol2 = _roundtrip(out)
        assert extension in sol2.extensions, name


def test_sun_earth_solution_round_trip(tmp_path):
    """The Explorer XI batch solution carries every key of section 4 (issue 16 item 5: it lacked the
    spin accelerations and slit angles, so report and export refused it) and reads back to the file."""
    cfg = str(data_dir() / "sensors" / "explorer11.toml")
    tape, out = tmp_path / "e.csv", tmp_path / "e.json"
    assert main(["simulate", "explorer11", "--seed", "3", "--sets", "2", "--quiet", "--out", str(tape)]) == 0
    assert main(["solve", str(tape), "--config", cfg, "--out", str(out), "--free", "xi1_deg,xi2_deg,s0_deg,sdot_deg_s",
                 "--quiet"]) == 0
    sol = _roundtrip(out)
    assert sol.model == "explorer-spin"
    assert sol.parameters["sddot_deg_s2"] == 0.0 and sol.parameters["gamma_deg"] == -11.102


# ------------------------------------------------------------------ item 5, one case at a time
def _set(doc, dotted, value):
    *head, last = dotted.split(".")
    for k in head:
        doc = doc[k]
    doc[last] = value


NESTED = "[" * 100_000 + "]" * 100_000

BAD = {   # name: (how the file is spoiled, the key named in the message, the reason's words)
    "epoch yesterday": (("epoch", "yesterday"), "epoch", "is not ISO 8601 UTC"),
    "epoch a number": (("epoch", 12345), "epoch", "must be an ISO 8601 UTC string"),
    "sigma a list": (("sigma", [0.001, 0.002]), "sigma", "must be an object"),
    "covariance a list": (("covariance", [[1.0, 0.0], [0.0, 1.0]]), "covariance", "must be an object"),
    "covariance not PSD": ("not psd", "covariance.matrix", "is not positive semi-definite"),
    "covariance not square": ("not square", "covariance.matrix", "must be a square 4 x 4"),
    "covariance not symmetric": ("not symmetric", "covariance.matrix", "is not symmetric"),
    "nested brackets": (("identified", "NESTED"), None, "nested too deeply"),
    "nested 40 deep": (("x_extension", "DEEP"), None, "nested 41 levels deep (at most 32 are read)"),
    "sdot 1e308": (("parameters.sdot_deg_s", 1e308), "parameters.sdot_deg_s", "must be a finite number in [-100000, 100000]"),
    "xi1 NaN": (("parameters.xi1_deg", "NaN"), "parameters.xi1_deg", "must be a finite number"),
    "dec beyond the pole": (("parameters.dec_deg", 91.0), "parameters.dec_deg", "in [-90, 90]"),
    "sigma negative": (("sigma.xi1_deg", -1e-3), "sigma.xi1_deg", ">= 0"),
    "sigma of a fixed parameter": (("sigma.gamma_deg", 1e-3), "sigma.gamma_deg", "not a free parameter"),
    "rms a string": (("rms_residual_us", "29"), "rms_residual_us", "must be a finite number"),
    "free names no parameter": (("free", ["xi1_deg", "warp_deg"]), "free", "warp_deg not in parameters"),
    "skipped a list": (("skipped", ["Moon"]), "skipped", "must be an object"),
}


def _spoil(src, dst, case):
    change, key, reason = BAD[case]
    doc = json.loads(src.read_text())
    raw = {"NESTED": NESTED, "DEEP": "[" * 40 + "]" * 40, "NaN": "NaN"}     # JSON text json.dumps cannot make
    marker = change[1] if isinstance(change, tuple) and isinstance(change[1], str) and change[1] in raw else None
    if change == "not psd":
        m = doc["covariance"]["matrix"]
        m[0][1] = m[1][0] = 2.0 * (m[0][0] * m[1][1]) ** 0.5       # a correlation of 2
    elif change == "not square":
        doc["covariance"]["matrix"] = doc["covariance"]["matrix"][:3]
    elif change == "not symmetric":
        m = doc["covariance"]["matrix"]
        m[0][1] = m[1][0] + 0.5 * (m[0][0] * m[1][1]) ** 0.5     # scaled asymmetry 0.5
    else:
        _set(doc, change[0], "@@" if marker else change[1])
    text = json.dumps(doc, indent=1)
    if marker:
        text = text.replace('"@@"', raw[marker])
    dst.write_text(text)
    return key, reason


def _assert_refused(capsys, bad, key, reason, before):
    err = capsys.readouterr().err
    assert str(bad) in err and reason in err, err[-400:]
    if key:
        assert f"{key} " in err or f"{key}:" in err, err[-400:]
    assert "internal error" not in err
    assert bad.read_bytes() == before


@pytest.mark.parametrize("case", sorted(BAD))
def test_report_refuses_the_solution(case, pass_, tmp_path, capsys):
    _, tape, _, sol = pass_
    bad = tmp_path / "bad.json"
    key, reason = _spoil(sol, bad, case)
    before = bad.read_bytes()
    plots = tmp_path / "plots"
    rc = main(["report", str(bad), "--tape", str(tape), "--plots", str(plots), "--no-filter-rerun", "--quiet"])
    assert rc == 2
    _assert_refused(capsys, bad, key, reason, before)
    assert not plots.exists()


@pytest.mark.parametrize("case", sorted(BAD))
def test_export_refuses_the_solution(case, pass_, tmp_path, capsys):
    _, _, _, sol = pass_
    bad = tmp_path / "bad.json"
    key, reason = _spoil(sol, bad, case)
    before = bad.read_bytes()
    aem, cov = tmp_path / "s.aem", tmp_path / "s.cov.json"
    rc = main(["export", str(bad), "--aem", str(aem), "--covariance", str(cov), "--duration", "10"])
    assert rc == 2
    _assert_refused(capsys, bad, key, reason, before)
    assert not aem.exists() and not cov.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]


@pytest.mark.parametrize("case", sorted(BAD))
def test_api_refuses_the_solution(case, pass_, tmp_path):
    from spintrack.filters.io.solution import AttitudeSolution, read_solution
    from spintrack.models.errors import InputError

    _, _, _, sol = pass_
    bad = tmp_path / "bad.json"
    key, reason = _spoil(sol, bad, case)
    for call in (lambda: read_solution(bad), lambda: AttitudeSolution.from_json(bad.read_text(), path=bad)):
        with pytest.raises(InputError) as exc:
            call()
        assert exc.value.path == str(bad) and reason in exc.value.reason, exc.value
        if key:
            assert exc.value.reason.startswith(key), exc.value.reason


def test_report_of_a_solution_without_rms(pass_, tmp_path, capsys):
    """``rms_residual_us`` may be null (formats.md; the sun-earth writer's value when it is not finite): the
    report says nan for the file's RMS and recomputes its own (it failed with an internal error)."""
    import re

    _, tape, truth, sol = pass_
    doc = json.loads(sol.read_text())
    rms_solver, doc["rms_residual_us"] = doc["rms_residual_us"], None
    (tmp_path / "s.json").write_text(json.dumps(doc))
    plots = tmp_path / "plots"
    assert main(["report", str(tmp_path / "s.json"), "--tape", str(tape), "--truth", str(truth), "--plots", str(plots),
                 "--quiet"]) == 0, capsys.readouterr().err
    md = (plots / "report.md").read_text()
    found = re.search(r"recomputed RMS residual ([0-9.]+) µs \(file: nan µs\)", md)
    assert found, md[:2000]
    assert abs(float(found.group(1)) - rms_solver) < 0.05 + 1e-3 * rms_solver, (found.group(0), rms_solver)


def test_unknown_keys_are_kept(pass_):
    """Extensions pass through: a key no reader knows is read and written back unchanged."""
    from spintrack.filters.io.solution import AttitudeSolution

    doc = json.loads(pass_[3].read_text())
    doc["x_mission"] = {"station": "Rosman", "pass": [1, 2, 3]}
    sol = AttitudeSolution.from_json(doc)
    assert sol.extensions["x_mission"] == doc["x_mission"] and sol.to_json() == doc


def test_no_nan_reaches_an_aem(pass_, tmp_path, capsys):
    """A finite solution sampled where its spin angle overflows (--start 1e300 s) is refused, exit 2, no
    AEM; today's file at a sane span gives a finite AEM (the control)."""
    import numpy as np

    from spintrack.filters.io import ccsds

    sol = pass_[3]
    aem = tmp_path / "far.aem"
    assert main(["export", str(sol), "--aem", str(aem), "--start", "1e300", "--duration", "2"]) == 2
    err = capsys.readouterr().err
    # refused by the sampling cap (100 years either side of the epoch) before the angle is computed, or by
    # the finiteness check of the sampled spin angle: exit 2 and no AEM either way
    assert (str(sol) in err and "not finite" in err or "the cap is" in err) and not aem.exists(), err
    ok = tmp_path / "ok.aem"
    assert main(["export", str(sol), "--aem", str(ok), "--duration", "20", "--step", "2"]) == 0
    epochs, states = ccsds.read_aem(ok)
    assert len(epochs) == 11 and np.all(np.isfinite(states))
    assert "nan" not in ok.read_text().lower()


# ------------------------------------------------------------------ spintrack-orbit/1
def _orbit():
    eye = [[1.0 if i == j else 0.0 for j in range(6)] for i in range(6)]
    return {"format": "spintrack-orbit/1", "epoch": "1968-09-25T00:00:00Z", "time_scale": "TDB", "frame": "GCRS",
            "parameters": ["x_km", "y_km", "z_km", "vx_km_s", "vy_km_s", "vz_km_s"],
            "values": [30964.4, -28608.0, 152.1, 2.0872, 2.2585, 0.0029], "covariance": eye,
            "variance_factor": 0.98, "n_used": 1715, "rms_residual_us": 4.94, "force_model": "test"}


ORBIT_BAD = {
    "epoch yesterday": (("epoch", "yesterday"), "epoch", "is not ISO 8601 UTC"),
    "epoch a number": (("epoch", 12345), "epoch", "must be an ISO 8601 UTC string"),
    "covariance not PSD": (("covariance", "not psd"), "covariance", "is not positive semi-definite"),
    "covariance an object": (("covariance", {"x_km": 1.0}), "covariance", "must be an array"),
    "value 1e308": (("values", [1e308, 0, 0, 0, 0, 0]), "values", "km from the geocentre"),
    "value NaN": (("values", "NaN"), "values[0]", "must be a finite number"),
    "time scale UTC": (("time_scale", "UTC"), "time_scale", "must be one of TDB"),
    "nested brackets": (("force_model", "NESTED"), None, "nested too deeply"),
}


@pytest.mark.parametrize("case", sorted(ORBIT_BAD))
def test_export_refuses_the_orbit(case, tmp_path, capsys):
    (k, v), key, reason = ORBIT_BAD[case]
    doc = _orbit()
    if v == "not psd":
        doc["covariance"][0][1] = doc["covariance"][1][0] = 3.0
        v = doc["covariance"]
    doc[k] = "@@" if v in ("NESTED", "NaN") else v
    text = json.dumps(doc).replace('"@@"', NESTED if v == "NESTED" else "[NaN, 0, 0, 0, 0, 0]")
    bad = tmp_path / "orbit.json"
    bad.write_text(text)
    rc = main(["export", str(bad), "--oem", str(tmp_path / "o.oem"), "--opm", str(tmp_path / "o.opm")])
    assert rc == 2
    _assert_refused(capsys, bad, key, reason, text.encode())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["orbit.json"]
    from spintrack.filters.io.orbit_solution import read_orbit
    from spintrack.models.errors import InputError

    with pytest.raises(InputError) as exc:
        read_orbit(bad)
    assert exc.value.path == str(bad) and reason in exc.value.reason


def test_orbit_round_trip_and_state():
    from spintrack.filters.io.orbit_solution import OrbitSolution

    doc = _orbit()
    orbit = OrbitSolution.from_json(json.dumps(doc), path="o.json")
    assert orbit.to_json() == doc and list(orbit.to_json()) == list(doc)
    assert orbit.state_vector().tolist() == doc["values"]
    assert orbit.state_covariance().tolist() == doc["covariance"]
