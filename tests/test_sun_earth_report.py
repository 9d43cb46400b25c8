"""Explorer XI solutions through ``report`` and ``export --aem`` (issue 18, item 3), and the sun-earth
solve summary (issue 18, small things).

One seeded 3-hour record (``explorer11``, 6 data sets) with one spike corrupted (the third of set 2:
its time 30 ms late, 15 sigma, its amplitude x 1.6) so that both of its observations, time and
amplitude, are rejected:

* ``solve`` writes a solution that validates (``read_solution``) and whose summary prints the axis's
  RA/Dec as in the file and lists the corrupted tape row once;
* ``report`` exits 0 with ``residuals.png``, ``sky_track.png`` and ``report.md``; the per-kind RMS it
  recomputes from the tape equals the solver's ``rms_by_kind``; ra/dec are marked derived;
* the AEM (read back by a plain KVN split, not the writer's library) holds at each epoch the spin
  axis of the file's RA/Dec and, as the 3-1-3 rotation Z(alpha+90) X(90-delta) Z(phi) of CCSDS SPIN,
  the telescope axis o(t) = cos s(t) h1 + sin s(t) h2 of Moore's flat spin (h1, h2 the first rows of
  H(xi1, xi2), s = s0 + sdot t), to 1e-7 deg; a precessing solution (xi1dot = 10 deg/day) gives the
  axis H(xi1 + xi1dot t, xi2) row 3 and SPIN_ANGLE_VEL the derivative of that decomposition.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import re

import numpy as np
import pytest

from spintrack.filters.cli.command import main
from spintrack.filters.io.solution import read_solution

CORRUPT_SHIFT_S, CORRUPT_GAIN = 0.030, 1.6


@pytest.fixture(scope="module")
def explorer(tmp_path_factory):
    d = tmp_path_factory.mktemp("sun_earth_report")
    clean, truth = d / "clean.csv", d / "truth.json"
    assert main(["simulate", "explorer11", "--seed", "3", "--sets", "6", "--out", str(clean),
                 "--truth", str(truth)]) == 0
    lines = clean.read_text().splitlines()
    header = [i for i, ln in enumerate(lines) if ln.startswith("set,")][0]
    sun = [i for i in range(header + 1, len(lines)) if lines[i].split(",")[2] == "sun" and lines[i].startswith("2,")]
    target = sun[2]
    sid, t, kind, width, amp = lines[target].split(",")
    lines[target] = ",".join([sid, repr(float(t) + CORRUPT_SHIFT_S), kind, width, repr(CORRUPT_GAIN * float(amp))])
    tape = d / "tape.csv"
    tape.write_text("\n".join(lines) + "\n")
    sol, aem = d / "sol.json", d / "sol.aem"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(["solve", str(tape), "--config", "explorer11", "--out", str(sol), "--aem", str(aem),
                   "--aem-step", "600"])
    assert rc == 0, err.getvalue()
    return {"dir": d, "tape": tape, "truth": truth, "sol": sol, "aem": aem, "summary": err.getvalue(),
            "row": target - header - 1, "doc": json.loads(sol.read_text())}


def _rot3(a):
    c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot1(a):
    c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def _spin_frame(alpha, delta, phi):
    """CCSDS SPIN as a frame rotation: components in the body of an inertial vector."""
    return _rot3(phi) @ _rot1(90.0 - delta) @ _rot3(alpha + 90.0)


def _h_rows(xi1, xi2):
    """H(xi1, xi2)'s rows (Chapter 3 I.A): h1, h2 = k3 x h1, k3."""
    x1, x2 = math.radians(xi1), math.radians(xi2)
    h1 = np.array([math.cos(x2), math.sin(x1) * math.sin(x2), -math.cos(x1) * math.sin(x2)])
    k3 = np.array([math.sin(x2), -math.sin(x1) * math.cos(x2), math.cos(x1) * math.cos(x2)])
    return h1, np.cross(k3, h1), k3


