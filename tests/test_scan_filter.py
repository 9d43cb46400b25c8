"""The batched whole-tape engine (spintrack.filters.scanner.scan_engine) against the per-pulse filter (issue 5, speed).

References: the per-pulse EKF/UKF of spintrack.filters.scanner.sequential on the same seeded ats3-day269 pass (the
engine must take the same association decisions on > 99.5 % of the pulses, the issue's requirement, and
land within a small fraction of a sigma of its estimates), the batch solver on the same associated pulses,
the truth labels of the simulation (noise pulses among the updates against the Poisson bound of noise
falling inside the gates), numpy/LAPACK for the vectorised linear algebra and the jax implementation of
the crossing azimuths.
"""
import dataclasses

import numpy as np
import pytest
from scipy.stats import poisson

from spintrack.filters.estimation import batch, observations
from spintrack.filters.scanner import scan_engine as sf
from spintrack.filters.scanner import sequential as sq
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
    init = sq.batch_initializer(cfg, FREE, labels=lambda rows: ([src[i] for i in rows], sl[rows]))
    return sim, simulation_to_tape(scenario, sim), cfg, init


def _d(k, a, b):
    return float(sq.wrap180(a - b)) if k == "s0_deg" else a - b


@pytest.fixture(scope="module")
def runs():
    """Seeded 2-set pass, labels + batch acquisition, diffuse prior (1e4 x the first set's covariance):
    both engines, EKF and UKF."""
    sim, tape, cfg, init = _sim(2691)
    out = {}
    for kind in ("ekf", "ukf"):
        st = sq.FilterSettings(kind=kind, process=sq.ProcessNoise.none())
        out[kind] = (sq.track_tape(tape, cfg, FREE, st, initializer=init, inflate=1e4),
                     sf.track_tape_scan(tape, cfg, FREE, st, initializer=init, inflate=1e4, smooth=True))
    return sim, tape, cfg, out


def test_same_estimates_and_associations_as_per_pulse(runs):
    _, tape, _, out = runs
    for kind, (ref, res) in out.items():
        rows_ref = [u.row for u in ref.updates]
        rows = [u.row for u in res.updates]
        differ = len(set(rows_ref) ^ set(rows))
        assert differ <= 0.005 * len(tape), f"{kind}: {differ} association decisions differ of {len(tape)} pulses"
        sig = ref.sigma()
        for k in FREE:
            d = _d(k, res.parameters[k], ref.parameters[k]) / sig[k]
            assert abs(d) < 0.05, f"{kind} {k}: scan - per-pulse = {d:.4f} sigma"
            r = res.sigma()[k] / sig[k]
            assert abs(r - 1) < 1e-3, f"{kind} {k}: sigma ratio {r:.5f}"
        nis_ref = np.array([u.nis for u in ref.updates])
        nis = np.array([u.nis for u in res.updates])
        assert abs(nis.mean() - nis_ref.mean()) < 0.01, f"{kind}: mean NIS {nis.mean():.4f} vs {nis_ref.mean():.4f}"


def test_agrees_with_batch_on_same_pulses(runs):
    sim, tape, cfg, out = runs
    truth = {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}
    for kind, (_, res) in out.items():
        sources = [None] * len(tape)
        slits = np.zeros(len(tape), dtype=np.int64)
        for u in res.updates:
            sources[u.row], slits[u.row] = u.source, u.slit
        obs = observations.observations_from_labels(tape, sources, slits, cfg, skip=())
        sol = batch.solve(obs, truth, FREE, sigma_us=cfg.sensor.transit_sigma_us, reject_k=None)
        for k in FREE:
            s = sol.sigma_apriori[k]
            d = _d(k, res.parameters[k], sol.parameters[k]) / s
            ds = _d(k, res.smoothed_parameters[k], sol.parameters[k]) / s
            # diffuse prior, no process noise: the filter reaches the batch optimum (as tests/test_sequential.py)
            assert abs(d) < 0.2, f"{kind} {k}: filter - batch = {d:.3f} sigma"
            assert abs(ds) < 0.05, f"{kind} {k}: smoother - batch = {ds:.3f} sigma"


def test_covariances_symmetric_positive_definite(runs):
    *_, out = runs
    for kind, (_, res) in out.items():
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
    st = sq.FilterSettings(kind="ekf", process=sq.ProcessNoise.none())
    for res in (sf.track_tape_scan(tape, cfg, FREE, st, initializer=init, inflate=100.0),):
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
    err = np.max(np.abs(sf.inv_spd(M) - ref) / np.sqrt(np.einsum("kii,kjj->kij", ref, ref)))
    assert err < 1e-9, f"inv_spd: {err:.2e}"
    Lr = np.linalg.cholesky(M)
    err = np.max(np.abs(sf.cholesky_lower(M) - Lr)) / np.max(np.abs(Lr))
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


