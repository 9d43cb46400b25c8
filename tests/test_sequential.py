"""Sequential EKF/UKF, RTS smoother, consistency and ``spintrack track`` (issue 5).

References: the batch solver on the same associated pulses (a linear-Gaussian
filter with no process noise and a diffuse prior reaches the batch optimum;
the RTS smoother at the epoch likewise), the truth of a seeded simulation
(chi-square of the normalised final error, association against the truth
labels), and the algebra of the Joseph update (covariance symmetric positive
definite over 10^5 updates).
"""
import dataclasses
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.stats import chi2

from spintrack.filters.estimation import batch, batch_problem, observations, residual_kernels
from spintrack.filters.estimation.kalman import joseph_update, wrap180
from spintrack.filters.scanner.measurement import PARAM_ORDER, parameter_vector, residual_gradient
from spintrack.filters.scanner.state import (CHAIN, FilterSettings, ProcessNoise, process_covariance, state_from_epoch,
                                             transition)
from spintrack.filters.scanner.scan_engine import track_tape
from spintrack.filters.scanner.sky import Sky
from spintrack.filters.scanner.tracker import batch_initializer
from spintrack.filters.io.simulation import simulation_to_tape, truth_document, write_json
from spintrack.filters.io.config import load_config
from spintrack.filters.estimation.consistency import consistency_block, mean_bounds95, whiteness
from spintrack.filters.io.scenarios import load_scenario
from spintrack.filters.io.tape import write_tape
from spintrack.models.paths import data_dir
from spintrack.models.simulator import simulate

CONFIG = data_dir() / "sensors" / "ats3-scns.toml"
FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]


@pytest.fixture(scope="module")
def pass2():
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2)
    sim = simulate(scenario, 2691)
    tape = simulation_to_tape(scenario, sim)
    cfg = load_config(CONFIG)
    src, sl = list(sim.source), np.asarray(sim.slit)
    init = batch_initializer(cfg, FREE, labels=lambda rows: ([src[i] for i in rows], sl[rows]))
    runs = {}
    for kind in ("ekf", "ukf"):
        st = FilterSettings(kind=kind, process=ProcessNoise.none())
        runs[kind] = track_tape(tape, cfg, FREE, st, initializer=init, inflate=1e4, smooth=True)
    return scenario, sim, tape, cfg, runs


def _batch_same_pulses(res, tape, cfg, truth):
    rows = np.array([u.row for u in res.updates])
    sources = [None] * len(tape)
    slits = np.zeros(len(tape), dtype=np.int64)
    for u in res.updates:
        sources[u.row], slits[u.row] = u.source, u.slit
    obs = observations.observations_from_labels(tape, sources, slits, cfg, skip=())
    assert len(obs) == rows.size
    return batch.solve(obs, truth, FREE, sigma_us=cfg.sensor.transit_sigma_us, reject_k=None)


def _truth(sim):
    return {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}


def test_filters_agree_with_batch_on_same_pulses(pass2):
    _, sim, tape, cfg, runs = pass2
    for kind, res in runs.items():
        sol = _batch_same_pulses(res, tape, cfg, _truth(sim))
        for k in FREE:
            s = sol.sigma_apriori[k]
            d = wrap180(res.parameters[k] - sol.parameters[k]) if k == "s0_deg" else res.parameters[k] - sol.parameters[k]
            ds = (wrap180(res.smoothed_parameters[k] - sol.parameters[k]) if k == "s0_deg"
                  else res.smoothed_parameters[k] - sol.parameters[k])
            # diffuse prior (1e4 x the first set's covariance): the prior's pull is ~1e-4 of a sigma
            assert abs(d) / s < 0.2, f"{kind} {k}: filter - batch = {d / s:.3f} sigma"
            assert abs(ds) / s < 0.05, f"{kind} {k}: smoother - batch = {ds / s:.3f} sigma"
            assert abs(res.sigma()[k] / s - 1) < 0.05, f"{kind} {k}: sigma ratio {res.sigma()[k] / s:.3f}"


def test_ekf_and_ukf_agree(pass2):
    *_, runs = pass2
    e, u = runs["ekf"], runs["ukf"]
    assert [x.row for x in e.updates] == [x.row for x in u.updates]
    for k in FREE:
        d = e.parameters[k] - u.parameters[k]
        d = wrap180(d) if k == "s0_deg" else d
        assert abs(d) / e.sigma()[k] < 0.02, f"{k}: EKF - UKF = {d / e.sigma()[k]:.4f} sigma"