def _read_aem(path):
    """``(seconds after START_TIME, (N, 4) values)`` from the KVN text between DATA_START and DATA_STOP."""
    from datetime import datetime

    text = path.read_text()
    data = text[text.index("DATA_START") + len("DATA_START"):text.index("DATA_STOP")]
    rows = [ln.split() for ln in data.strip().splitlines() if ln.strip() and not ln.startswith("COMMENT")]
    def seconds(text):       # YYYY-MM-DDTHH:MM:SS.fffffffff (any number of digits; 3.10's fromisoformat takes 3 or 6)
        whole, _, frac = text.partition(".")
        return datetime.strptime(whole, "%Y-%m-%dT%H:%M:%S"), float("0." + (frac or "0"))

    parts = [seconds(r[0]) for r in rows]
    t = np.array([(w - parts[0][0]).total_seconds() + (f - parts[0][1]) for w, f in parts])
    return t, np.array([[float(v) for v in r[1:]] for r in rows]), text


def _axis(ra, dec):
    a, d = math.radians(ra), math.radians(dec)
    return np.array([math.cos(d) * math.cos(a), math.cos(d) * math.sin(a), math.sin(d)])


def _angle_deg(u, v):
    return math.degrees(math.atan2(np.linalg.norm(np.cross(u, v)), float(np.dot(u, v))))


def test_solution_validates_and_summary_is_complete(explorer):
    doc = read_solution(explorer["sol"])
    assert doc["model"] == "explorer-spin"
    assert doc["parameters"]["sddot_deg_s2"] == 0.0 and doc["parameters"]["sdddot_deg_s3"] == 0.0
    # the corrupted spike: its time and its amplitude rejected, one tape row
    kinds = sorted(e["kind"] for e in doc["rejected"] if e["row"] == explorer["row"])
    assert kinds == ["sun amplitude", "sun time"], doc["rejected"]
    text = explorer["summary"]
    m = re.search(r"rejected observations: (\d+)(?: on (\d+) tape rows?)? \(tape rows? ([\d, .]+)\)", text)
    assert m, text
    listed = [int(x) for x in m.group(3).replace("...", "").replace(" ", "").strip(",").split(",") if x]
    assert len(listed) == len(set(listed)) and explorer["row"] in listed
    rows = {e["row"] for e in doc["rejected"]}
    assert int(m.group(1)) == len(doc["rejected"]) and int(m.group(2) or m.group(1)) == len(rows) < len(doc["rejected"])
    ra = float(re.search(r"\n  ra_deg +([\d.]+)  ", text).group(1))
    dec = float(re.search(r"\n  dec_deg +(-?[\d.]+)  ", text).group(1))
    assert ra == pytest.approx(doc["parameters"]["ra_deg"], abs=1e-8)
    assert dec == pytest.approx(doc["parameters"]["dec_deg"], abs=1e-8)
    # the long names (earth_field_radius_deg, ...) do not push their values out of the column
    ends = {ln.index(m.group(1)) + len(m.group(1)) for ln in text.splitlines()
            if (m := re.match(r"  \S+ +(-?\d+\.\d{8})  ", ln))}
    assert len(ends) == 1, ends
    assert "earth_field_radius_deg" in text and "nutation_rate_deg_s" in text


