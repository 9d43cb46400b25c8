"""Benchmark of the sequential filters (issue 5).

* Agreement: ats3-day269 (``SPINTRACK_BENCH_TRACK_SETS`` sets, default 8), EKF and UKF without process
  noise, diffuse prior (1e4 x the first set's covariance): final estimate at the epoch and the RTS
  smoothed one against the batch solution of the same associated pulses, in batch sigmas.
* Consistency: ``SPINTRACK_BENCH_PASSES`` seeded 2-set passes (default 20; the issue asks 100) at 50
  noise pulses/s with the spin acceleration of the scenario: mean NIS per pass inside its 95 % bounds,
  final NEES, and the pooled NEES over passes against chi2(n_passes x dim) bounds.
* Robustness: 30 s gap, initial spin rate 0.5 % wrong (recovered by divergence + re-identification),
  300 noise pulses/s.
* Speed: pulses per second through the EKF whole tape and one pulse at a time (``Tracker.push``), UKF,
  association included, initialisation excluded (``initial=``); the peer: filterpy's
  UnscentedKalmanFilter with plain numpy fx/hx of the same model on the same associated pulses.
* Scan engine (:mod:`spintrack.filters.scanner.scan_engine`, the whole-tape path): pulses per second for EKF and UKF on
  the same 4-set tape and on the scenario's 8 sets, association and sky included, initialisation
  excluded, against the per-pulse engine's estimates in the same run (max |difference| in sigma, rows
  associated differently) and the filterpy peer's updates per second.
"""
from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]


def _sim(n_sets, seed, **changes):
    from spintrack.filters.io.simulation import simulation_to_tape
    from spintrack.filters.io.config import load_config
    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.models.paths import data_dir
    from spintrack.models.simulator import simulate

    scenario = dataclasses.replace(load_scenario("ats3-day269"), n_sets=n_sets, **changes)
    sim = simulate(scenario, seed)
    return sim, simulation_to_tape(scenario, sim), load_config(data_dir() / "sensors" / "ats3-scns.toml")


def _labels_init(cfg, sim):
    from spintrack.filters.scanner.tracker import batch_initializer

    src, sl = list(sim.source), np.asarray(sim.slit)
    return batch_initializer(cfg, FREE, labels=lambda rows: ([src[i] for i in rows], sl[rows]))


def _d(k, a, b):
    from spintrack.filters.estimation.kalman import wrap180

    return float(wrap180(a - b)) if k == "s0_deg" else a - b


def agreement(n_sets=8, seed=269):
    from spintrack.filters.estimation import batch, observations
    from spintrack.filters.scanner.state import FilterSettings, ProcessNoise
    from spintrack.filters.scanner.tracker import track_tape

    sim, tape, cfg = _sim(n_sets, seed)
    truth = {k: v for k, v in sim.truth["parameters"].items() if k not in ("ra_deg", "dec_deg")}
    out = {}
    for kind in ("ekf", "ukf"):
        res = track_tape(tape, cfg, FREE, FilterSettings(kind=kind, process=ProcessNoise.none()),
                         initializer=_labels_init(cfg, sim), inflate=1e4, smooth=True)
        sources = [None] * len(tape)
        slits = np.zeros(len(tape), dtype=np.int64)
        for u in res.updates:
            sources[u.row], slits[u.row] = u.source, u.slit
        obs = observations.observations_from_labels(tape, sources, slits, cfg, skip=())
        # the same fixed parameters as the filter (sdddot: the initialisation's value, not the truth's
        # 2.2e-9 deg/s^3, which over 8 sets moves sddot by 0.3 sigma)
        start = {**truth, **{k: res.parameters[k] for k in truth if k not in FREE}}
        sol = batch.solve(obs, start, FREE, sigma_us=30.0, reject_k=None)
        f = max(abs(_d(k, res.parameters[k], sol.parameters[k])) / sol.sigma_apriori[k] for k in FREE)
        s = max(abs(_d(k, res.smoothed_parameters[k], sol.parameters[k])) / sol.sigma_apriori[k] for k in FREE)
        out[kind] = (f, s, len(res.updates))
    return out