def test_truth_recovery_and_association(pass2):
    _, sim, tape, cfg, runs = pass2
    truth = _truth(sim)
    for kind, res in runs.items():
        e = np.array([(wrap180(res.parameters[k] - truth[k]) if k == "s0_deg" else res.parameters[k] - truth[k])
                      for k in FREE])
        nees = float(e @ np.linalg.solve(res.covariance, e))
        assert nees < chi2.ppf(0.999, len(FREE)), f"{kind}: final NEES {nees:.1f} (dof {len(FREE)})"
        right = np.mean([sim.source[u.row] == u.source and sim.slit[u.row] == u.slit for u in res.updates])
        # the clean star pulses: a blend (two sources in one pulse) is left out by design (tests/test_blends.py),
        # and so is a clean pulse whose two predicted transits are within the blend window only by the window's
        # 3-sigma margin on their separation (filters/scanner/blends.py): at most a few per cent of them
        clean = np.array([bool(s and s.startswith("HIP ") and not b) for s, b in zip(sim.source, sim.blend)])
        flagged = np.zeros(clean.size, dtype=bool)
        flagged[list(res.blend_rows)] = True
        assert (clean & flagged).sum() < 0.05 * clean.sum(), f"{kind}: {(clean & flagged).sum()} clean pulses taken as blends"
        assert flagged[[bool(b) for b in sim.blend]].all(), f"{kind}: a truth blend was not flagged"
        stars = int((clean & ~flagged).sum())
        # noise at 28.5/s in a +-3.3 sigma gate (200 us) of the ~40 transits/s: a few per cent
        assert right > 0.95, f"{kind}: {right:.3f} of updates match the truth labels"
        assert len(res.updates) > 0.9 * stars, f"{kind}: {len(res.updates)} updates for {stars} clean star pulses outside blend windows"
        nis = np.array([u.nis for u in res.updates])
        lo, hi = mean_bounds95(nis.size)
        # the contaminating noise pulses (about 3 %) add ~0.1 to the mean NIS: test against a widened bound
        assert lo - 0.05 < nis.mean() < hi + 0.1, f"{kind}: mean NIS {nis.mean():.3f}, bounds {lo:.3f}-{hi:.3f}"
        noise_updates = sum(1 for u in res.updates if sim.source[u.row] is None)
        assert noise_updates < 0.05 * len(res.updates), f"{kind}: {noise_updates} noise pulses updated the state"


def test_joseph_keeps_covariance_pd_over_1e5_updates(pass2):
    _, sim, tape, cfg, runs = pass2
    res = runs["ekf"]
    L = res.layout
    # measurement rows: the batch solver's Jacobian of the pass's labelled transits at the estimate
    obs = observations.observations_from_labels(tape, sim.source, sim.slit, cfg)
    _, Jb, labels = batch_problem.residuals_and_jacobian(obs, res.parameters, FREE)
    Jrows = np.asarray(Jb)[:, [labels.index(k) for k in L.free]]
    rng = np.random.default_rng(5)
    st = state_from_epoch(L, res.parameters, res.covariance * 1e6, 0.0)
    P, x = st.P, st.x
    R = (30e-6) ** 2
    dt = 0.005
    F = transition(L, dt)
    Q = process_covariance(L, ProcessNoise(), dt)
    worst = np.inf
    for i in range(100_000):
        P = F @ P @ F.T + Q
        H = Jrows[rng.integers(Jrows.shape[0])]
        S = float(H @ P @ H) + R
        x, P = joseph_update(x, P, H, 0.0, S, R)
        if i % 5000 == 0 or i == 99_999:
            assert np.array_equal(P, P.T)
            w = np.linalg.eigvalsh(P / np.sqrt(np.outer(np.diag(P), np.diag(P))))
            worst = min(worst, float(w.min()))
            assert w.min() > 0, f"update {i}: smallest eigenvalue of the correlation {w.min():.3e}"
    assert worst > 0


def test_whiteness_statistics_detect_correlation():
    rng = np.random.default_rng(3)
    white = rng.standard_normal(4000)
    w = whiteness(white, 20)
    assert w["ljung_box_p"] > 0.001, f"white noise Ljung-Box p = {w['ljung_box_p']:.4f}"
    ar = np.zeros(4000)
    for i in range(1, 4000):
        ar[i] = 0.3 * ar[i - 1] + white[i]
    w2 = whiteness(ar, 20)
    assert w2["ljung_box_p"] < 1e-10 and abs(w2["autocorrelation"][0] - 0.3) < 4 / np.sqrt(4000), w2["autocorrelation"][0]


def test_consistency_block_fields(pass2):
    *_, runs = pass2
    c = consistency_block(runs["ekf"].updates)
    for key in ("nis_mean", "nis_dof", "nis_count", "nis_bounds95"):
        assert key in c
    lo, hi = c["nis_bounds95"]
    assert abs(lo - chi2.ppf(0.025, c["nis_count"]) / c["nis_count"]) < 1e-12 and lo < 1 < hi


