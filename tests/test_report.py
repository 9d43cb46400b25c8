"""``spintrack report`` (issue 8): every figure is a real PNG of the stated
size that is not blank; report.md links exist; a timing shift of one star
(the report's Sirius shift, Chapter 4) stands out in the per-source means;
the filter's per-update NIS series recomputed by the report reproduces the
solution file's NIS mean; the tangent-plane projection against the analytic
gnomonic case."""
import dataclasses
import json
import math
import re

import numpy as np
import pytest

from spintrack.filters.estimation import batch, observations
from spintrack.filters.report import figures as rf
from spintrack.filters.report import inputs as ri
from spintrack.filters.report import summary as rs
from spintrack.filters.cli.command import main
from spintrack.filters.io.simulation import simulation_to_tape, truth_document, write_json
from spintrack.filters.io.config import load_config
from spintrack.filters.io.scenarios import load_scenario
from spintrack.filters.io.solution import solution_document, write_solution
from spintrack.filters.io.tape import write_tape
from spintrack.models.paths import data_dir
from spintrack.models.simulator import simulate

CONFIG = data_dir() / "sensors" / "ats3-scns.toml"
FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]
SIRIUS = "HIP 32349"


@pytest.fixture(scope="module")
def pass2(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2)
    sim = simulate(scenario, 26902)
    tape = simulation_to_tape(scenario, sim)
    write_tape(d / "tape.csv", tape)
    write_json(d / "truth.json", truth_document(sim))
    cfg = load_config(CONFIG)
    return d, scenario, sim, tape, cfg


def _solve(tape, sim, cfg, per_set=False, reject_k=2.0):
    obs = observations.observations_from_labels(tape, sim.source, sim.slit, cfg)
    start = {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}
    sol = batch.solve(obs, start, FREE, sigma_us=cfg.sensor.transit_sigma_us, reject_k=reject_k)
    extra = {}
    if per_set:
        extra["sets"] = []
        for sid, s in batch.solve_per_set(obs, sol.parameters, FREE, sigma_us=cfg.sensor.transit_sigma_us,
                                          reject_k=2.0).items():
            dd = solution_document(s, tape.epoch)
            extra["sets"].append({"set": sid, **{k: dd[k] for k in ("parameters", "sigma", "rms_residual_us", "n_used")}})
    return solution_document(sol, tape.epoch, extra=extra)


def _png_checks(path, width, height):
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.shape[:2] == (height, width), f"{path.name}: {img.shape[1]}x{img.shape[0]}, expected {width}x{height}"
    rgb = img[..., :3]
    std = float(rgb.std())
    q = (rgb.reshape(-1, 3) * 31).round().astype(np.int64)
    colours = len(np.unique(q[:, 0] * 1024 + q[:, 1] * 32 + q[:, 2]))     # distinct 5-bit RGB triples
    assert std > 0.05, f"{path.name} looks blank: pixel std {std:.3f}"
    assert colours > 40, f"{path.name}: only {colours} distinct colours (5-bit)"
    assert path.stat().st_size < 250_000, f"{path.name}: {path.stat().st_size} bytes"
    return std, colours


SIZES = {"residuals": (1300, 1240), "residual_means": (1300, 840), "pulse_map": (1300, 1480), "sky_track": (1300, 1120),
         "nis": (1300, 1120), "whiteness": (1300, 680)}   # 6.5 in wide at 200 dpi (filters/report/style.py)


def _check_report_dir(out, names):
    text = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert sorted(links) == sorted(f"{n}.png" for n in names), links
    for link in links:
        assert (out / link).is_file(), link
    for n in names:
        _png_checks(out / f"{n}.png", *SIZES[n])
    return text


def test_batch_report_figures_and_summary(pass2):
    d, scenario, sim, tape, cfg = pass2
    doc = _solve(tape, sim, cfg, per_set=True)
    write_solution(d / "batch.json", doc)
    out = d / "plots_batch"
    assert main(["report", str(d / "batch.json"), "--tape", str(d / "tape.csv"), "--plots", str(out),
                 "--truth", str(d / "truth.json"), "--quiet"]) == 0
    text = _check_report_dir(out, ["residuals", "residual_means", "pulse_map", "sky_track"])
    # the residuals the report recomputes are those the solver minimised
    m = re.search(r"recomputed RMS residual ([\d.]+) \u00b5s \(file: ([\d.]+) \u00b5s\)", text)
    assert m and abs(float(m.group(1)) - float(m.group(2))) <= 0.1, m and m.groups()
    assert "spin axis of 2 data sets" in text
    # sources by their proper names from data/catalog/star_names.csv beside the HIP number (issue 18)
    import csv

    from spintrack.models.paths import data_dir as _dd

    with open(_dd() / "catalog" / "star_names.csv", newline="") as fh:
        names = {f"HIP {r['hip']}": r["name"] for r in csv.DictReader(ln for ln in fh if not ln.startswith("#"))}
    used = re.search(r"- sources used \(\d+\): (.*)\.\n", text).group(1).split(", ")
    assert f"{names[SIRIUS]} ({SIRIUS})" in used
    for entry in used:
        hip = re.search(r"HIP \d+", entry).group(0)
        assert entry == (f"{names[hip]} ({hip})" if hip in names else hip), entry
    # ra/dec are derived from xi1, xi2 (not 'fixed'), their sigma the xi covariance propagated: on this
    # axis near the pole sigma_dec = |d dec/d xi| sigma_xi, computed here from the analytic k3(xi1, xi2)
    p, cov = doc["parameters"], doc["covariance"]
    i, j = cov["labels"].index("xi1_deg"), cov["labels"].index("xi2_deg")
    C = np.array(cov["matrix"], dtype=float)[np.ix_([i, j], [i, j])]
    x1, x2 = math.radians(p["xi1_deg"]), math.radians(p["xi2_deg"])
    # dec = asin(cos xi1 cos xi2): d dec / d(xi1, xi2) = -(sin xi1 cos xi2, cos xi1 sin xi2) / cos dec
    g = -np.array([math.sin(x1) * math.cos(x2), math.cos(x1) * math.sin(x2)]) / math.cos(math.radians(p["dec_deg"]))
    sigma_dec = math.sqrt(g @ C @ g) * 3600.0
    m = re.search(r"\| dec_deg \| [-\d.]+ \| ([\d.]+) arcsec, derived from xi1, xi2 \|", text)
    assert m, [ln for ln in text.splitlines() if "dec_deg" in ln]
    assert float(m.group(1)) == pytest.approx(sigma_dec, rel=2e-3, abs=1e-3)
    assert re.search(r"\| ra_deg \| [\d.]+ \| [\d.]+ arcsec \(RA x cos dec\), derived from xi1, xi2 \|", text)