def consistency(n_passes=20, noise_rate=50.0, kinds=("ekf", "ukf"), seed0=1000, inflate=100.0, clutter_test=True):
    """Seeded 2-set passes at ``noise_rate`` spurious pulses/s, the scenario's spin acceleration
    (sddot 1.37e-4 deg/s^2, free) and its sdddot (2.2e-9 deg/s^3, fixed at 0 by the filter: 1e-8 s
    over a pass). Mean NIS pooled over every update of every pass and mean final NEES over passes,
    each against its two-sided 95 % chi-square bound. ``inflate``: the initial covariance is the
    first set's batch covariance times this (track's default 100; with a diffuse 1e4 about 12 % of
    the passes diverge in their first seconds -- ambiguous association of a millisecond-wide
    prediction among 50 noise pulses/s -- and never re-acquire within the 2-set pass).
    The gate (0.999) truncates the NIS: its expected mean is then 0.988, not 1."""
    from scipy.stats import chi2

    from spintrack.filters.scanner.state import FilterSettings, ProcessNoise
    from spintrack.filters.scanner.tracker import track_tape
    from spintrack.filters.estimation.consistency import mean_bounds95

    out = {}
    runs = {k: {"nis": [], "nis_inside": 0, "nees": [], "noise_updates": 0, "updates": 0} for k in kinds}
    for seed in range(n_passes):
        sim, tape, cfg = _sim(2, seed0 + seed, noise_rate_hz=noise_rate)
        truth = {k: v for k, v in sim.truth["parameters"].items()}
        for kind in kinds:
            r = runs[kind]
            try:
                res = track_tape(tape, cfg, FREE, FilterSettings(kind=kind, process=ProcessNoise.none(),
                                                                 clutter_test=clutter_test),
                                 initializer=_labels_init(cfg, sim), inflate=inflate)
            except RuntimeError as exc:          # never acquired: counted, not averaged
                r.setdefault("failed", []).append((seed0 + seed, str(exc)[:200]))
                continue
            r["divergences"] = r.get("divergences", 0) + sum(1 for e in res.events if e["event"] == "divergence")
            nis = np.array([u.nis for u in res.updates])
            lo, hi = mean_bounds95(nis.size)
            r["nis_inside"] += lo <= nis.mean() <= hi
            r["nis"].append(nis)
            r["updates"] += nis.size
            r["noise_updates"] += sum(1 for u in res.updates if sim.source[u.row] is None)
            e = np.array([_d(k, res.parameters[k], truth[k]) for k in FREE])
            r["nees"].append(float(e @ np.linalg.solve(res.covariance, e)))
    n = len(FREE)
    for kind, r in runs.items():
        allnis = np.concatenate(r["nis"])
        lo, hi = mean_bounds95(allnis.size)
        m = len(r["nees"])
        nlo, nhi = chi2.ppf([0.025, 0.975], m * n) / m
        out[kind] = {"passes": len(r["nees"]), "nis_mean": float(allnis.mean()), "nis_bounds95": (lo, hi),
                     "nis_passes_inside95": int(r["nis_inside"]), "nees_mean": float(np.mean(r["nees"])),
                     "nees_bounds95": (float(nlo), float(nhi)), "nees_dim": n,
                     "noise_fraction_of_updates": r["noise_updates"] / max(r["updates"], 1),
                     "divergences": r.get("divergences", 0), "failed": r.get("failed", [])}
    return out


