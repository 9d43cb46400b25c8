"""``spintrack navigate`` on nights the project did not simulate (issue 15).

One seeded two-night arc of ``simulate-nav --stars`` (models/orbit/simulate_nav.py, data sets every
480 s), its tapes changed here to make the hard cases:

- wrong attitudes: one set of 25 Sept has the star pulses of an axis tilted 2 deg from the truth, one
  of 26 Sept those of an axis tilted 12 deg (Moon pulses unchanged: the set's true attitude), and one
  more of 26 Sept star times with 200 us of extra noise (its identification fits badly);
- Moon outliers: 6 % of the Moon egresses merged with a noise pulse ending 10-120 us after them
  (width + d, centre + d/2: the trailing edge d late);
- a third tape of noise pulses only, which cannot be identified.

References: the simulation's truth (which sets were corrupted, which rows, the orbit at the epoch).
"""
import dataclasses
import json

import numpy as np
import pytest

from spintrack.filters.cli.command import main

SEED = 5
TILT_DEG = {2: 2.0, 7: 12.0}    # global set key -> tilt of the axis whose star pulses the set gets
NOISY = 9                       # global set key whose star times get 200 us of extra noise
DATES = ("1968-09-25", "1968-09-26")


def run(argv):
    """``spintrack ARGV`` in this process: (exit code, standard error)."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        rc = main(argv)
    return rc, buf.getvalue()


def _state(doc):
    return np.array(doc["state"]["r_km"] + doc["state"]["v_km_s"]), np.array(doc["sigma"]["r_km"] + doc["sigma"]["v_km_s"])


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    from spintrack.filters.cli.navigate import NAV_CONFIG, moon_tapes, set_windows, star_pulses
    from spintrack.filters.io.tape import TAPE_FORMAT, Tape, format_tape
    from spintrack.models.orbit.simulate_nav import ARC_1968, SLIT_DAY270, NavScenario, simulate_moon_navigation

    out = tmp_path_factory.mktemp("navrobust")
    scenario = NavScenario(windows=ARC_1968[:2], set_interval_s=480.0)
    sim = simulate_moon_navigation(scenario, SEED)
    stars = star_pulses(sim, scenario, np.random.default_rng([SEED, 1]))
    for key, tilt in TILT_DEG.items():
        wrong = dict(sim.attitude_true[key], xi2_deg=sim.attitude_true[key]["xi2_deg"] + tilt)
        stars[key] = star_pulses(dataclasses.replace(sim, attitude_true={key: wrong}), scenario,
                                 np.random.default_rng([SEED, 2, key]))[key]
    rng = np.random.default_rng([SEED, 3])
    st = stars[NOISY]
    is_star = np.array([s is not None for s in st["source"]])
    st["t"] = st["t"] + np.where(is_star, rng.normal(0.0, 200e-6, is_star.size), 0.0)
    windows = set_windows(scenario)
    local = {}                  # global key -> (date, set number on its tape)
    for date in DATES:
        keys = sorted(k for k in sim.attitude_true if windows[k][0] == date)
        local.update({k: (date, i + 1) for i, k in enumerate(keys)})
    corrupted = {local[k] for k in (*TILT_DEG, NOISY)}
    tapes, truths, outliers = [], [], {}
    for date, tape, truth, _ in moon_tapes(sim, scenario, stars, SEED, scenario.sigma_us, 20.0):
        moon = np.flatnonzero([r["source"] == "Moon" for r in truth["rows"]])
        pick = rng.choice(moon, size=int(0.06 * moon.size), replace=False)
        d = rng.uniform(10e-6, 120e-6, pick.size)
        tape.width[pick] += d
        tape.t[pick] += 0.5 * d
        outliers[date] = dict(zip(pick.tolist(), (d * 1e6).tolist()))
        tapes.append(out / f"moon-{date}.csv")
        tapes[-1].write_text(format_tape(tape))
        truths.append(out / f"moon-{date}.truth.json")
        truths[-1].write_text(json.dumps(truth))
    n = 500
    noise = Tape(epoch="1968-09-27T00:00:00Z", metadata={"format": TAPE_FORMAT, "epoch": "1968-09-27T00:00:00Z"},
                 set_id=np.ones(n, dtype=np.int64), t=np.sort(rng.uniform(10000.0, 10014.0, n)),
                 kind=np.array(["pulse"] * n), width=np.full(n, 180e-6), amplitude=np.full(n, np.nan))
    garbage = out / "moon-1968-09-27.csv"
    garbage.write_text(format_tape(noise))
    cfg = out / "nav-config.toml"
    cfg.write_text(NAV_CONFIG.format(sigma_us=30.0, **SLIT_DAY270))
    return dict(out=out, tapes=[str(p) for p in tapes], truths=[str(p) for p in truths], garbage=str(garbage),
                cfg=str(cfg), corrupted=corrupted, outliers=outliers, truth_state=sim.truth_state.copy())


@pytest.fixture(scope="module")
def stars_run(case):
    """The identification path on the three tapes, the unidentifiable one in the middle."""
    out = case["out"] / "orbit-stars.json"
    rc, err = run(["navigate", case["tapes"][0], case["garbage"], case["tapes"][1], "--config", case["cfg"],
                   "--out", str(out), "--quiet"])
    return rc, json.loads(out.read_text()), err


@pytest.fixture(scope="module")
def truth_run(case, stars_run):
    """The --truth path (true labels: every Moon outlier reaches the orbit fit), from the star solution."""
    _, stars, _ = stars_run
    out = case["out"] / "orbit-truth.json"
    start = ",".join(repr(v) for v in stars["state"]["r_km"] + stars["state"]["v_km_s"])
    rc, err = run(["navigate", *case["tapes"], "--config", case["cfg"], "--out", str(out), "--truth",
                   *case["truths"], "--start", start, "--quiet"])
    return rc, json.loads(out.read_text()), err


def test_corrupted_sets_are_rejected_with_their_reason(case, stars_run):
    """Exactly the three corrupted sets are not used (wrong axis, noisy stars), each listed in the report and
    on standard error with its reason; every other set's attitude is accepted; exit 0."""
    rc, doc, err = stars_run
    assert rc == 0, err
    tape_date = {p: p[-14:-4] for p in case["tapes"]}
    rejected = {(tape_date[r["tape"]], r["set"]) for r in doc["report"]["rejected_sets"]}
    assert rejected == case["corrupted"], doc["report"]["rejected_sets"]
    for r in doc["report"]["rejected_sets"]:
        assert r["reason"], r
        assert f"{r['tape']}: set {r['set']} not used: {r['reason']}" in err, err
    for pt in doc["per_tape"]:
        for s in pt["sets"]:
            assert (s["status"] == "solved") == ((tape_date[pt["tape"]], s["set"]) not in case["corrupted"]), s


