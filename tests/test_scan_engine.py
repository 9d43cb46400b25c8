"""The tracking engine (spintrack.filters.scanner.scan_engine): one engine for a tape file and a live stream.

References: the batch solver on the same associated pulses (a filter with a diffuse prior and no process noise
reaches the batch optimum), the truth labels of the seeded simulation (noise pulses among the updates against
the Poisson bound of noise falling inside the gates), the engine's own result on the whole tape (a stream of the
same rows, in any chunks, must give it bit for bit), numpy/LAPACK for the vectorised linear algebra, jax's
autodiff for the closed-form gradient and the jax frames for the crossing azimuths.
"""
import dataclasses

import numpy as np
import pytest
from scipy.stats import poisson

from spintrack.filters.estimation import batch, observations
from spintrack.filters.estimation.kalman import wrap180
from spintrack.filters.scanner import scan_engine
from spintrack.filters.scanner.kalman_kernel import cholesky_lower, inv_spd
from spintrack.filters.scanner.measurement import residual_gradient, transit_residual
from spintrack.filters.scanner.scan_engine import ScanTracker, _first_at_least, track_tape
from spintrack.filters.scanner.sky import Sky, set_directions
from spintrack.filters.scanner.state import FilterSettings, ProcessNoise
from spintrack.filters.scanner.tracker import batch_initializer
from spintrack.filters.io.simulation import simulation_to_tape
from spintrack.filters.io.config import load_config
from spintrack.filters.io.scenarios import load_scenario
from spintrack.models.attitude import FixedAxis
from spintrack.models.paths import data_dir
from spintrack.models.simulator import simulate

CONFIG = data_dir() / "sensors" / "ats3-scns.toml"
FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]


def _sim(seed, **changes):
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=2, **changes)
    sim = simulate(scenario, seed)
    cfg = load_config(CONFIG)
    src, sl = list(sim.source), np.asarray(sim.slit)
    init = batch_initializer(cfg, FREE, labels=lambda rows: ([src[i] for i in rows], sl[rows]))
    return sim, simulation_to_tape(scenario, sim), cfg, init


def _d(k, a, b):
    return float(wrap180(a - b)) if k == "s0_deg" else a - b


@pytest.fixture(scope="module")
def runs():
    """Seeded 2-set pass, labels + batch acquisition, diffuse prior (1e4 x the first set's covariance):
    EKF and UKF."""
    sim, tape, cfg, init = _sim(2691)
    out = {}
    for kind in ("ekf", "ukf"):
        st = FilterSettings(kind=kind, process=ProcessNoise.none())
        out[kind] = track_tape(tape, cfg, FREE, st, initializer=init, inflate=1e4, smooth=True)
    return sim, tape, cfg, out


def _same(a, b) -> list:
    """Where two results differ bit for bit: parameters, covariance, the update records, the history."""
    bad = [k for k in a.parameters if not np.array_equal(a.parameters[k], b.parameters[k])]
    if not np.array_equal(a.covariance, b.covariance):
        bad.append("covariance")
    ua = [(u.t, u.row, u.set_id, u.source, u.slit, u.innovation_s, u.S_s2, u.nis, u.k, u.nis_limit) for u in a.updates]
    ub = [(u.t, u.row, u.set_id, u.source, u.slit, u.innovation_s, u.S_s2, u.nis, u.k, u.nis_limit) for u in b.updates]
    if ua != ub:
        bad.append("updates")
    for k in ("x_post", "P_post"):
        if not np.array_equal(np.asarray(a.history[k]), np.asarray(b.history[k])):
            bad.append(k)
    if a.events != b.events:
        bad.append("events")
    return bad