def test_report_of_a_sun_earth_solution(explorer):
    out = explorer["dir"] / "plots"
    assert main(["report", str(explorer["sol"]), "--tape", str(explorer["tape"]), "--plots", str(out),
                 "--truth", str(explorer["truth"]), "--quiet"]) == 0
    text = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert sorted(links) == ["residuals.png", "sky_track.png"]
    import matplotlib.image as mpimg

    for link in links:
        img = mpimg.imread(out / link)
        assert img.shape[0] > 300 and img.shape[1] > 400 and float(img[..., :3].std()) > 0.05, link
    doc = explorer["doc"]
    assert re.search(r"\| ra_deg \| [\d.]+ \| [\d.]+ arcsec \(RA x cos dec\), derived from xi1, xi2 \|", text)
    assert re.search(r"\| dec_deg \| [\d.]+ \| [\d.]+ arcsec, derived from xi1, xi2 \|", text)
    # the residuals recomputed from the tape at the file's parameters are those the solver minimised
    if doc["earth_edges"]["stable"] and not (doc["earth_edges"]["grazing"] or doc["earth_edges"]["ambiguous"]):
        for kind, e in doc["rms_by_kind"].items():
            m = re.search(rf"\| {kind} \| (\d+) \| (\d+) \| ([\d.e+-]+) (ms|cosine) \|", text)
            assert m, kind
            assert (int(m.group(1)), int(m.group(2))) == (e["n"], e["n_used"])
            assert float(m.group(3)) == pytest.approx(e["rms"], rel=1e-3)
    assert f"RA {doc['parameters']['ra_deg']:.4f}, Dec {doc['parameters']['dec_deg']:.4f}" in text


def test_aem_holds_the_solutions_axis_and_phase(explorer):
    doc = explorer["doc"]
    p = doc["parameters"]
    t, states, text = _read_aem(explorer["aem"])
    assert "OBJECT_NAME          = EXPLORER 11" in text and "ATTITUDE_TYPE        = SPIN" in text
    t_max = max(float(ln.split(",")[1]) for ln in explorer["tape"].read_text().splitlines()[1:]
                if ln and ln[0].isdigit())
    assert t.size == math.floor(t_max / 600.0) + 1 and np.allclose(np.diff(t), 600.0) and states.shape == (t.size, 4)
    axis = _axis(p["ra_deg"], p["dec_deg"])
    h1, h2, k3 = _h_rows(p["xi1_deg"], p["xi2_deg"])
    for ti, (alpha, delta, phi, rate) in zip(t, states):
        B = _spin_frame(alpha, delta, phi)
        assert _angle_deg(B[2], axis) < 1e-9
        s = math.radians(p["s0_deg"] + p["sdot_deg_s"] * ti)
        assert _angle_deg(B[0], math.cos(s) * h1 + math.sin(s) * h2) < 1e-7
        assert rate == pytest.approx(p["sdot_deg_s"], abs=1e-9)
    # export gives the same samples as solve --aem
    again = explorer["dir"] / "export.aem"
    assert main(["export", str(explorer["sol"]), "--aem", str(again), "--tape", str(explorer["tape"]),
                 "--step", "600"]) == 0
    t2, states2, _ = _read_aem(again)
    assert np.array_equal(t2, t) and np.allclose(states2, states, rtol=0, atol=1e-9)


def test_aem_of_a_precessing_solution(explorer):
    doc = json.loads(json.dumps(explorer["doc"]))
    rate_xi1 = 10.0   # deg/day, as Explorer IV
    doc["model_parameters"]["xi1dot_deg_day"] = rate_xi1
    doc["parameters"]["xi1dot_deg_day"] = rate_xi1
    path = explorer["dir"] / "precessing.json"
    path.write_text(json.dumps(doc))
    aem = explorer["dir"] / "precessing.aem"
    assert main(["export", str(path), "--aem", str(aem), "--duration", "86400", "--step", "3600"]) == 0
    t, states, _ = _read_aem(aem)
    p = doc["model_parameters"]

    def body(ti):
        h1, h2, k3 = _h_rows(p["xi1_deg"] + rate_xi1 * ti / 86400.0, p["xi2_deg"])
        s = math.radians(p["s0_deg"] + p["sdot_deg_s"] * ti)
        return math.cos(s) * h1 + math.sin(s) * h2, k3

    def phi_of(o, k3):
        a = math.atan2(k3[1], k3[0])
        node = np.array([-math.sin(a), math.cos(a), 0.0])
        return math.degrees(math.atan2(float(np.cross(node, o) @ k3), float(node @ o)))

    for ti, (alpha, delta, phi, rate) in zip(t, states):
        o, k3 = body(ti)
        B = _spin_frame(alpha, delta, phi)
        assert _angle_deg(B[2], k3) < 1e-9 and _angle_deg(B[0], o) < 1e-7
        h = 0.5
        d = phi_of(*body(ti + h)) - phi_of(*body(ti - h))
        assert rate == pytest.approx(((d + 180.0) % 360.0 - 180.0) / (2 * h), abs=1e-6)
    # the axis has moved 10 deg/day x cos(xi2) on the sky over the day
    assert _angle_deg(_axis(*states[0, :2]), _axis(*states[-1, :2])) == pytest.approx(
        rate_xi1 * math.cos(math.radians(p["xi2_deg"])), rel=1e-3)