def test_unidentifiable_tape_is_skipped_not_fatal(case, stars_run, tmp_path):
    """The noise tape is skipped with a warning naming it and why; the others are used (exit 0).  Alone,
    nothing can be used: exit 2, no output."""
    rc, doc, err = stars_run
    assert rc == 0
    assert doc["report"]["skipped_tapes"] == [{"tape": case["garbage"], "reason": doc["report"]["skipped_tapes"][0]
                                               ["reason"]}]
    assert "identification failed" in doc["report"]["skipped_tapes"][0]["reason"]
    assert f"navigate: warning: {case['garbage']}: skipped: identification failed" in err, err
    assert [pt["tape"] for pt in doc["per_tape"]] == case["tapes"]
    assert doc["epoch"] == "1968-09-25T00:00:00Z"
    out = tmp_path / "none.json"
    rc, err = run(["navigate", case["garbage"], "--config", case["cfg"], "--out", str(out), "--quiet"])
    assert rc == 2, err
    assert f"{case['garbage']}: no tape can be used" in err and "identification failed" in err, err
    assert not out.exists()


def test_orbit_from_the_accepted_sets_is_within_4_sigma_of_the_truth(case, stars_run):
    """Converged, and every state component within 4 of its reported sigma of the simulation's truth."""
    _, doc, _ = stars_run
    assert doc["converged"], doc["reason"]
    x, s = _state(doc)
    z = (x - case["truth_state"]) / s
    assert np.all(np.abs(z) < 4.0), z.round(2)