def test_a_stream_in_any_chunks_gives_the_whole_tape_bit_for_bit(runs):
    """The one engine, fed the rows one at a time (a live stream) or in random chunks (what a pipe delivers), gives
    the result of the whole tape pushed at once, bit for bit: a data set is tracked when it ends, and nothing in it
    depends on the other sets (the sky grid) or on how the rows arrived."""
    sim, tape, cfg, out = runs
    src, sl = list(sim.source), np.asarray(sim.slit)
    init = batch_initializer(cfg, FREE, labels=lambda rows: ([src[i] for i in rows], sl[rows]))
    rng = np.random.default_rng(11)
    for kind in ("ekf", "ukf"):
        st = FilterSettings(kind=kind, process=ProcessNoise.none())
        one = ScanTracker(tape.epoch, cfg, FREE, st, initializer=init, inflate=1e4)
        shown = {}
        for i, (s_, t, k, w) in enumerate(zip(tape.set_id.tolist(), tape.t.tolist(), tape.kind.tolist(),
                                              tape.width.tolist())):
            one.push(s_, t, k, w, i)
            if i % 97 == 0:              # a live view of the set so far now and then: it must change nothing
                shown.update({u.row: (u.source, u.slit) for u, _ in one.provisional()})
        res = one.finish(smooth=True)
        bad = _same(out[kind], res)
        assert not bad, f"{kind}, row by row with provisional views: differs in {bad}"
        # the provisional views (the second set, the first one being acquired at its end) mostly agree with the final
        final = {u.row: (u.source, u.slit) for u in res.updates}
        assert len(shown) > 500, len(shown)
        agree = sum(final.get(r) == v for r, v in shown.items()) / len(shown)
        assert agree > 0.98, f"{kind}: {agree:.4f} of the provisional updates are final ones"
        chunks = ScanTracker(tape.epoch, cfg, FREE, st, initializer=init, inflate=1e4)
        cuts = np.sort(rng.choice(np.arange(1, len(tape)), 40, replace=False))
        for a, b in zip(np.concatenate([[0], cuts]), np.concatenate([cuts, [len(tape)]])):
            chunks.push_rows(tape.set_id[a:b], tape.t[a:b], tape.kind[a:b], tape.width[a:b], np.arange(a, b))
        bad = _same(out[kind], chunks.finish(smooth=True))
        assert not bad, f"{kind}, in chunks: differs in {bad}"


def _batch_of(res, tape, cfg, truth):
    """The batch solution of the pulses the filter associated, with the filter's labels."""
    sources = [None] * len(tape)
    slits = np.zeros(len(tape), dtype=np.int64)
    for u in res.updates:
        sources[u.row], slits[u.row] = u.source, u.slit
    obs = observations.observations_from_labels(tape, sources, slits, cfg, skip=())
    return batch.solve(obs, truth, FREE, sigma_us=cfg.sensor.transit_sigma_us, reject_k=None)


def test_agrees_with_batch_on_same_pulses(runs):
    sim, tape, cfg, out = runs
    truth = {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}
    for kind, res in out.items():
        sol = _batch_of(res, tape, cfg, truth)
        for k in FREE:
            s = sol.sigma_apriori[k]
            d = _d(k, res.parameters[k], sol.parameters[k]) / s
            ds = _d(k, res.smoothed_parameters[k], sol.parameters[k]) / s
            # diffuse prior, no process noise: the filter reaches the batch optimum (as tests/test_sequential.py)
            assert abs(d) < 0.2, f"{kind} {k}: filter - batch = {d:.3f} sigma"
            assert abs(ds) < 0.05, f"{kind} {k}: smoother - batch = {ds:.3f} sigma"


def test_covariances_symmetric_positive_definite(runs):
    *_, out = runs
    for kind, res in out.items():
        P = np.array(res.filter._raw["P_post"][1:])
        scale = np.sqrt(np.einsum("kii->ki", P))
        C = P / scale[:, :, None] / scale[:, None, :]          # correlation matrices
        asym = float(np.max(np.abs(C - np.swapaxes(C, 1, 2))))
        lam = float(np.min(np.linalg.eigvalsh(C)))
        assert asym < 1e-12, f"{kind}: asymmetry {asym:.2e}"
        assert lam > 0, f"{kind}: smallest correlation eigenvalue {lam:.3e} over {len(P)} updates"


def test_noise_pulses_do_not_update_beyond_the_gate_rate():
    """50 extra noise pulses/s (Poisson): a noise pulse can update only when it falls inside the acceptance
    region of a tracked transit, ``2 sqrt(NIS_limit S)`` wide in time, at rate 50/s. Transits whose own pulse
    was missed have gates too: the tracked (source, slit) are detected with P_D >= 0.5 (the rare-source
    posterior test drops the others), so there are at most twice as many gates as updates. Bound: the
    0.999 Poisson quantile of ``2 x 50/s x sum 2 sqrt(limit S)``."""
    sim, tape, cfg, init = _sim(4242, noise_rate_hz=28.5 + 50.0)
    st = FilterSettings(kind="ekf", process=ProcessNoise.none())
    for res in (track_tape(tape, cfg, FREE, st, initializer=init, inflate=100.0),):
        noise = sum(1 for u in res.updates if sim.source[u.row] is None)
        width = sum(2.0 * np.sqrt(min(u.nis_limit, res.filter.gate) * u.S_s2) for u in res.updates)
        mu = 2.0 * (28.5 + 50.0) * width
        bound = poisson.ppf(0.999, mu)
        assert noise <= bound, f"{noise} noise updates of {len(res.updates)}, bound {bound:.0f} (mean {mu:.1f})"
        assert len(res.updates) > 1000, f"only {len(res.updates)} updates"


