"""``spintrack navigate`` without ``--truth``: Moon labels and per-set attitudes from the tapes (issue 6).

A two-night arc (25-26 Sept 1968, data sets every 900 s) written by
``simulate-nav --stars`` (stars, noise pulses and the Moon on each tape).
References: the simulation truth's row labels, and the orbit that
``navigate --truth`` fits to the same transit times with the true labels
and attitudes.
"""
import json

import numpy as np
import pytest

from spintrack.filters.cli.command import main


@pytest.fixture(scope="module")
def arc(tmp_path_factory):
    out = tmp_path_factory.mktemp("nav")
    assert main(["simulate-nav", "--seed", "3", "--out", str(out), "--stars", "--days", "2",
                 "--interval", "900", "--quiet"]) == 0
    tapes = sorted(str(p) for p in out.glob("moon-*.csv"))
    truths = [t.replace(".csv", ".truth.json") for t in tapes]
    cfg = str(out / "nav-config.toml")
    stars, truth = str(out / "orbit-stars.json"), str(out / "orbit-truth.json")
    assert main(["navigate", *tapes, "--config", cfg, "--out", stars, "--quiet"]) == 0
    assert main(["navigate", *tapes, "--config", cfg, "--out", truth, "--truth", *truths, "--quiet"]) == 0
    return out, tapes, truths, cfg, json.load(open(stars)), json.load(open(truth))


def test_identification_labels_the_moon_egresses(arc):
    """Without --truth the identification finds the truth's Moon egresses (>= 95 % of them) and labels
    no other pulse as the Moon."""
    _, tapes, truths, _, doc, _ = arc
    assert doc["labels_from"] == "identification" and doc["attitude_from"].startswith("stars")
    for pt, tpath in zip(doc["per_tape"], truths):
        rows = json.load(open(tpath))["rows"]
        n_true = sum(1 for r in rows if r["source"] == "Moon")
        assert pt["identification"] == "identified", pt
        assert all(s["status"] == "solved" for s in pt["sets"]), pt["sets"]
        assert 0.95 * n_true <= pt["n_moon"] <= n_true, f"{pt['tape']}: {pt['n_moon']} of {n_true} Moon egresses"


def test_orbit_without_truth_agrees_with_truth_labels(arc):
    """Both converge; the position at the epoch from star attitudes agrees with the one from the true
    attitudes within 3 x the quadrature sum of their scaled sigmas (the two fits share the timing noise,
    so this bounds the effect of the per-set attitude errors, which the a-priori covariance omits), and
    the RMS residual grows by no more than the attitude errors can explain (< 1.5 x)."""
    *_, stars, truth = arc
    assert stars["converged"] and truth["converged"], (stars["reason"], truth["reason"])
    r_s, r_t = np.array(stars["state"]["r_km"]), np.array(truth["state"]["r_km"])
    P_s = np.array(stars["covariance"])[:3, :3] * stars["variance_factor"]
    P_t = np.array(truth["covariance"])[:3, :3] * truth["variance_factor"]
    tol = 3.0 * np.sqrt(np.diag(P_s) + np.diag(P_t))
    d = r_s - r_t
    assert np.all(np.abs(d) < tol), f"position difference {d.round(1)} km, tolerance {tol.round(1)} km"
    assert stars["n_used"] >= 0.95 * truth["n_used"], (stars["n_used"], truth["n_used"])
    assert stars["rms_residual_us"] < 1.5 * truth["rms_residual_us"], (stars["rms_residual_us"],
                                                                       truth["rms_residual_us"])