def test_track_cli_engines_agree(runs, tmp_path):
    """``spintrack track --engine scan`` writes the same solution as the per-pulse engine (in its sigmas),
    and records the engine."""
    import json

    from spintrack.filters.cli.command import main
    from spintrack.filters.io.simulation import truth_document, write_json
    from spintrack.filters.io.tape import write_tape

    sim, tape, cfg, _ = runs
    write_tape(tmp_path / "tape.csv", tape)
    write_json(tmp_path / "truth.json", truth_document(sim))
    docs = {}
    for engine in ("scan", "per-pulse"):
        out = tmp_path / f"{engine}.json"
        assert main(["track", str(tmp_path / "tape.csv"), "--config", str(CONFIG), "--free", ",".join(FREE),
                     "--truth", str(tmp_path / "truth.json"), "--labels-from-truth", "--engine", engine,
                     "--out", str(out)]) == 0
        docs[engine] = json.loads(out.read_text())
    a, b = docs["scan"], docs["per-pulse"]
    assert a["engine"] == "scan" and b["engine"] == "per-pulse"
    assert a["n_used"] == b["n_used"], (a["n_used"], b["n_used"])
    for k in FREE:
        d = _d(k, a["filter_parameters"][k], b["filter_parameters"][k]) / b["filter_sigma"][k]
        assert abs(d) < 0.05, f"{k}: scan - per-pulse = {d:.4f} sigma"


def test_no_update_outside_its_acceptance_region(runs):
    """No pulse that fails the gate or the clutter likelihood-ratio test under its actual prior updates the
    state: every update's NIS is inside its recorded acceptance region (``nis_limit``: the gate, or where the
    clutter test applies ``2 (log P_D N + log f_w - log rate)``, the region where the source hypothesis wins),
    and that region is never wider than the chi-square gate."""
    *_, out = runs
    for kind, (_, res) in out.items():
        nis = np.array([u.nis for u in res.updates])
        lim = np.array([u.nis_limit for u in res.updates])
        worst = float(np.max(nis - lim))
        assert worst <= 1e-6, f"{kind}: an update {worst:.3g} past its acceptance region"
        assert np.all(lim <= res.filter.gate + 1e-12), f"{kind}: acceptance region wider than the gate"