def test_timing_shift_of_one_star_stands_out(pass2):
    """+60 us on every Sirius pulse (no rejection, which would cut the shifted
    transits): among the source/slit groups with >= 20 transits, Sirius's
    three means are the most significant by far. The fit absorbs part of the
    shift (Sirius is the best-observed star and the slit angles are free), the
    rest stays in its residuals."""
    d, scenario, sim, tape, cfg = pass2
    shift_us = 60.0
    rows = np.array([s == SIRIUS for s in sim.source])
    shifted = dataclasses.replace(tape, t=tape.t + np.where(rows, shift_us * 1e-6, 0.0))
    doc = _solve(shifted, sim, cfg, reject_k=None)
    inp = ri.gather(doc, shifted, cfg, "shifted", truth_path=str(d / "truth.json"))
    means = [r for r in rf.residual_means(inp) if r["n"] >= 20]
    z = sorted(means, key=lambda r: -abs(r["mean_us"]) / r["standard_error_us"])
    top = [r["source"] for r in z[:3]]
    sirius = [r for r in means if r["source"] == SIRIUS]
    assert top == [SIRIUS] * 3, f"most significant means: {[(r['source'], r['slit'], round(r['mean_us'], 1)) for r in z[:4]]}"
    assert all(0.4 * shift_us < r["mean_us"] < 1.05 * shift_us for r in sirius), [r["mean_us"] for r in sirius]
    # measured (seed 26902): Sirius 7.2-9.5 standard errors; next Mirzam (its neighbour, pulled by the fit) 4.5
    z_sirius = min(r["mean_us"] / r["standard_error_us"] for r in sirius)
    assert z_sirius > 6.0, f"Sirius means only {z_sirius:.1f} standard errors"


def test_filter_report_nis_series_reproduces_file(pass2):
    d, scenario, sim, tape, cfg = pass2
    trk = d / "track.json"
    assert main(["track", str(d / "tape.csv"), "--config", str(CONFIG), "--filter", "ekf", "--free", ",".join(FREE),
                 "--truth", str(d / "truth.json"), "--out", str(trk)]) == 0
    doc = json.loads(trk.read_text())
    inp = ri.gather(doc, tape, cfg, "tape.csv", truth_path=str(d / "truth.json"))
    fs = inp.filter_series
    assert fs["nis"].size == doc["consistency"]["nis_count"]
    assert abs(fs["nis"].mean() - doc["consistency"]["nis_mean"]) < 1e-9, (fs["nis"].mean(), doc["consistency"]["nis_mean"])
    assert abs(fs["nees"][-1] - doc["consistency"]["nees_final"]) < 1e-6 * doc["consistency"]["nees_final"]
    out = d / "plots_track"
    rs.build_report(inp, out)
    text = _check_report_dir(out, ["residuals", "residual_means", "pulse_map", "sky_track", "nis", "whiteness"])
    assert "NIS mean" in text and "Ljung-Box" in text and "NEES" in text


def test_tangent_plane_analytic():
    centre = np.array([math.cos(math.radians(-89.0)), 0.0, math.sin(math.radians(-89.0))])
    east = np.cross([0, 0, 1.0], centre)
    east /= np.linalg.norm(east)
    north = np.cross(centre, east)
    theta = math.radians(30.0 / 3600.0)
    v = math.cos(theta) * centre + math.sin(theta) * (0.6 * east + 0.8 * north)
    xy = rf.tangent_plane_arcsec(v, centre)[0]
    expect = math.degrees(math.tan(theta)) * 3600.0 * np.array([0.6, 0.8])
    assert np.allclose(xy, expect, rtol=1e-12), (xy, expect)


def test_triplet_members():
    scan = [0, 0, 0, 0, 1, 1, 1]
    src = ["A", "A", "A", None, "A", "A", "B"]
    slit = [1, 2, 3, 0, 1, 3, 2]
    assert rf.triplet_members(scan, src, slit).tolist() == [True, True, True, False, False, False, False]


def test_guide_figures_exist_small_and_not_blank():
    from pathlib import Path

    docs = Path(__file__).resolve().parents[1] / "docs"
    links = re.findall(r"!\[[^\]]*\]\((figures/[^)]+\.png)\)", (docs / "guide.md").read_text())
    assert len(links) >= 5, links
    for link in links:
        path = docs / link
        assert path.is_file(), link
        assert path.stat().st_size < 150_000, f"{link}: {path.stat().st_size} bytes"
        name = path.stem.replace("_filter", "")
        _png_checks(path, *SIZES[name])