def robustness(seed=31, gap_s=30.0, spin_error=0.005, noise_rate=300.0, n_sets=6, clutter_test=True):
    """One pass of ``n_sets`` sets with ``noise_rate`` spurious pulses/s, the rows of a ``gap_s`` gap
    removed (from the middle of set 3), and the filter started from a spin rate ``spin_error`` wrong
    (the rest from set 1's batch solution): the tracker must notice, re-acquire (identification by
    labels + batch of the next set) and end with the accuracy of a clean start on the same tape.
    ``clutter_test`` (default on): the likelihood-ratio test against the measured clutter density (at 300 noise
    pulses/s without it 15 % of the updates are wrong pulses and the clean start diverges after
    the gap). Both engines: the per-pulse tracker (keys ``clean``, ``wrong spin``) and the scan engine, the
    default of ``track`` for a tape file (``scan clean``, ``scan wrong spin``)."""
    from spintrack.filters.scanner.scan_engine import track_tape_scan
    from spintrack.filters.scanner.state import FilterSettings
    from spintrack.filters.scanner.tracker import batch_initializer, track_tape

    sim, tape, cfg = _sim(n_sets, seed, noise_rate_hz=noise_rate)
    truth = {k: v for k, v in sim.truth["parameters"].items()}
    t_gap = float(np.min(tape.t[tape.set_id == 3])) + 5.0
    keep = np.flatnonzero((tape.t < t_gap) | (tape.t > t_gap + gap_s))
    sub = tape.select(keep)
    init = _labels_init(cfg, sim)
    src = list(sim.source)
    sl = np.asarray(sim.slit)
    init_sub = batch_initializer(cfg, FREE, labels=lambda rows: ([src[keep[i]] for i in rows], sl[keep[rows]]))
    rows1 = np.flatnonzero(sub.set_id == 1)
    (p, cov), info = init_sub(sub.select(rows1), rows1)
    out = {"gap_s": gap_s, "noise_rate_hz": noise_rate, "spin_error": spin_error, "pulses": int(len(sub))}
    starts = (("clean", dict(p)), ("wrong spin", {**p, "sdot_deg_s": p["sdot_deg_s"] * (1 + spin_error)}))
    runs = [(name, track_tape, start) for name, start in starts]
    runs += [("scan " + name, track_tape_scan, start) for name, start in starts]
    for name, engine, start in runs:
        res = engine(sub, cfg, FREE, FilterSettings(clutter_test=clutter_test), initializer=init_sub,
                     initial=(start, cov, info["sources"], info["counts"]), inflate=100.0)
        e = np.array([_d(k, res.parameters[k], truth[k]) for k in FREE])
        sig = np.sqrt(np.diag(res.covariance))
        out[name] = {"nees": float(e @ np.linalg.solve(res.covariance, e)), "max_abs_err_sigma": float(np.max(np.abs(e / sig))),
                     "sigma_s0_arcsec": float(sig[FREE.index("s0_deg")] * 3600), "updates": len(res.updates),
                     "divergences": sum(1 for ev in res.events if ev["event"] == "divergence"),
                     "events": [(ev["event"], round(float(ev["t"]), 2)) for ev in res.events],
                     "wrong_labels": float(np.mean([sim.source[keep[u.row]] != u.source or sim.slit[keep[u.row]] != u.slit
                                                    for u in res.updates]))}
    return out


def _speed_setup(seed=7, n_sets=4):
    sim, tape, cfg = _sim(n_sets, seed)
    init = _labels_init(cfg, sim)
    rows = np.flatnonzero(tape.set_id == 1)
    (p, cov), info = init(tape.select(rows), rows)
    return sim, tape, cfg, (p, cov, info["sources"])


def speed(seed=7, repeats=3):
    """Pulses per second, association included, initialisation excluded (``initial=`` from set 1's
    batch solution and its identified sources), after one warm-up pass (jit compilation).
    ``stream``: rows pushed one at a time through :meth:`Tracker.push` as they would arrive;
    ``file``: :func:`track_tape` on the whole tape (the same per-pulse path). Best of ``repeats``."""
    from spintrack.filters.scanner.state import FilterSettings
    from spintrack.filters.scanner.tracker import Tracker, track_tape

    sim, tape, cfg, initial = _speed_setup(seed)
    rows = list(zip(tape.set_id.tolist(), tape.t.tolist(), tape.kind.tolist(), tape.width.tolist()))
    out = {"pulses": int(np.sum(tape.kind == "pulse")), "rows": len(rows)}
    for kind in ("ekf", "ukf"):
        settings = FilterSettings(kind=kind)
        track_tape(tape, cfg, FREE, settings, initial=initial)      # warm-up (jit, ephemeris)
        best_f = best_s = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = track_tape(tape, cfg, FREE, settings, initial=initial)
            best_f = min(best_f, time.perf_counter() - t0)
            tr = Tracker(tape.epoch, cfg, FREE, settings, initial=initial)
            t0 = time.perf_counter()
            for i, (sid, t, k, w) in enumerate(rows):
                tr.push(sid, t, k, w, i)
            tr.finish()
            best_s = min(best_s, time.perf_counter() - t0)
        out[kind + "_file"] = res.n_pulses / best_f
        out[kind + "_stream"] = res.n_pulses / best_s
        out[kind + "_updates"] = len(res.updates)
        out[kind + "_tracker"] = tr
    return out, tape, cfg, initial