def test_bad_tape_exits_2_with_file_and_line(tmp_path, capsys):
    """A tape row whose time is not a number: exit 2, 'file:line' on standard error, no output written."""
    from spintrack.filters.cli.navigate import NAV_CONFIG
    from spintrack.models.orbit.simulate_nav import SLIT_DAY270

    cfg = tmp_path / "nav-config.toml"
    cfg.write_text(NAV_CONFIG.format(sigma_us=30.0, **SLIT_DAY270))
    bad = tmp_path / "bad.csv"
    lines = ["# format: spintrack-tape/1", "# epoch: 1968-09-25T00:00:00Z", "set,t,kind,width,amplitude",
             "1,10548.05579,pulse,0.000184,", "1,not-a-time,pulse,0.001,", "1,10548.07502,pulse,0.000203,"]
    bad.write_text("\n".join(lines) + "\n")
    rc = main(["navigate", str(bad), "--config", str(cfg), "--out", str(tmp_path / "o.json"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"{bad}:5" in err, err
    assert not (tmp_path / "o.json").exists()


def test_probe_tape_is_refused_clearly(tmp_path, capsys):
    """A probe tape (``simulate-nav --scenario probe``) given to ``navigate``: exit 2, the message names the
    tape and says that navigate does not read probe tapes (it said 'no spin period' from the identification
    before; issue 18, small things); no orbit file is written and the tape is unchanged."""
    out = tmp_path / "probe"
    assert main(["simulate-nav", "--scenario", "probe", "--table", "4-V", "--seed", "1", "--out", str(out),
                 "--interval", "600", "--quiet"]) == 0
    (tape,) = sorted(out.glob("probe-*.csv"))
    truth = str(tape).replace(".csv", ".truth.json")
    before = tape.read_bytes()
    capsys.readouterr()
    for extra in ([], ["--truth", truth]):
        orbit = tmp_path / "orbit.json"
        assert main(["navigate", str(tape), "--config", "ats3-scns", "--out", str(orbit), *extra]) == 2
        err = capsys.readouterr().err
        assert f"{tape}: a probe tape" in err and "does not read probe tapes" in err, err
        assert "spin period" not in err
        assert not orbit.exists() and tape.read_bytes() == before


def test_orbit_files_round_trip_through_the_typed_reader(arc):
    """issue 17: ``OrbitSolution.from_json(text).to_text()`` is the file ``navigate`` wrote, byte for byte,
    and its state and covariance are the file's ``values`` and ``covariance`` in the six state names."""
    from spintrack.filters.io.orbit_solution import STATE_NAMES, OrbitSolution

    out = arc[0]
    for name in ("orbit-stars.json", "orbit-truth.json"):
        text = (out / name).read_text()
        orbit = OrbitSolution.from_json(text, path=out / name)
        assert orbit.to_text() == text, name
        doc = json.loads(text)
        idx = [doc["parameters"].index(k) for k in STATE_NAMES]
        assert orbit.state_vector().tolist() == [doc["values"][i] for i in idx]
        assert orbit.state_vector()[:3].tolist() == doc["state"]["r_km"]
        assert np.array_equal(orbit.state_covariance(), np.array(doc["covariance"])[np.ix_(idx, idx)])


def test_orbit_files_carry_the_egress_residuals(arc):
    """issue 18: navigate's optional ``egress_residuals`` block: one entry per used Moon egress, each pointing
    at a tape row the truth labels a Moon pulse on the same slit; its RMS is the file's rms_residual_us and
    its chi-square over the degrees of freedom (n - 6) is the file's variance_factor."""
    _, tapes, truths, _, stars, truth = arc
    for doc in (stars, truth):
        res = doc["egress_residuals"]
        r = np.array(res["residual_us"])
        assert r.size == doc["n_used"] == len(res["slit"]) == len(res["row"])
        assert np.sqrt(np.mean(r ** 2)) == pytest.approx(doc["rms_residual_us"], rel=1e-12)
        s2 = np.sum((r / res["sigma_us"]) ** 2) / (r.size - 6)
        cut = doc["report"]["moon_outliers"]
        if cut["n_rejected"] == 0:
            assert s2 == pytest.approx(doc["variance_factor"], rel=1e-9)
        else:   # issue 15: the kept residuals are a normal truncated at the threshold, of variance v c(T / sqrt v)
            from scipy.stats import truncnorm

            v, k = doc["variance_factor"], cut["threshold_us"] / res["sigma_us"] / np.sqrt(doc["variance_factor"])
            assert v * truncnorm(-k, k).var() == pytest.approx(s2, rel=1e-9)
        rows = [json.load(open(t))["rows"] for t in truths]
        for k, i, s, d in zip(res["tape"], res["row"], res["slit"], res["day"]):
            assert rows[k][i]["source"] == "Moon" and rows[k][i]["slit"] == s, (k, i)
            assert tapes[k].endswith(f"moon-{d}.csv")
        assert 0.0 <= min(res["tau_tdb_s"]) and max(res["tau_tdb_s"]) == pytest.approx(doc["arc_tdb_s"][1])