def test_moon_outliers_are_edited_and_counted(case, truth_run):
    """With the true labels every merged egress reaches the fit: the k-sigma loop rejects every one more than
    25 us (5 sigma) late, at most 1 % of the clean egresses, reports the count and rows, and the
    variance factor is back inside its interval (no warning); the orbit is within 4 sigma of the truth."""
    rc, doc, err = truth_run
    assert rc == 0, err
    mo = doc["report"]["moon_outliers"]
    assert mo["n_rejected"] == len(mo["rejected"]) > 0
    date_of = {p: p[-14:-4] for p in case["tapes"]}
    rejected = {(date_of[r["tape"]], r["row"] - 1) for r in mo["rejected"]}
    late = {(d, row) for d, rows in case["outliers"].items() for row, us in rows.items() if us > 25.0}
    assert late <= rejected, sorted(late - rejected)
    n_outliers = sum(len(v) for v in case["outliers"].values())
    n_clean = doc["n_used"] + mo["n_rejected"] - n_outliers
    false = rejected - {(d, row) for d, rows in case["outliers"].items() for row in rows}
    assert len(false) <= 0.01 * n_clean, (len(false), n_clean)
    lo, hi = doc["report"]["variance_factor_interval"]
    assert lo <= doc["variance_factor"] <= hi and doc["report"]["warnings"] == [], doc["report"]["warnings"]
    x, s = _state(doc)
    z = (x - case["truth_state"]) / s
    assert np.all(np.abs(z) < 4.0), z.round(2)


def test_variance_factor_far_from_1_is_a_warning(case, truth_run, tmp_path):
    """The same fit, no rejection, told a timing sigma of 40 us (the noise is 5, the outliers raise the rms to
    ~17 us): the variance factor (~0.2) is far below its chi-square interval: a warning in the report and on
    standard error, exit 0."""
    _, truth, _ = truth_run
    out = tmp_path / "o.json"
    start = ",".join(repr(v) for v in truth["state"]["r_km"] + truth["state"]["v_km_s"])
    rc, err = run(["navigate", *case["tapes"], "--config", case["cfg"], "--out", str(out), "--truth", *case["truths"],
                   "--start", start, "--sigma-us", "40", "--reject-k", "0", "--quiet"])
    doc = json.loads(out.read_text())
    assert rc == 0, err
    lo, _ = doc["report"]["variance_factor_interval"]
    assert doc["variance_factor"] < lo < 1.0
    assert any("variance factor" in w for w in doc["report"]["warnings"]), doc["report"]
    assert "navigate: warning: variance factor" in err, err


def test_a_run_that_does_not_converge_exits_1(case, tmp_path):
    """One iteration from the geostationary a-priori does not converge: exit 1, said on standard error, and
    (as for every exit status other than 0) no output written."""
    out = tmp_path / "o.json"
    rc, err = run(["navigate", *case["tapes"], "--config", case["cfg"], "--out", str(out), "--truth", *case["truths"],
                   "--max-iterations", "1", "--reject-k", "0", "--quiet"])
    assert rc == 1, err
    assert "did not converge (iteration limit) after 1 iterations; no output written" in err, err
    assert not out.exists()


def test_attitude_checks_on_known_axes():
    """check_set_attitudes on axes at known angles: 1 deg from four agreeing neighbours (consensus), 115 deg
    from the a-priori, and two sets alone that disagree; the agreeing ones are kept."""
    from spintrack.filters.navigation.tape_attitudes import check_set_attitudes
    from spintrack.models.frames import ra_dec_to_axis

    apriori = ra_dec_to_axis(220.0, -89.0)
    axes = [ra_dec_to_axis(215.6, -88.96 + d) for d in (0.0, 0.01, -0.02, 0.015)]
    entries = [{"status": "solved", "_axis": a} for a in axes]
    entries.append({"status": "solved", "_axis": ra_dec_to_axis(215.6, -87.96)})      # 1 deg off
    entries.append({"status": "solved", "_axis": ra_dec_to_axis(35.6, 24.04)})        # 115 deg off
    entries.append({"status": "rejected", "reason": "not identified"})
    check_set_attitudes(entries, apriori)
    assert [e["status"] for e in entries] == ["solved"] * 4 + ["rejected"] * 3
    assert "a-priori" in entries[5]["reason"] and "median axis" in entries[4]["reason"], entries
    assert abs(entries[4]["consensus_sep_deg"] - 1.0) < 0.02
    two = [{"status": "solved", "_axis": ra_dec_to_axis(215.6, -88.96)},
           {"status": "solved", "_axis": ra_dec_to_axis(215.6, -88.0)}]
    check_set_attitudes(two, None)
    assert [e["status"] for e in two] == ["rejected", "rejected"]
