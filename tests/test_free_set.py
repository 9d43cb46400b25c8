"""Defaults that work (issue 14 item 3): `solve` with the configuration's free set widens it to SCOOT's when
the variance factor shows a misfit. References: the chi-square and F distributions (analytic cases) and the
truth of a seeded simulation whose slit angles are not the configuration's nominal ones (as in 1968)."""
from __future__ import annotations

import json
import math

import pytest

from spintrack.filters.cli.command import main
from spintrack.filters.estimation.free_set import f_test_probability, misfit_probability, widened
from spintrack.models.paths import data_dir


def test_misfit_and_f_test_probabilities():
    # chi-square(2) survival is exp(-x/2): a variance factor v over 2 dof has p = exp(-v)
    assert misfit_probability(3.0, 2) == pytest.approx(math.exp(-3.0), rel=1e-12)
    # F(1, inf) is chi-square(1): with a huge dof_b the F-test of one added unknown is the chi-square(1) tail
    from scipy.stats import chi2
    assert f_test_probability(1e7 + 4.0, 10_000_001, 1e7, 10_000_000) == pytest.approx(chi2.sf(4.0, 1), rel=1e-3)
    assert f_test_probability(100.0, 10, 100.0, 10) == 1.0          # no added unknowns: no evidence
    assert widened(("xi1_deg", "sigma_deg")) == ("xi1_deg", "sigma_deg", "sddot_deg_s2", "epsilon_deg")


@pytest.fixture(scope="module")
def tape(tmp_path_factory):
    d = tmp_path_factory.mktemp("freeset")
    assert main(["simulate", "ats3-day269", "--seed", "1", "--sets", "2", "--quiet", "--out", str(d / "t.csv"),
                 "--truth", str(d / "truth.json")]) == 0
    return d


def _sigmas_off(doc, truth):
    out = {}
    for key in doc["free"]:
        d = doc["parameters"][key] - truth[key]
        d = (d + 180.0) % 360.0 - 180.0 if key == "s0_deg" else d
        out[key] = d / doc["sigma"][key]
    return out


def test_default_solve_frees_the_slit_angles_when_they_do_not_fit(tape, capsys):
    """The configuration's nominal slit angles are 0.23 and 0.18 deg off this simulation's: SCAT's four
    unknowns leave a variance factor of ~6.9 and s0 30 sigma off. The default solve frees SCOOT's set, says so
    in one line, and every parameter is within 4 sigma of the truth."""
    assert main(["solve", str(tape / "t.csv"), "--config", "ats3-scns", "--out", str(tape / "s.json")]) == 0
    err = capsys.readouterr().err
    doc = json.loads((tape / "s.json").read_text())
    truth = json.loads((tape / "truth.json").read_text())["parameters"]
    assert doc["free"] == ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]
    off = _sigmas_off(doc, truth)
    assert max(abs(v) for v in off.values()) < 4.0, off
    notes = [w for w in doc["warnings"] if "freed sddot_deg_s2, sigma_deg, epsilon_deg" in w]
    assert len(notes) == 1 and "\n" not in notes[0] and notes[0] in err
    assert 0.8 < doc["variance_factor"] < 1.2


def test_an_explicit_free_set_is_kept(tape):
    assert main(["solve", str(tape / "t.csv"), "--config", "ats3-scns", "--free", "xi1_deg,xi2_deg,s0_deg,sdot_deg_s",
                 "--quiet", "--out", str(tape / "s4.json")]) == 0
    doc = json.loads((tape / "s4.json").read_text())
    assert doc["free"] == ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"] and doc["variance_factor"] > 3.0


def test_a_configuration_that_fits_is_not_widened(tape):
    """The same tape with the true slit angles and spin acceleration fixed in the configuration: the four
    unknowns fit (variance factor near 1) and stay four."""
    truth = json.loads((tape / "truth.json").read_text())["parameters"]
    text = (data_dir() / "sensors" / "ats3-scns.toml").read_text()
    text = text.replace("sigma_deg = 84.437", f"sigma_deg = {truth['sigma_deg']!r}")
    text = text.replace("epsilon_deg = 0.199", f"epsilon_deg = {truth['epsilon_deg']!r}")
    text = text.replace("gamma_deg = -11.102", f"gamma_deg = {truth['gamma_deg']!r}")
    text = text.replace('free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]',
                        'free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2"]')
    (tape / "true.toml").write_text(text)
    assert main(["solve", str(tape / "t.csv"), "--config", str(tape / "true.toml"), "--quiet",
                 "--out", str(tape / "st.json")]) == 0
    doc = json.loads((tape / "st.json").read_text())
    assert doc["free"] == ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2"]
    assert not any("freed" in w for w in doc["warnings"]) and doc["variance_factor"] < 1.2