def test_closed_form_gradient_matches_jax():
    """The numpy residual and gradient (chain rule by hand) against jax's reverse-mode autodiff of the same
    :func:`spintrack.filters.scanner.sequential.transit_residual`, over random parameters, times, directions and slits."""
    from spintrack.models.jaxconfig import jax, jnp

    rng = np.random.default_rng(5)
    M = 400
    q = (np.array([0.3, -0.2, 40.0, 600.0, 1e-3, 1e-6, 1.5, 62.0, 0.3])
         + rng.normal(size=(M, 9)) * [0.5, 0.5, 100.0, 1.0, 1e-3, 1e-7, 0.2, 0.5, 0.2])
    tau = rng.uniform(-1.0, 12.0, M)
    d = rng.normal(size=(M, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    slit = rng.integers(0, 3, M).astype(float)
    r, G = sf.residual_gradient(list(q.T), tau, d, slit)
    rj, Gj = jax.vmap(jax.value_and_grad(lambda qq, t, dd, sl: sq.transit_residual(jnp, qq, t, dd, sl)))(q, tau, d, slit)
    err_r = float(np.max(np.abs(r - np.asarray(rj))))
    err_g = float(np.max(np.abs(G - np.asarray(Gj)) / np.max(np.abs(np.asarray(Gj)), axis=0)))
    assert err_r < 1e-12, f"residual differs by {err_r:.2e} s"
    assert err_g < 1e-12, f"gradient differs by {err_g:.2e} of its column scale"
    # one state for every row, the axis terms per source (the engine's first linearisation of a set), and a
    # subset of the columns: the same numbers as the per-row evaluation
    src = rng.integers(0, 40, M)
    q0 = list(q[0])
    r1, G1 = sf.residual_gradient(q0, tau, d[src], slit)
    r2, G2 = sf.residual_gradient(q0, tau, d[:40], slit, columns=(0, 1, 2, 3, 4, 7, 8), source=src)
    assert np.allclose(r2, r1, rtol=1e-14, atol=0) and np.allclose(G2, G1[:, [0, 1, 2, 3, 4, 7, 8]], rtol=1e-13, atol=0)


def test_history_and_update_records_as_the_filter_builds_them(runs):
    """The engine's history (built from its arrays) equals :attr:`Filter.history`'s own conversion of the raw
    per-update lists; the lazily created Update records behave as a list and point into that history."""
    *_, out = runs
    res = out["ekf"][1]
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


def test_fixed_point_fallback_reproduces_per_pulse(runs, monkeypatch):
    """Sets whose associations do not settle fall back to the exact fixed point of the per-pulse filter
    (forced here for every set): the per-pulse engine's associations exactly, its estimates to 0.01 sigma."""
    sim, tape, cfg, out = runs
    ref = out["ekf"][0]
    monkeypatch.setattr(sf, "ONE_PASS_SETTLED", -1.0)
    src, sl = list(sim.source), np.asarray(sim.slit)
    init = sq.batch_initializer(cfg, FREE, labels=lambda rows: ([src[i] for i in rows], sl[rows]))
    res = sf.track_tape_scan(tape, cfg, FREE, sq.FilterSettings(kind="ekf", process=sq.ProcessNoise.none()),
                             initializer=init, inflate=1e4)
    differ = len({u.row for u in ref.updates} ^ {u.row for u in res.updates})
    assert differ == 0, f"{differ} associations differ from the per-pulse engine"
    sig = ref.sigma()
    worst = max(abs(_d(k, res.parameters[k], ref.parameters[k])) / sig[k] for k in FREE)
    assert worst < 0.01, f"fixed point vs per-pulse: {worst:.4f} sigma"


@pytest.mark.parametrize("spread_s", [100.0, 7200.0])
def test_set_directions_against_sky(spread_s):
    """The engine's sky directions (one node for a short pass, interpolated nodes for a long one; planets at
    each set's time) against :meth:`spintrack.filters.scanner.sequential.Sky.directions` at each set's time: the module
    docstring's bounds, 0.009 arcsec (one node over 60 s either side) and 5e-4 arcsec (interpolation), and
    the same computation for the planets (1e-6 arcsec)."""
    cfg = load_config(CONFIG)
    scenario = load_scenario("ats3-day269")
    sky = sq.Sky(scenario.epoch, cfg, FixedAxis.spin_axis(scenario.attitude))
    n_star = len(sky.star_names)
    keep = np.concatenate([np.arange(0, n_star, 3), n_star + np.arange(len(sky.planets))])
    times = {s: 30.0 + spread_s * f for s, f in zip(range(1, 6), (0.0, 0.31, 0.52, 0.77, 1.0))}   # off the nodes
    got = sf.set_directions(sky, keep, times)
    bound = {100.0: 0.009, 7200.0: 5e-4}[spread_s]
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
    got = sf._first_at_least(t, after, 1.0)
    ref = np.array([next((k for k in range(t.size) if t[k] - a >= 1.0), t.size) for a in after])
    assert np.array_equal(got, ref)


def test_a_gap_in_the_data_is_not_a_divergence():
    """A 30 s gap from the middle of a data set into a later one (the issue's robustness case): no pulses arrive,
    so no filter can associate the transits predicted meanwhile. Reference: the per-pulse tracker on the same rows, which does
    not diverge there; the scan engine must not either, and must take the same updates."""
    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=4)
    sim = simulate(scenario, 31)
    tape, cfg = simulation_to_tape(scenario, sim), load_config(CONFIG)
    t_gap = float(np.min(tape.t[tape.set_id == 2])) + 5.0         # the pass resumes in set 4
    keep = np.flatnonzero((tape.t < t_gap) | (tape.t > t_gap + 30.0))
    sub = tape.select(keep)
    src, sl = list(sim.source), np.asarray(sim.slit)
    init_sub = sq.batch_initializer(cfg, FREE, labels=lambda rows: ([src[keep[i]] for i in rows], sl[keep[rows]]))
    st = sq.FilterSettings()
    ref = sq.track_tape(sub, cfg, FREE, st, initializer=init_sub)
    res = sf.track_tape_scan(sub, cfg, FREE, st, initializer=init_sub)
    diverged = [e for e in res.events if e["event"] == "divergence"]
    assert not [e for e in ref.events if e["event"] == "divergence"]
    assert not diverged, diverged
    rows_ref, rows = {u.row for u in ref.updates}, {u.row for u in res.updates}
    assert len(rows_ref ^ rows) <= 0.005 * len(rows_ref)
