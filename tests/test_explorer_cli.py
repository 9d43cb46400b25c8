"""Explorer XI end to end through the same commands as ATS-III (issue 7):
``spintrack simulate explorer11`` -> ``solve`` -> ``track``, checked against the simulation truth.

One seeded 6-hour record (12 data sets of 5 rotations, 1 deg/day precession, relative amplitude
noise, soft terminator edges). Tolerances: the epoch axis within 4 sigma of the truth (a 2-D
error over its reported 1-sigma circle: P(> 4 sigma) ~ 3e-4), the filter's NIS mean inside its
two-sided 99.9 % bound (scipy.stats.chi2).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import chi2

from spintrack.filters.cli.command import main
from spintrack.models.frames import angular_separation_deg, ra_dec_to_axis
from spintrack.models.paths import data_dir

CONFIG = str(data_dir() / "sensors" / "explorer11.toml")
FREE = "xi1_deg,xi2_deg,xi1dot_deg_day,xi2dot_deg_day,s0_deg,sdot_deg_s"


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    d = tmp_path_factory.mktemp("explorer")
    tape, truth = d / "tape.csv", d / "truth.json"
    assert main(["simulate", "explorer11", "--seed", "3", "--sets", "12", "--out", str(tape),
                 "--truth", str(truth)]) == 0
    return d, tape, json.loads(truth.read_text())


def _axis_error_sigma(doc, truth):
    p, s, t = doc["parameters"], doc["sigma"], truth["parameters"]
    err = float(angular_separation_deg(ra_dec_to_axis(p["ra_deg"], p["dec_deg"]),
                                       ra_dec_to_axis(t["ra_deg"], t["dec_deg"])))
    sig = float(np.hypot(s["xi1_deg"] * np.cos(np.radians(t["xi2_deg"])), s["xi2_deg"]))
    return err, sig


def test_solve_recovers_the_precessing_axis(record):
    d, tape, truth = record
    out = d / "solve.json"
    assert main(["solve", str(tape), "--config", CONFIG, "--out", str(out), "--free", FREE, "--quiet"]) == 0
    doc = json.loads(out.read_text())
    assert doc["model"] == "explorer-spin" and doc["format"] == "spintrack-solution/1"
    err, sig = _axis_error_sigma(doc, truth)
    assert err < 4.0 * sig, f"batch axis error {err:.4f} deg, sigma {sig:.4f} deg"
    # the precession rate (1 deg/day toward increasing xi1) within 4 sigma
    rate, rate_sig = doc["parameters"]["xi1dot_deg_day"], doc["sigma"]["xi1dot_deg_day"]
    assert abs(rate - truth["parameters"]["xi1dot_deg_day"]) < 4.0 * rate_sig, (rate, rate_sig)


def test_track_follows_it_consistently(record):
    d, tape, truth = record
    out = d / "track.json"
    assert main(["track", str(tape), "--config", CONFIG, "--filter", "ekf", "--out", str(out),
                 "--truth", str(d / "truth.json")]) == 0
    doc = json.loads(out.read_text())
    assert doc["method"] == "ekf" and doc["model"] == "explorer-spin"
    err, sig = _axis_error_sigma(doc, truth)
    assert err < 4.0 * sig, f"filter axis error {err:.4f} deg, sigma {sig:.4f} deg"
    c = doc["consistency"]
    n = c["nis_count"]
    lo, hi = chi2.ppf([0.0005, 0.9995], n) / n
    assert lo <= c["nis_mean"] <= hi, (c["nis_mean"], lo, hi, n)


@pytest.mark.parametrize("roll_deg", [0.0, 1.0])
def test_residual_roll_confirmed_or_rejected_by_the_data(roll_deg):
    """Moore's optional residual roll (about the telescope axis) as a free parameter: on a record
    without roll the estimate is consistent with zero (within 3 sigma), on one with a 1 deg roll it
    is recovered within 3 sigma and detected (|estimate| > 3 sigma). Seed 4 is also a record whose
    first rotations vote for the reflected axis: the rival axes' base fits pick the true one."""
    import dataclasses

    from spintrack.filters.explorer import observations as seo
    from spintrack.filters.io.config import load_config
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.filters.io.tape import Tape
    from spintrack.models.simulator_explorer import simulate_explorer

    sc = dataclasses.replace(load_scenario("explorer11"), n_sets=12, roll_deg=roll_deg)
    sim = simulate_explorer(sc, 4)
    tape = Tape(epoch=sc.epoch, metadata={"format": "spintrack-tape/1", "epoch": sc.epoch}, set_id=sim.set_id,
                t=sim.t, kind=sim.kind, width=sim.width, amplitude=sim.amplitude)
    config = load_config(CONFIG)
    data = seo.read_sun_earth_tape(tape, config)
    free = FREE.split(",") + ["roll_deg"]
    sol = seo.solve_tape(data, config, None, free).solution
    est, sig = sol.parameters["roll_deg"], sol.sigma["roll_deg"]
    assert sol.converged and abs(est - roll_deg) < 3.0 * sig, (est, sig)
    if roll_deg:
        assert abs(est) > 3.0 * sig, (est, sig)
    truth_axis = ra_dec_to_axis(sim.truth["parameters"]["ra_deg"], sim.truth["parameters"]["dec_deg"])
    from spintrack.models.attitude_explorer import ExplorerSpin

    assert float(angular_separation_deg(ExplorerSpin.spin_axis(sol.parameters), truth_axis)) < 1.0