def test_track_solution_reports_and_exports(explorer):
    """The sun-earth filter's solution (``track``, precession free) goes through report and export too:
    the AEM's axis at each sample is row 3 of H(xi1 + xi1dot t, xi2 + xi2dot t) of its model parameters."""
    d = explorer["dir"]
    sol, aem = d / "track.json", d / "track.aem"
    assert main(["track", str(explorer["tape"]), "--config", "explorer11", "--filter", "ekf", "--out", str(sol),
                 "--free", "xi1_deg,xi2_deg,xi1dot_deg_day,xi2dot_deg_day,s0_deg,sdot_deg_s"]) == 0
    out = d / "plots_track"
    assert main(["report", str(sol), "--tape", str(explorer["tape"]), "--plots", str(out), "--quiet"]) == 0
    text = (out / "report.md").read_text()
    assert (out / "residuals.png").is_file() and (out / "sky_track.png").is_file() and "NIS mean" in text
    assert main(["export", str(sol), "--aem", str(aem), "--tape", str(explorer["tape"]), "--step", "1800"]) == 0
    p = json.loads(sol.read_text())["model_parameters"]
    assert p["xi1dot_deg_day"] != 0.0
    t, states, _ = _read_aem(aem)
    for ti, (alpha, delta, phi, rate) in zip(t, states):
        _, _, k3 = _h_rows(p["xi1_deg"] + p["xi1dot_deg_day"] * ti / 86400.0,
                           p["xi2_deg"] + p["xi2dot_deg_day"] * ti / 86400.0)
        assert _angle_deg(_spin_frame(alpha, delta, phi)[2], k3) < 1e-9


def test_report_with_the_wrong_kind_of_configuration_exits_2(explorer, tmp_path, capsys):
    """An explorer-spin solution with a slit-scanner configuration, and a fixed-axis solution with the
    sun-earth one: exit 2 naming the configuration and the reason, no plots directory made."""
    from spintrack.filters.io.solution import minimal_document, write_solution
    from spintrack.models.paths import data_dir

    ats = data_dir() / "sensors" / "ats3-scns.toml"
    plots = tmp_path / "plots"
    capsys.readouterr()
    assert main(["report", str(explorer["sol"]), "--tape", str(explorer["tape"]), "--plots", str(plots),
                 "--config", str(ats)]) == 2
    err = capsys.readouterr().err
    assert f"{ats}: an explorer-spin solution is reported with a [sensor] type = \"sun-earth\"" in err, err
    assert not plots.exists()
    fixed = tmp_path / "fixed.json"
    write_solution(fixed, minimal_document("1961-05-01T00:00:00Z", dict(
        xi1_deg=330.0, xi2_deg=0.1, s0_deg=0.0, sdot_deg_s=60.0, gamma_deg=-11.102, sigma_deg=84.437,
        epsilon_deg=0.199)))
    assert main(["report", str(fixed), "--tape", str(explorer["tape"]), "--plots", str(plots)]) == 2
    err = capsys.readouterr().err
    assert "explorer11.toml: a sun-earth configuration for a 'fixed-axis' solution" in err, err
    assert not plots.exists()