def filterpy_peer(sp, tape, cfg, initial, alpha=None):
    """filterpy's own UnscentedKalmanFilter (MerweScaledSigmaPoints, same alpha/beta/kappa) with plain
    numpy ``fx`` (the Taylor transition) and ``hx`` (the predicted pulse time of the associated source
    and slit, :func:`spintrack.filters.scanner.measurement.transit_residual` with numpy), driven pulse by pulse over the
    pulses our UKF associated, same initial state, process and timing noise. Returns its updates per
    second, ours (all pulses and association included, per associated pulse) and the two final
    estimates' difference in our sigmas. ``alpha``: the peer's sigma-point spread (default ours,
    1e-3). At 1e-3 filterpy's unscented *prediction* (the transition through sigma points with weights
    ~1e6, azimuth terms of 1e4 deg) loses precision by cancellation and drifts by a few sigma over a
    pass; ours predicts with the exact linear ``F P F^T + Q``; at alpha 0.1 the two agree to 1e-4
    sigma."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    from spintrack.filters.estimation.kalman import wrap180
    from spintrack.filters.scanner.measurement import PARAM_ORDER, transit_residual
    from spintrack.filters.scanner.state import process_covariance, state_from_epoch, taylor_shift

    tr = sp["ukf_tracker"]
    f = tr.filter
    L = f.layout
    seg = tr.segments[-1]
    st0 = state_from_epoch(L, initial[0], np.asarray(initial[1]) * tr.inflate, seg.start_t)
    fixed = st0.params(L)
    settings = f.settings
    n = L.n
    kappa = 3.0 - n if settings.ukf_kappa is None else settings.ukf_kappa
    pts = MerweScaledSigmaPoints(n, alpha=settings.ukf_alpha if alpha is None else alpha, beta=settings.ukf_beta, kappa=kappa)
    tail = st0.chain[L.nc:]

    def fx(x, dt):
        y = x.copy()
        y[L.i_chain] = (taylor_shift(4, dt) @ np.concatenate([x[L.i_chain], tail]))[:L.nc]
        return y

    def hx(x, direction, slit_index):
        q = [x[L.index[k]] if k in L.index else fixed[k] for k in PARAM_ORDER]
        return np.array([-transit_residual(np, q, 0.0, direction, slit_index)])   # predicted - observed time

    ukf = UnscentedKalmanFilter(dim_x=n, dim_z=1, dt=0.0, hx=hx, fx=fx, points=pts)
    ukf.x = st0.x.copy()
    ukf.P = st0.P.copy()
    ukf.R = np.array([[f.R]])
    names = tr.sky.names
    keep = list(seg.keep)
    dirs = {}
    jobs = []
    for u in f.updates:
        if u.set_id not in dirs:
            dirs[u.set_id] = tr.sky.directions(u.set_id, tr.first_t[u.set_id] + 12.5 * 360.0 / f.spin_rate_deg_s)
        jobs.append((u.t, dirs[u.set_id][names.index(u.source)], u.slit - 1))
    assert keep is not None
    t_prev = seg.start_t
    t0 = time.perf_counter()
    for t, d, j in jobs:
        dt = t - t_prev
        ukf.Q = process_covariance(L, settings.process, dt)
        ukf.predict(dt=dt)
        ukf.update(np.array([0.0]), direction=d, slit_index=j)
        t_prev = t
    dt_peer = time.perf_counter() - t0
    peer_rate = len(jobs) / dt_peer
    ours = sp["ukf_stream"] * sp["ukf_updates"] / sp["pulses"]        # associated pulses per second, ours
    st = f.state
    diff = ukf.x - st.x
    if L.i_s is not None:
        diff[L.i_s] = wrap180(diff[L.i_s])
    return {"peer_updates_per_s": peer_rate, "ours_updates_per_s": ours, "speedup": ours / peer_rate,
            "ours_pulses_per_s": sp["ukf_stream"], "max_diff_sigma": float(np.max(np.abs(diff) / np.sqrt(np.diag(st.P)))),
            "updates": len(jobs)}


def scan_speed(seed=7, repeats=10, n_sets=(4, 8)):
    """The whole-tape scan engine: pulses per second (best of ``repeats`` after a warm-up for the jit
    compilations, and the median; wall clock, and the process's CPU time alongside, since the 2-core machine
    is shared), association and sky directions included, initialisation excluded (``initial=`` from set 1's
    batch solution, its sources and detection counts); the per-pulse engine timed in the same run (best of 1
    after its warm-up) and the load average at the time; its agreement with the per-pulse engine on the same
    tape: max |scan - per-pulse| / sigma over the free parameters and the rows associated differently. The
    timed region ends with :func:`track_tape_scan`'s result; its Update records and its history are built
    when first read (:class:`spintrack.filters.scanner.records.LazyUpdates`, :class:`spintrack.filters.scanner.results.LazyHistory`):
    ``pulses_per_s_records`` includes building both."""
    from spintrack.filters.scanner.scan_engine import track_tape_scan
    from spintrack.filters.scanner.state import FilterSettings
    from spintrack.filters.scanner.tracker import track_tape

    out = {}
    for ns in n_sets:
        sim, tape, cfg = _sim(ns, seed)
        init = _labels_init(cfg, sim)
        rows = np.flatnonzero(tape.set_id == 1)
        (p, cov), info = init(tape.select(rows), rows)
        initial = (p, cov, info["sources"], info["counts"])
        n_p = int(np.sum(tape.kind == "pulse"))
        for kind in ("ekf", "ukf"):
            settings = FilterSettings(kind=kind)
            track_tape(tape, cfg, FREE, settings, initial=initial)                   # warm-up (jit, tables)
            t0 = time.perf_counter()
            ref = track_tape(tape, cfg, FREE, settings, initial=initial)
            per_pulse = n_p / (time.perf_counter() - t0)
            track_tape_scan(tape, cfg, FREE, settings, initial=initial)              # warm-up (jit)
            best = best_cpu = best_rec = np.inf
            walls = []
            for _ in range(repeats):
                t0, c0 = time.perf_counter(), time.process_time()
                res = track_tape_scan(tape, cfg, FREE, settings, initial=initial)
                t1, c1 = time.perf_counter(), time.process_time()
                len(res.updates[:1])                                                 # the Update records
                len(res.history["P_post"])                                           # and the history
                best_rec = min(best_rec, time.perf_counter() - t0)
                best, best_cpu = min(best, t1 - t0), min(best_cpu, c1 - c0)
                walls.append(t1 - t0)
            sig = ref.sigma()
            diff = max(abs(_d(k, res.parameters[k], ref.parameters[k])) / sig[k] for k in FREE)
            rows_ref = {u.row for u in ref.updates}
            rows_scan = {u.row for u in res.updates}
            out[(ns, kind)] = {"pulses": n_p, "pulses_per_s": n_p / best, "pulses_per_s_cpu": n_p / best_cpu,
                               "pulses_per_s_median": n_p / float(np.median(walls)),
                               "pulses_per_s_records": n_p / best_rec, "per_pulse_pulses_per_s": per_pulse,
                               "load_average": os.getloadavg()[0], "updates": len(res.updates),
                               "updates_per_s": len(res.updates) / best, "max_diff_sigma": diff,
                               "rows_differ": len(rows_ref ^ rows_scan)}
    return out


def _speed_rows():
    sp, tape, cfg, initial = speed()
    peer = filterpy_peer(sp, tape, cfg, initial)
    peer["max_diff_sigma_alpha_0.1"] = filterpy_peer(sp, tape, cfg, initial, alpha=0.1)["max_diff_sigma"]
    peer["scan"] = scan_speed()
    return sp, peer


def main():
    sets = int(os.environ.get("SPINTRACK_BENCH_TRACK_SETS", "8"))
    passes = int(os.environ.get("SPINTRACK_BENCH_PASSES", "20"))
    a = agreement(sets)
    for k, (f, s, n) in a.items():
        print(f"agreement {k}: {sets} sets, {n} updates: filter max |d|/sigma {f:.4f}, smoother {s:.4f}")
    sp, peer = _speed_rows()
    print("speed", {k: v for k, v in sp.items() if not k.endswith("_tracker")})
    print("filterpy peer", {k: v for k, v in peer.items() if k != "scan"})
    for (ns, kind), r in peer["scan"].items():
        print(f"scan engine {kind} {ns} sets: {r['pulses_per_s']:.0f} pulses/s (median {r['pulses_per_s_median']:.0f}, "
              f"CPU time {r['pulses_per_s_cpu']:.0f}, with the Update records and the history "
              f"{r['pulses_per_s_records']:.0f}; per-pulse engine "
              f"{r['per_pulse_pulses_per_s']:.0f}; load average {r['load_average']:.1f}; {r['pulses']} pulses, "
              f"{r['updates']} updates), vs per-pulse max {r['max_diff_sigma']:.4f} sigma, {r['rows_differ']} rows "
              f"differ; filterpy peer ratio {r['updates_per_s'] / peer['peer_updates_per_s']:.1f} x")
    print("robustness", robustness())
    print("consistency", consistency(passes))


if __name__ == "__main__":
    main()


def bench_sequential():
    """Rows for run_all.py (docs/performance.md)."""
    sets = int(os.environ.get("SPINTRACK_BENCH_TRACK_SETS", "8"))
    passes = int(os.environ.get("SPINTRACK_BENCH_PASSES", "20"))
    a = agreement(sets)
    rows = [(f"Filter vs batch, same pulses, ats3-day269 {sets} sets ({k.upper()})",
             f"filter {f:.4f} sigma, smoother {s:.4f} sigma", f"{n} updates, 7 free, no process noise",
             "0.2 / 0.05 sigma") for k, (f, s, n) in a.items()]
    sp, peer = _speed_rows()
    rows.append(("Tracking speed, streaming one pulse at a time (EKF / UKF)",
                 f"{sp['ekf_stream']:.0f} / {sp['ukf_stream']:.0f} pulses/s",
                 "Tracker.push, association included, initialisation excluded", ">= 20,000 / 5,000"))
    rows.append(("Tracking speed, whole tape (EKF / UKF)", f"{sp['ekf_file']:.0f} / {sp['ukf_file']:.0f} pulses/s",
                 "same per-pulse path as streaming", ">= 200,000 / 50,000"))
    rows.append(("UKF vs filterpy UnscentedKalmanFilter (numpy fx/hx), same associated pulses",
                 f"{peer['speedup']:.1f} x ({peer['ours_updates_per_s']:.0f} vs {peer['peer_updates_per_s']:.0f} updates/s)",
                 f"final estimates differ by {peer['max_diff_sigma']:.2f} sigma at alpha 1e-3 (filterpy's "
                 f"sigma-point prediction loses precision), {peer['max_diff_sigma_alpha_0.1']:.4f} at 0.1", "report"))
    for ns in sorted({k[0] for k in peer["scan"]}):
        e, u = peer["scan"][(ns, "ekf")], peer["scan"][(ns, "ukf")]
        rows.append((f"Tracking speed, whole tape, scan engine ({ns} sets; EKF / UKF)",
                     f"{e['pulses_per_s']:.0f} / {u['pulses_per_s']:.0f} pulses/s (best of 10; median "
                     f"{e['pulses_per_s_median']:.0f} / {u['pulses_per_s_median']:.0f})",
                     f"spintrack.filters.scanner.scan_engine, association and sky included, initialisation excluded; with the "
                     f"Update records and the history built {e['pulses_per_s_records']:.0f} / "
                     f"{u['pulses_per_s_records']:.0f}; CPU time "
                     f"{e['pulses_per_s_cpu']:.0f} / {u['pulses_per_s_cpu']:.0f}, per-pulse engine in the same run "
                     f"{e['per_pulse_pulses_per_s']:.0f} / {u['per_pulse_pulses_per_s']:.0f}, load average "
                     f"{e['load_average']:.1f}; vs per-pulse "
                     f"max {max(e['max_diff_sigma'], u['max_diff_sigma']):.4f} sigma, "
                     f"{e['rows_differ'] + u['rows_differ']} rows associated differently; UKF vs filterpy "
                     f"{u['updates_per_s'] / peer['peer_updates_per_s']:.1f} x (updates/s)", ">= 200,000 / 50,000"))
    rb = robustness()
    for eng, pre in (("per-pulse", ""), ("scan", "scan ")):
        w, c_ = rb[pre + "wrong spin"], rb[pre + "clean"]
        rows.append((f"Robustness ({eng} engine): 30 s gap, spin rate 0.5 % wrong, 300 noise pulses/s",
                     f"final NEES {w['nees']:.1f} (clean start {c_['nees']:.1f}), sigma(s0) "
                     f"{w['sigma_s0_arcsec']:.1f} (clean {c_['sigma_s0_arcsec']:.1f}) arcsec, {w['divergences']} "
                     f"divergence(s) ({c_['divergences']} from the clean start), {w['updates']} updates",
                     "dim 7", "same accuracy"))
    c = consistency(passes)
    for kind, r in c.items():
        rows.append((f"Consistency over {r['passes']} seeded passes ({kind.upper()}, 50 noise pulses/s, sddot)",
                     f"mean NIS {r['nis_mean']:.3f} ({r['nis_bounds95'][0]:.3f}-{r['nis_bounds95'][1]:.3f}); "
                     f"mean NEES {r['nees_mean']:.2f} ({r['nees_bounds95'][0]:.2f}-{r['nees_bounds95'][1]:.2f})",
                     f"{r['nis_passes_inside95']}/{r['passes']} passes with NIS inside", "inside 95 % bounds"))
    return rows
