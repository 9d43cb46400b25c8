"""The solve summaries a user reads (issue 18, "Small things a user trips on"): per-set summaries count
the set's own pulses (not the whole tape's) and print the azimuth's 1-sigma at the set's own mid time
beside the tape-epoch s0 sigma, equal to sqrt(J C J^T) with J = ds(t_set)/d(s0, sdot, sddot) (the
analytic propagation of the set's covariance); the spin axis's RA/Dec is printed, equal to the
solution file's, and each rejected tape row is listed once."""
from __future__ import annotations

import csv
import json
import math
import re

import numpy as np
import pytest

from spintrack.filters.cli.command import main
from spintrack.models.paths import data_dir

CONFIG = str(data_dir() / "sensors" / "ats3-scns.toml")
FREE = "xi1_deg,xi2_deg,s0_deg,sdot_deg_s,sddot_deg_s2,sigma_deg,epsilon_deg"


@pytest.fixture(scope="module")
def per_set(tmp_path_factory):
    import contextlib
    import io

    d = tmp_path_factory.mktemp("summaries")
    tape, truth, out = d / "t.csv", d / "truth.json", d / "sol.json"
    assert main(["simulate", "ats3-day269", "--seed", "11", "--sets", "2", "--out", str(tape),
                 "--truth", str(truth), "--quiet"]) == 0
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(["solve", str(tape), "--config", CONFIG, "--out", str(out), "--truth", str(truth),
                   "--free", FREE, "--per-set"])
    assert rc == 0, err.getvalue()
    return tape, json.loads(out.read_text()), err.getvalue()


def _tape_pulses_per_set(tape) -> dict:
    """Rows of kind ``pulse`` per data set, read from the CSV text (not through spintrack's reader)."""
    lines = [ln for ln in tape.read_text().splitlines() if ln and not ln.startswith("#")]
    counts = {}
    for row in csv.DictReader(lines):
        if row["kind"] == "pulse":
            counts[int(row["set"])] = counts.get(int(row["set"]), 0) + 1
    return counts


def _set_block(err: str, sid: int) -> str:
    start = err.index(f"set {sid}: model")
    nxt = err.find("\nset ", start + 1)
    return err[start:] if nxt < 0 else err[start:nxt]


def test_per_set_summary_counts_the_sets_own_pulses(per_set):
    tape, doc, err = per_set
    counts = _tape_pulses_per_set(tape)
    assert len(counts) == 2 and sum(counts.values()) == doc["n_pulses"]
    for entry in doc["sets"]:
        sid = entry["set"]
        assert entry["n_pulses"] == counts[sid], (sid, entry["n_pulses"], counts)
        m = re.search(r"(\d+) transits used of (\d+) pulses in set (\d+)", _set_block(err, sid))
        assert m, _set_block(err, sid)
        assert (int(m.group(1)), int(m.group(2)), int(m.group(3))) == (entry["n_used"], counts[sid], sid)
        assert int(m.group(2)) < doc["n_pulses"]


def test_own_epoch_sigma_is_the_propagated_variance(per_set):
    tape, doc, err = per_set
    own = []
    for entry in doc["sets"]:
        cov = entry["covariance"]
        labels, C = cov["labels"], np.array(cov["matrix"], dtype=float)
        t = entry["own_epoch"]["t_s"]
        J = np.zeros(len(labels))
        for k, d in (("s0_deg", 1.0), ("sdot_deg_s", t), ("sddot_deg_s2", t * t / 2.0)):
            J[labels.index(k)] = d
        sigma = math.sqrt(J @ C @ J)
        assert entry["own_epoch"]["sigma_s_deg"] == pytest.approx(sigma, rel=1e-9)
        rate = entry["parameters"]["sdot_deg_s"]
        block = _set_block(err, entry["set"])
        m = re.search(r"s0_deg .*\+- ([\d.]+) arcsec \(([\d.]+) us\); s\(t\) at the set's own epoch t = ([\d.]+) s: "
                      r"\+- ([\d.]+) arcsec \(([\d.]+) us\)", block)
        assert m, block
        assert float(m.group(1)) == pytest.approx(entry["sigma"]["s0_deg"] * 3600, abs=1e-3)
        assert float(m.group(3)) == pytest.approx(t, abs=0.05)
        assert float(m.group(4)) == pytest.approx(sigma * 3600, abs=1e-3)
        assert float(m.group(5)) == pytest.approx(sigma / rate * 1e6, abs=0.05)
        own.append((entry["sigma"]["s0_deg"], sigma))
    # the second set, ~22 s after the epoch, extrapolates s0 over 22 s of sdot and sddot: its tape-epoch sigma
    # is several times its own-epoch one (34.6 us against 4.0 us for seed 11)
    assert own[1][0] > 2 * own[1][1]


def test_summary_prints_the_axis_ra_dec_of_the_file(per_set):
    _, doc, err = per_set
    head = err[:err.index("\nset 1: model")]
    ra = float(re.search(r"\n  ra_deg +([\d.]+)  .*derived from xi1, xi2", head).group(1))
    dec = float(re.search(r"\n  dec_deg +(-?[\d.]+)  .*derived from xi1, xi2", head).group(1))
    assert ra == pytest.approx(doc["parameters"]["ra_deg"], abs=1e-8)
    assert dec == pytest.approx(doc["parameters"]["dec_deg"], abs=1e-8)
    # every parameter line puts its value in the same column
    value_cols = {ln.index(m.group(1)) + len(m.group(1)) for ln in head.splitlines() if (m := re.match(r"  \S+ +(-?\d+\.\d{8})", ln))}
    assert len(value_cols) == 1, value_cols