def test_stdin_stream_slow_writer_with_garbage(pass2, tmp_path):
    scenario, sim, tape, cfg, _ = pass2
    one = tape.select(tape.t < 16.0)           # first set and the start of the second
    p_tape = tmp_path / "tape.csv"
    write_tape(p_tape, one)
    doc = truth_document(sim)
    doc["rows"] = doc["rows"][:len(one)]
    write_json(tmp_path / "truth.json", doc)
    lines = p_tape.read_text().splitlines(keepends=True)
    # garbage after the 1,001st line: a bad number and a wrong field count
    writer = textwrap.dedent(f"""
        import sys, time
        lines = open({str(p_tape)!r}).read().splitlines(keepends=True)
        for i, line in enumerate(lines):
            sys.stdout.write(line)
            if i == 1000:
                sys.stdout.write("1,abc,pulse,0.0002,\\n1,2,3\\n")
            if i % 400 == 0:
                sys.stdout.flush(); time.sleep(0.2)
        sys.stdout.flush()
    """)
    out = tmp_path / "sol.json"
    w = subprocess.Popen([sys.executable, "-c", writer], stdout=subprocess.PIPE)
    r = subprocess.run([sys.executable, "-m", "spintrack.filters.cli.command", "track", "-", "--config", str(CONFIG), "--out", str(out),
                        "--stream", "--truth", str(tmp_path / "truth.json"), "--labels-from-truth", "--free",
                        ",".join(FREE), "--axis-noise", "0"], stdin=w.stdout, capture_output=True, text=True, timeout=120)
    w.wait()
    assert r.returncode == 0, r.stderr
    assert "rejected" in r.stderr and ":1002:" in r.stderr and ":1003:" in r.stderr, r.stderr
    lines = [json.loads(l) for l in r.stdout.splitlines()]
    streamed = [x for x in lines if not x["provisional"]]
    sol = json.loads(out.read_text())
    clean = sum(1 for s in doc["rows"] if s["source"] and s["source"].startswith("HIP") and not s.get("blend"))
    assert len(streamed) == sol["n_used"] > 0.9 * clean, (len(streamed), clean)
    # provisional lines (a set shown while it arrives, tests/test_scan_engine.py) are final ones too
    final = {x["row"]: (x["source"], x["slit"]) for x in streamed}
    shown = [x for x in lines if x["provisional"]]
    assert sum(final.get(x["row"]) == (x["source"], x["slit"]) for x in shown) >= 0.98 * len(shown)
    assert 0.0 <= sol["parameters"]["s0_deg"] < 360.0
    c = sol["consistency"]
    assert c["nis_bounds95"][0] - 0.05 < c["nis_mean"] < c["nis_bounds95"][1] + 0.1, c["nis_mean"]
    truth = _truth(sim)
    z = (wrap180(sol["parameters"]["s0_deg"] - truth["s0_deg"])) / sol["sigma"]["s0_deg"]
    assert abs(z) < 4, f"s0 error {z:.2f} sigma"
    # rows continue after the garbage: updates beyond line 1003
    assert max(s["row"] for s in streamed) > 1100


def test_scanner_measurement_matches_the_batch_model(pass2):
    """The tracking engine's residual and gradient (the scalar formulas of Chapter 3 I.A in closed form,
    :func:`spintrack.filters.scanner.measurement.residual_gradient`) against the batch solver's kernel (the matrix
    model of :mod:`spintrack.models.frames`, jax autodiff) at the same rows: the pass's first updates, 0.1 ms off
    their transits (a non-trivial residual), at the filter's final linearisation state."""
    from spintrack.models.attitude import FixedAxis
    from spintrack.models.jaxconfig import jnp

    _, sim, tape, cfg, runs = pass2
    res = runs["ekf"]
    f = res.filter
    lin = f._lin_state()
    p = lin.params(f.layout)
    sky = Sky(tape.epoch, cfg, FixedAxis.spin_axis(p))
    ups = list(res.updates)[:300]
    sdot = f.spin_rate_deg_s
    t_mid = {s_: float(np.min(tape.t[tape.set_id == s_])) + 12.5 * 360.0 / sdot for s_ in {u.set_id for u in ups}}
    dirs = np.array([sky.directions(u.set_id, t_mid[u.set_id])[sky.names.index(u.source)] for u in ups])
    slit = np.array([u.slit - 1 for u in ups], dtype=float)
    tt = np.array([u.t for u in ups]) - lin.t + 1e-4
    free_cols = tuple(PARAM_ORDER.index(k) for k in f.layout.free)
    r, J = residual_gradient(list(parameter_vector(p, lin.chain)), tt, dirs, slit, columns=free_cols)
    _, fj = residual_kernels._kernels(FixedAxis, 1)
    n = tt.size
    shared = {k: jnp.asarray(float(v)) for k, v in p.items() if k not in CHAIN}
    chain = {k: jnp.asarray(np.full(n, float(lin.chain[j]))) for j, k in enumerate(CHAIN)}
    rb, (js, jc) = fj(shared, chain, jnp.asarray(tt), jnp.asarray(dirs), jnp.asarray(slit.astype(np.int64)),
                      jnp.asarray(np.zeros(n)))
    Jb = np.column_stack([np.asarray(jc[k] if k in CHAIN else js[k]) for k in f.layout.free])
    dr = float(np.max(np.abs(r - np.asarray(rb))))
    dj = float(np.max(np.abs(J - Jb) / np.max(np.abs(Jb), axis=0)))
    assert dr < 1e-13, f"residual differs by {dr:.2e} s"
    assert dj < 1e-9, f"Jacobian differs by {dj:.2e} (relative to each column's scale)"