def test_vectorised_pieces_match_references():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(40, 7, 7))
    M = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(7)
    scale = np.logspace(-5, 3, 7)
    M = M * scale[None, :, None] * scale[None, None, :]
    ref = np.linalg.inv(M)
    err = np.max(np.abs(inv_spd(M) - ref) / np.sqrt(np.einsum("kii,kjj->kij", ref, ref)))
    assert err < 1e-9, f"inv_spd: {err:.2e}"
    Lr = np.linalg.cholesky(M)
    err = np.max(np.abs(cholesky_lower(M) - Lr)) / np.max(np.abs(Lr))
    assert err < 1e-12, f"cholesky_lower: {err:.2e}"
    # the numpy closed-form crossing azimuths (the scan engine's candidates) against the jax frames: at each
    # visible crossing the slit constraint n_j . (R(s) H S) vanishes and the off-axis angle is the optical axis's
    from spintrack.models.frames import H_matrix, R_matrix
    from spintrack.models.sensors.slit_scanner import SlitScanner, optical_axis_s4, slit_normals_s4

    cfg = load_config(CONFIG)
    s = cfg.sensor
    sensor = SlitScanner(slit_width_arcmin=s.slit_width_arcmin, field_halfwidth_deg=s.field_halfwidth_deg,
                         optical_axis_offset_deg=s.optical_axis_offset_deg, transit_sigma_us=s.transit_sigma_us)
    p = {**FixedAxis.defaults, "xi1_deg": 3.0, "xi2_deg": -2.0, "sigma_deg": 62.0, "gamma_deg": 1.5,
         "epsilon_deg": 0.3}
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s_np, off_np, vis = sensor.crossing_azimuths_deg(p, d)
    assert vis.any(), "no visible crossing in the sample"
    normals = np.asarray(slit_normals_s4(p["gamma_deg"], p["sigma_deg"], p["epsilon_deg"]))
    axis = np.asarray(optical_axis_s4(p["sigma_deg"], p["epsilon_deg"], sensor.optical_axis_offset_deg))
    H = np.asarray(H_matrix(p["xi1_deg"], p["xi2_deg"]))
    g_max = off_err = 0.0
    for i, j in zip(*np.nonzero(vis)):
        body = np.asarray(R_matrix(s_np[i, j])) @ H @ d[i]
        g_max = max(g_max, abs(float(normals[j] @ body)))
        off_err = max(off_err, abs(float(np.degrees(np.arccos(np.clip(body @ axis, -1, 1)))) - off_np[i, j]))
    assert g_max < 1e-12, f"slit constraint at the crossing azimuths {g_max:.2e}"
    assert off_err < 1e-9, f"off-axis angle differs by {off_err:.2e} deg"
    assert np.all(off_np[vis] <= sensor.field_halfwidth_deg)


def test_track_file_and_stdin_write_the_same_solution(runs, tmp_path):
    """``spintrack track FILE`` and ``cat FILE | spintrack track -`` (the issue's target) write byte-identical
    solutions, and ``--stream`` prints one line per update, in order, with the solution's last state."""
    import json
    import subprocess
    import sys

    from spintrack.filters.io.simulation import truth_document, write_json
    from spintrack.filters.io.tape import write_tape

    sim, tape, cfg, _ = runs
    write_tape(tmp_path / "tape.csv", tape)
    write_json(tmp_path / "truth.json", truth_document(sim))
    common = ["--config", str(CONFIG), "--free", ",".join(FREE), "--truth", str(tmp_path / "truth.json"),
              "--labels-from-truth"]
    cmd = [sys.executable, "-m", "spintrack.filters.cli", "track"]
    r1 = subprocess.run(cmd + [str(tmp_path / "tape.csv"), "--out", str(tmp_path / "file.json")] + common,
                        capture_output=True, text=True, timeout=300)
    assert r1.returncode == 0, r1.stderr
    with open(tmp_path / "tape.csv") as stdin:
        r2 = subprocess.run(cmd + ["-", "--stream", "--out", str(tmp_path / "stdin.json")] + common, stdin=stdin,
                            capture_output=True, text=True, timeout=300)
    assert r2.returncode == 0, r2.stderr
    a, b = (tmp_path / "file.json").read_bytes(), (tmp_path / "stdin.json").read_bytes()
    assert a == b, "the solutions from the file and from standard input differ"
    doc = json.loads(a)
    lines = [json.loads(x) for x in r2.stdout.splitlines()]
    assert len(lines) == doc["n_used"] > 1000
    assert [x["row"] for x in lines] == sorted(x["row"] for x in lines)
    last = lines[-1]
    for k in ("xi1_deg", "xi2_deg"):
        assert last["state"][k] == doc["filter_parameters"][k], k


def test_no_update_outside_its_acceptance_region(runs):
    """No pulse that fails the gate or the clutter likelihood-ratio test under its actual prior updates the
    state: every update's NIS is inside its recorded acceptance region (``nis_limit``: the gate, or where the
    clutter test applies ``2 (log P_D N + log f_w - log rate)``, the region where the source hypothesis wins),
    and that region is never wider than the chi-square gate."""
    *_, out = runs
    for kind, res in out.items():
        nis = np.array([u.nis for u in res.updates])
        lim = np.array([u.nis_limit for u in res.updates])
        worst = float(np.max(nis - lim))
        assert worst <= 1e-6, f"{kind}: an update {worst:.3g} past its acceptance region"
        assert np.all(lim <= res.filter.gate + 1e-12), f"{kind}: acceptance region wider than the gate"


def test_closed_form_gradient_matches_jax():
    """The numpy residual and gradient (chain rule by hand) against jax's reverse-mode autodiff of the same
    :func:`spintrack.filters.scanner.measurement.transit_residual`, over random parameters, times, directions and slits."""
    from spintrack.models.jaxconfig import jax, jnp

    rng = np.random.default_rng(5)
    M = 400
    q = (np.array([0.3, -0.2, 40.0, 600.0, 1e-3, 1e-6, 1.5, 62.0, 0.3])
         + rng.normal(size=(M, 9)) * [0.5, 0.5, 100.0, 1.0, 1e-3, 1e-7, 0.2, 0.5, 0.2])
    tau = rng.uniform(-1.0, 12.0, M)
    d = rng.normal(size=(M, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    slit = rng.integers(0, 3, M).astype(float)
    r, G = residual_gradient(list(q.T), tau, d, slit)
    rj, Gj = jax.vmap(jax.value_and_grad(lambda qq, t, dd, sl: transit_residual(jnp, qq, t, dd, sl)))(q, tau, d, slit)
    err_r = float(np.max(np.abs(r - np.asarray(rj))))
    err_g = float(np.max(np.abs(G - np.asarray(Gj)) / np.max(np.abs(np.asarray(Gj)), axis=0)))
    assert err_r < 1e-12, f"residual differs by {err_r:.2e} s"
    assert err_g < 1e-12, f"gradient differs by {err_g:.2e} of its column scale"
    # one state for every row, the axis terms per source (the engine's first linearisation of a set), and a
    # subset of the columns: the same numbers as the per-row evaluation
    src = rng.integers(0, 40, M)
    q0 = list(q[0])
    r1, G1 = residual_gradient(q0, tau, d[src], slit)
    r2, G2 = residual_gradient(q0, tau, d[:40], slit, columns=(0, 1, 2, 3, 4, 7, 8), source=src)
    assert np.allclose(r2, r1, rtol=1e-14, atol=0) and np.allclose(G2, G1[:, [0, 1, 2, 3, 4, 7, 8]], rtol=1e-13, atol=0)


def test_history_and_update_records_as_the_filter_builds_them(runs):
    """The engine's history (built from its arrays) equals :attr:`Filter.history`'s own conversion of the raw
    per-update lists; the lazily created Update records behave as a list and point into that history."""
    *_, out = runs
    res = out["ekf"]
    f = res.filter
    fast = f.history
    f._hist = None
    ref = f.history
    for k in ref:
        a, b = np.array(fast[k]), np.array(ref[k])
        scale = np.maximum(np.abs(b), 1e-300) if k.startswith("P") else 1.0
        assert a.shape == b.shape and np.max(np.abs(a - b) / scale) < 1e-9, f"history {k} differs"
    ups = res.updates
    assert isinstance(ups, list) and len(ups) == len(list(ups)) == sum(1 for _ in ups)
    ts = np.asarray(ref["t"])
    ks = np.array([u.k for u in ups])
    assert np.array_equal(ts[ks], np.array([u.t for u in ups])), "Update.k does not index the history"


def test_fixed_point_fallback_agrees_with_the_rounds_and_the_batch(runs, monkeypatch):
    """Sets whose associations do not settle fall back to the exact fixed point of the per-pulse rules (forced
    here for every set): it must take the rounds' decisions on > 99.5 % of the pulses and, like them, reach the
    batch solution of its own associated pulses (diffuse prior, no process noise)."""
    sim, tape, cfg, out = runs
    ref = out["ekf"]
    monkeypatch.setattr(scan_engine, "ONE_PASS_SETTLED", -1.0)
    src, sl = list(sim.source), np.asarray(sim.slit)
    init = batch_initializer(cfg, FREE, labels=lambda rows: ([src[i] for i in rows], sl[rows]))
    res = track_tape(tape, cfg, FREE, FilterSettings(kind="ekf", process=ProcessNoise.none()),
                     initializer=init, inflate=1e4)
    differ = len({u.row for u in ref.updates} ^ {u.row for u in res.updates})
    assert differ <= 0.005 * len(tape), f"{differ} associations differ from the rounds'"
    truth = {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}
    sol = _batch_of(res, tape, cfg, truth)
    worst = max(abs(_d(k, res.parameters[k], sol.parameters[k])) / sol.sigma_apriori[k] for k in FREE)
    assert worst < 0.2, f"fixed point vs batch: {worst:.4f} sigma"


@pytest.mark.parametrize("spread_s", [100.0, 7200.0])
def test_set_directions_against_sky(spread_s):
    """The engine's sky directions (stars interpolated on the fixed 600 s grid, planets at each set's time) against
    :meth:`spintrack.filters.scanner.sky.Sky.directions` at each set's time, for a short and a long pass: the
    interpolation bound, 2.1 arcsec (2 pi 600 s / 86400 s)^2 / 8 = 5e-4 arcsec, and the same computation for the
    planets (1e-6 arcsec); a set asked for alone gets the same numbers as with the others."""
    cfg = load_config(CONFIG)
    scenario = load_scenario("ats3-day269")
    sky = Sky(scenario.epoch, cfg, FixedAxis.spin_axis(scenario.attitude))
    n_star = len(sky.star_names)
    keep = np.concatenate([np.arange(0, n_star, 3), n_star + np.arange(len(sky.planets))])
    times = {s: 30.0 + spread_s * f for s, f in zip(range(1, 6), (0.0, 0.31, 0.52, 0.77, 1.0))}   # off the nodes
    got = set_directions(sky, keep, times)
    alone = set_directions(sky, keep, {3: times[3]})
    assert np.array_equal(alone[3], got[3])
    bound = 2.1 * (2 * np.pi * 600.0 / 86400.0) ** 2 / 8.0
    for s, t in times.items():
        ref = sky.directions(s, t)[keep]
        ang = np.degrees(np.linalg.norm(got[s] - ref, axis=1)) * 3600.0      # chord = angle (rad) here
        assert np.all(ang[:-len(sky.planets)] < bound), ang.max()
        assert np.all(ang[-len(sky.planets):] < 1e-6), ang[-len(sky.planets):]


def test_first_at_least_decides_on_the_difference():
    """The association-rate check times: the first time ``t_k`` with ``t_k - a >= 1`` (the tracker's test on
    the difference, which can disagree with ``t_k >= a + 1`` in the last bit), against a direct scan."""
    rng = np.random.default_rng(5)
    t = np.sort(np.concatenate([rng.uniform(0.0, 30.0, 400), 0.1 * np.arange(1, 300)]))   # 0.1 steps: rounding
    after = np.concatenate([t[::7], rng.uniform(-2.0, 31.0, 50), [-np.inf]])
    got = _first_at_least(t, after, 1.0)
    ref = np.array([next((k for k in range(t.size) if t[k] - a >= 1.0), t.size) for a in after])
    assert np.array_equal(got, ref)


def test_a_gap_in_the_data_is_not_a_divergence():
    """A 30 s gap from the middle of a data set into a later one (the issue's robustness case): no pulses arrive,
    so no filter can associate the transits predicted meanwhile. The engine must not diverge, and after the gap
    it must keep tracking as it does on a clean pass (tests/test_sequential.py's truth-recovery criteria): at least
    95 % of its updates are the truth's star pulses, covering at least 90 % of the clean star pulses after the gap."""
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=4)
    sim = simulate(scenario, 31)
    tape, cfg = simulation_to_tape(scenario, sim), load_config(CONFIG)
    t_gap = float(np.min(tape.t[tape.set_id == 2])) + 5.0         # the pass resumes in set 4
    keep = np.flatnonzero((tape.t < t_gap) | (tape.t > t_gap + 30.0))
    sub = tape.select(keep)
    src, sl = list(sim.source), np.asarray(sim.slit)
    init_sub = batch_initializer(cfg, FREE, labels=lambda rows: ([src[keep[i]] for i in rows], sl[keep[rows]]))
    res = track_tape(sub, cfg, FREE, FilterSettings(), initializer=init_sub)
    diverged = [e for e in res.events if e["event"] == "divergence"]
    assert not diverged, diverged
    after = [u for u in res.updates if u.t > t_gap + 30.0]
    right = np.mean([src[keep[u.row]] == u.source and sl[keep[u.row]] == u.slit for u in after])
    # the clean star pulses: a blend (two sources in one pulse) is left out by design (tests/test_blends.py)
    stars = sum(1 for i in keep if sim.t[i] > t_gap + 30.0 and src[i] and src[i].startswith("HIP ")
                and not sim.blend[i])
    assert right > 0.95, f"{right:.3f} of the updates after the gap match the truth labels"
    assert len(after) > 0.9 * stars, f"{len(after)} updates after the gap for {stars} star pulses"


def test_stream_shows_the_set_so_far_while_it_arrives(runs, tmp_path):
    """``track - --stream`` with rows arriving at a pulse's pace: the updates of the set still arriving are shown
    (``"provisional": true``) before the set ends, each a short time after its pulse was written (the final lines
    come only at the set's end, about 14 s of pulses later), and they are the final updates. Reference: the
    writer's clock; the set's own final lines."""
    import json
    import subprocess
    import sys
    import threading
    import time

    from spintrack.filters.io.tape import format_tape

    sim, tape, cfg, _ = runs
    lines = format_tape(tape).splitlines(keepends=True)
    header = len(lines) - len(tape)
    first2 = header + int(np.flatnonzero(tape.set_id == 2)[0])          # the first line of set 2
    p = subprocess.Popen([sys.executable, "-m", "spintrack.filters.cli", "track", "-", "--stream", "--config",
                          str(CONFIG), "--free", ",".join(FREE), "--out", str(tmp_path / "s.json")],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
    seen = []                                  # (wall time, line)

    def read():
        for line in p.stdout:
            seen.append((time.perf_counter(), json.loads(line)))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    p.stdin.write("".join(lines[:first2 + 1]))        # set 1 and the first row of set 2: set 1 is tracked
    p.stdin.flush()
    deadline = time.perf_counter() + 240.0
    while not seen and time.perf_counter() < deadline:
        time.sleep(0.05)
    assert seen, "set 1's updates never came"
    written = {}
    n_live = 300                                       # then 300 rows of set 2 at a pulse's pace (5 ms)
    for k, line in enumerate(lines[first2 + 1:first2 + 1 + n_live]):
        p.stdin.write(line)
        p.stdin.flush()
        written[first2 + 1 + k - header] = time.perf_counter()
        time.sleep(0.005)
    time.sleep(1.0)
    live = [(w, x) for w, x in seen if x["provisional"]]
    p.stdin.write("".join(lines[first2 + 1 + n_live:]))
    p.stdin.close()
    assert p.wait(timeout=240) == 0, p.stderr.read()
    reader.join(timeout=10)
    final = {x["row"]: (x["source"], x["slit"]) for _, x in seen if not x["provisional"]}
    assert live, "no provisional line while set 2 arrived"
    delay = np.array([w - written[x["row"]] for w, x in live if x["row"] in written])
    assert delay.size > 0.5 * sum(1 for r in written if r in final), (delay.size, len(written))
    # shown while the set arrives: seconds before its end, not at it (the set's rows still to come are ~13 s of pulses)
    assert np.median(delay) < 1.0, f"provisional lines {np.median(delay):.3f} s after their pulses (median)"
    agree = np.mean([final.get(x["row"]) == (x["source"], x["slit"]) for _, x in live])
    assert agree > 0.98, agree
