"""Benchmark of the sequential filters (issues 5 and 13), on the one engine
(:mod:`spintrack.filters.scanner.scan_engine`: rows in, a data set tracked when it ends).

* Agreement: ats3-day269 (``SPINTRACK_BENCH_TRACK_SETS`` sets, default 8), EKF and UKF without process
  noise, diffuse prior (1e4 x the first set's covariance): final estimate at the epoch and the RTS
  smoothed one against the batch solution of the same associated pulses, in batch sigmas.
* Consistency: ``SPINTRACK_BENCH_PASSES`` seeded 2-set passes (default 20; the issue asks 100,
  :mod:`tests.benchmarks.bench_consistency` runs them) at 50 noise pulses/s with the spin acceleration of the
  scenario: mean NIS per pass inside its 95 % bounds, final NEES, and the pooled NEES over passes.
* Robustness: 30 s gap, initial spin rate 0.5 % wrong (recovered by divergence + re-identification),
  300 noise pulses/s; the final estimate against the truth, and against a clean start on the same tape.
* Speed: pulses per second, EKF and UKF, association and sky included, initialisation excluded
  (``initial=``): the whole tape (:func:`track_tape`, best of ``repeats`` and the median, wall and CPU time) and
  the rows pushed one at a time (:meth:`ScanTracker.push`, the streaming path), on 4 and 8 sets; the
  estimate against the batch solution of the same associated pulses (max |difference| in batch sigmas) and
  the stream's result against the whole tape's (bit-identical). The peer: filterpy's UnscentedKalmanFilter with
  plain numpy fx/hx of the same model on the same associated pulses; ratio of our UKF updates/s to filterpy's
  in the same run. :mod:`tests.benchmarks.bench_engine` compares with the old code (two engines).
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


def _batch_of(res, tape, cfg, truth):
    """The batch solution of the pulses the filter associated, with their labels (the same fixed parameters as
    the filter: sdddot at the initialisation's value, not the truth's 2.2e-9 deg/s^3, which over 8 sets moves
    sddot by 0.3 sigma)."""
    from spintrack.filters.estimation import batch
    from spintrack.filters.estimation.observations import observations_from_labels

    sources = [None] * len(tape)
    slits = np.zeros(len(tape), dtype=np.int64)
    for u in res.updates:
        sources[u.row], slits[u.row] = u.source, u.slit
    obs = observations_from_labels(tape, sources, slits, cfg, skip=())
    truth = {k: v for k, v in truth.items() if k not in ("ra_deg", "dec_deg")}
    start = {**truth, **{k: res.parameters[k] for k in truth if k not in FREE}}
    return batch.solve(obs, start, FREE, sigma_us=30.0, reject_k=None)


def _vs_batch(params, sol):
    return max(abs(_d(k, params[k], sol.parameters[k])) / sol.sigma_apriori[k] for k in FREE)


def _nees(res, truth):
    e = np.array([_d(k, res.parameters[k], truth[k]) for k in FREE])
    return float(e @ np.linalg.solve(res.covariance, e))


def agreement(n_sets=8, seed=269):
    """The filter (and its RTS smoother) against the batch solution of the same associated pulses: max |d| in
    batch sigmas, EKF and UKF, no process noise, diffuse prior (1e4 x set 1's covariance)."""
    from spintrack.filters.scanner.scan_engine import track_tape
    from spintrack.filters.scanner.state import FilterSettings, ProcessNoise

    sim, tape, cfg = _sim(n_sets, seed)
    out = {}
    for kind in ("ekf", "ukf"):
        res = track_tape(tape, cfg, FREE, FilterSettings(kind=kind, process=ProcessNoise.none()),
                         initializer=_labels_init(cfg, sim), inflate=1e4, smooth=True)
        sol = _batch_of(res, tape, cfg, sim.truth["parameters"])
        out[kind] = (_vs_batch(res.parameters, sol), _vs_batch(res.smoothed_parameters, sol), len(res.updates))
    return out


def consistency(n_passes=20, noise_rate=50.0, kinds=("ekf", "ukf"), seed0=1000, inflate=100.0, clutter_test=True):
    """Seeded 2-set passes at ``noise_rate`` spurious pulses/s, the scenario's spin acceleration
    (sddot 1.37e-4 deg/s^2, free) and its sdddot (2.2e-9 deg/s^3, fixed at 0 by the filter: 1e-8 s
    over a pass). Mean NIS pooled over every update of every pass and mean final NEES over passes,
    each against its two-sided 95 % chi-square bound. ``inflate``: the initial covariance is the
    first set's batch covariance times this (track's default 100).
    The gate (0.999) truncates the NIS: its expected mean is then 0.988, not 1
    (:mod:`tests.benchmarks.bench_consistency` has the gated bounds and the initial state drawn from the prior)."""
    from scipy.stats import chi2

    from spintrack.filters.estimation.consistency import mean_bounds95
    from spintrack.filters.scanner.scan_engine import track_tape
    from spintrack.filters.scanner.state import FilterSettings, ProcessNoise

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
            r["nees"].append(_nees(res, truth))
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


def robustness(seed=31, gap_s=30.0, spin_error=0.005, noise_rate=300.0, n_sets=6, clutter_test=True,
               kinds=("ekf", "ukf")):
    """One pass of ``n_sets`` sets with ``noise_rate`` spurious pulses/s, the rows of a ``gap_s`` gap
    removed (from the middle of set 3), and the filter started from a spin rate ``spin_error`` wrong
    (the rest from set 1's batch solution): the tracker must notice, re-acquire (identification by
    labels + batch of the next set) and end with the accuracy of a clean start on the same tape
    (keys ``(kind, "clean")`` and ``(kind, "wrong spin")``), its final estimate against the truth (NEES) and
    against the batch solution of the pulses it associated. ``clutter_test`` (default on): the likelihood-ratio
    test against the measured clutter density."""
    from spintrack.filters.scanner.scan_engine import track_tape
    from spintrack.filters.scanner.state import FilterSettings
    from spintrack.filters.scanner.tracker import batch_initializer

    sim, tape, cfg = _sim(n_sets, seed, noise_rate_hz=noise_rate)
    truth = {k: v for k, v in sim.truth["parameters"].items()}
    t_gap = float(np.min(tape.t[tape.set_id == 3])) + 5.0
    keep = np.flatnonzero((tape.t < t_gap) | (tape.t > t_gap + gap_s))
    sub = tape.select(keep)
    src = list(sim.source)
    sl = np.asarray(sim.slit)
    init_sub = batch_initializer(cfg, FREE, labels=lambda rows: ([src[keep[i]] for i in rows], sl[keep[rows]]))
    rows1 = np.flatnonzero(sub.set_id == 1)
    (p, cov), info = init_sub(sub.select(rows1), rows1)
    out = {"gap_s": gap_s, "noise_rate_hz": noise_rate, "spin_error": spin_error, "pulses": int(len(sub))}
    starts = (("clean", dict(p)), ("wrong spin", {**p, "sdot_deg_s": p["sdot_deg_s"] * (1 + spin_error)}))
    for kind in kinds:
        for name, start in starts:
            res = track_tape(sub, cfg, FREE, FilterSettings(kind=kind, clutter_test=clutter_test),
                             initializer=init_sub, initial=(start, cov, info["sources"], info["counts"]),
                             inflate=100.0)
            e = np.array([_d(k, res.parameters[k], truth[k]) for k in FREE])
            sig = np.sqrt(np.diag(res.covariance))
            out[(kind, name)] = {
                "nees": _nees(res, truth), "max_abs_err_sigma": float(np.max(np.abs(e / sig))),
                "sigma_s0_arcsec": float(sig[FREE.index("s0_deg")] * 3600), "updates": len(res.updates),
                "divergences": sum(1 for ev in res.events if ev["event"] == "divergence"),
                "events": [(ev["event"], round(float(ev["t"]), 2)) for ev in res.events],
                "wrong_labels": float(np.mean([sim.source[keep[u.row]] != u.source or sim.slit[keep[u.row]] != u.slit
                                               for u in res.updates])),
                "params": dict(res.parameters), "sig": sig}
        c, w = out[(kind, "clean")]["params"], out[(kind, "wrong spin")]["params"]
        sig_c = out[(kind, "clean")]["sig"]
        out[(kind, "wrong vs clean sigma")] = max(abs(_d(k, w[k], c[k])) / sig_c[i] for i, k in enumerate(FREE))
    return out


def _speed_setup(seed=7, n_sets=4):
    sim, tape, cfg = _sim(n_sets, seed)
    init = _labels_init(cfg, sim)
    rows = np.flatnonzero(tape.set_id == 1)
    (p, cov), info = init(tape.select(rows), rows)
    return sim, tape, cfg, (p, cov, info["sources"], info["counts"])


def speed(seed=7, repeats=10, stream_repeats=3, n_sets=(4, 8)):
    """Pulses per second, association and sky included, initialisation excluded (``initial=`` from set 1's
    batch solution, its sources and detection counts), after a warm-up (jit compilation). ``file``:
    :func:`track_tape` on the whole tape, best of ``repeats`` and the median, wall and CPU time (the 2-core machine
    is shared: the load average is recorded); ``stream``: the rows pushed one at a time through
    :meth:`ScanTracker.push` as they would arrive (best of ``stream_repeats``), its result compared bit for bit with
    the whole tape's. The estimate against the batch solution of the same associated pulses (max |d| in batch
    sigmas; the filter has the default axis process noise, the batch none) and against the truth (NEES).
    ``(n_sets, "ukf")["engine"]`` of the last tape is the UKF run the filterpy peer repeats."""
    from spintrack.filters.scanner.scan_engine import ScanTracker, track_tape
    from spintrack.filters.scanner.state import FilterSettings

    out = {}
    for ns in n_sets:
        sim, tape, cfg, initial = _speed_setup(seed, ns)
        n_p = int(np.sum(tape.kind == "pulse"))
        rows = list(zip(tape.set_id.tolist(), tape.t.tolist(), tape.kind.tolist(), tape.width.tolist()))
        for kind in ("ekf", "ukf"):
            settings = FilterSettings(kind=kind)
            track_tape(tape, cfg, FREE, settings, initial=initial)                   # warm-up (jit, tables)
            best = best_cpu = best_rec = np.inf
            walls = []
            for _ in range(repeats):
                t0, c0 = time.perf_counter(), time.process_time()
                res = track_tape(tape, cfg, FREE, settings, initial=initial)
                t1, c1 = time.perf_counter(), time.process_time()
                len(res.updates[:1])                                                 # the Update records
                len(res.history["P_post"])                                           # and the history
                best_rec = min(best_rec, time.perf_counter() - t0)
                best, best_cpu = min(best, t1 - t0), min(best_cpu, c1 - c0)
                walls.append(t1 - t0)
            best_s = np.inf
            for _ in range(stream_repeats):
                eng = ScanTracker(tape.epoch, cfg, FREE, settings, initial=initial)
                t0 = time.perf_counter()
                for i, (sid, t, k, w) in enumerate(rows):
                    eng.push(sid, t, k, w, i)
                res_s = eng.finish()
                best_s = min(best_s, time.perf_counter() - t0)
            same = (res_s.parameters == res.parameters and np.array_equal(res_s.covariance, res.covariance)
                    and len(res_s.updates) == len(res.updates))
            sol = _batch_of(res, tape, cfg, sim.truth["parameters"])
            out[(ns, kind)] = {"pulses": n_p, "pulses_per_s": n_p / best, "pulses_per_s_cpu": n_p / best_cpu,
                               "pulses_per_s_median": n_p / float(np.median(walls)),
                               "pulses_per_s_records": n_p / best_rec, "stream_pulses_per_s": n_p / best_s,
                               "stream_identical": bool(same), "load_average": os.getloadavg()[0],
                               "updates": len(res.updates), "updates_per_s": len(res.updates) / best,
                               "vs_batch_sigma": _vs_batch(res.parameters, sol),
                               "nees": _nees(res, sim.truth["parameters"]), "engine": eng, "initial": initial}
    return out


def filterpy_peer(run, alpha=None):
    """filterpy's own UnscentedKalmanFilter (MerweScaledSigmaPoints, same alpha/beta/kappa) with plain
    numpy ``fx`` (the Taylor transition) and ``hx`` (the predicted pulse time of the associated source
    and slit, :func:`spintrack.filters.scanner.measurement.transit_residual` with numpy), driven pulse by pulse over the
    pulses our UKF associated (``run``: a :func:`speed` entry, its ``engine`` the UKF's
    :class:`ScanTracker`), same initial state, process and timing noise, the same source directions (the
    engine's, per set). Returns its updates per second, ours (the whole tape, all pulses and association
    included, per associated pulse, in the same run) and the two final estimates' difference in our sigmas.
    ``alpha``: the peer's sigma-point spread (default ours, 1e-3). At 1e-3 filterpy's unscented *prediction*
    (the transition through sigma points with weights ~1e6, azimuth terms of 1e4 deg) loses precision by
    cancellation and drifts by a few sigma over a pass; ours predicts with the exact linear ``F P F^T + Q``; at
    alpha 0.1 the two agree to 1e-4 sigma."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    from spintrack.filters.estimation.kalman import wrap180
    from spintrack.filters.scanner.measurement import PARAM_ORDER, transit_residual
    from spintrack.filters.scanner.state import process_covariance, state_from_epoch, taylor_shift

    eng = run["engine"]
    initial = run["initial"]
    tr = eng.tr
    f = tr.filter
    L = f.layout
    seg = tr.segments[-1]
    st0 = state_from_epoch(L, initial[0], np.asarray(initial[1]) * tr.inflate, seg.start_t)
    fixed = st0.params(L)
    settings = f.settings
    n = L.n
    kappa = 3.0 - n if settings.ukf_kappa is None else settings.ukf_kappa
    pts = MerweScaledSigmaPoints(n, alpha=settings.ukf_alpha if alpha is None else alpha, beta=settings.ukf_beta,
                                 kappa=kappa)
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
    names = list(f.names)
    jobs = []
    for u in f.updates:
        jobs.append((u.t, eng.directions(u.set_id)[names.index(u.source)], u.slit - 1))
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
    ours = run["updates_per_s"]
    st = f.state
    diff = ukf.x - st.x
    if L.i_s is not None:
        diff[L.i_s] = wrap180(diff[L.i_s])
    return {"peer_updates_per_s": peer_rate, "ours_updates_per_s": ours, "speedup": ours / peer_rate,
            "ours_pulses_per_s": run["pulses_per_s"],
            "max_diff_sigma": float(np.max(np.abs(diff) / np.sqrt(np.diag(st.P)))), "updates": len(jobs)}


def _speed_rows():
    sp = speed()
    last = sp[(max(k[0] for k in sp), "ukf")]
    peer = filterpy_peer(last)
    peer["max_diff_sigma_alpha_0.1"] = filterpy_peer(last, alpha=0.1)["max_diff_sigma"]
    return sp, peer


def main():
    sets = int(os.environ.get("SPINTRACK_BENCH_TRACK_SETS", "8"))
    passes = int(os.environ.get("SPINTRACK_BENCH_PASSES", "20"))
    a = agreement(sets)
    for k, (f, s, n) in a.items():
        print(f"agreement {k}: {sets} sets, {n} updates: filter max |d|/sigma {f:.4f}, smoother {s:.4f}")
    sp, peer = _speed_rows()
    for (ns, kind), r in sp.items():
        print(f"{kind} {ns} sets: whole tape {r['pulses_per_s']:.0f} pulses/s (median {r['pulses_per_s_median']:.0f}, "
              f"CPU {r['pulses_per_s_cpu']:.0f}, with records {r['pulses_per_s_records']:.0f}); stream "
              f"{r['stream_pulses_per_s']:.0f} (identical {r['stream_identical']}); vs batch {r['vs_batch_sigma']:.4f} "
              f"sigma, NEES {r['nees']:.2f}; load {r['load_average']:.1f}")
    print("filterpy peer", peer)
    rb = robustness()
    print("robustness", {k: {kk: vv for kk, vv in v.items() if kk not in ("params", "sig")} if isinstance(v, dict) else v
                         for k, v in rb.items()})
    print("consistency", consistency(passes))


def bench_sequential():
    """Rows for run_all.py (docs/performance.md)."""
    sets = int(os.environ.get("SPINTRACK_BENCH_TRACK_SETS", "8"))
    passes = int(os.environ.get("SPINTRACK_BENCH_PASSES", "20"))
    a = agreement(sets)
    rows = [(f"Filter vs batch, same pulses, ats3-day269 {sets} sets ({k.upper()})",
             f"filter {f:.4f} sigma, smoother {s:.4f} sigma", f"{n} updates, 7 free, no process noise",
             "0.2 / 0.05 sigma") for k, (f, s, n) in a.items()]
    sp, peer = _speed_rows()
    for ns in sorted({k[0] for k in sp}):
        e, u = sp[(ns, "ekf")], sp[(ns, "ukf")]
        rows.append((f"Tracking speed, whole tape ({ns} sets; EKF / UKF)",
                     f"{e['pulses_per_s']:.0f} / {u['pulses_per_s']:.0f} pulses/s (best of 10; median "
                     f"{e['pulses_per_s_median']:.0f} / {u['pulses_per_s_median']:.0f})",
                     f"track_tape, association and sky included, initialisation excluded; with the Update records and "
                     f"the history built {e['pulses_per_s_records']:.0f} / {u['pulses_per_s_records']:.0f}; CPU time "
                     f"{e['pulses_per_s_cpu']:.0f} / {u['pulses_per_s_cpu']:.0f}; load average "
                     f"{e['load_average']:.1f}; vs the batch solution of the same pulses "
                     f"{e['vs_batch_sigma']:.4f} / {u['vs_batch_sigma']:.4f} sigma, NEES {e['nees']:.1f} / "
                     f"{u['nees']:.1f} (dim 7)", ">= 200,000 / 100,000"))
        rows.append((f"Tracking speed, streaming, rows pushed one at a time ({ns} sets; EKF / UKF)",
                     f"{e['stream_pulses_per_s']:.0f} / {u['stream_pulses_per_s']:.0f} pulses/s (best of 3)",
                     f"ScanTracker.push; result bit-identical to the whole tape: "
                     f"{'yes' if e['stream_identical'] and u['stream_identical'] else 'NO'}", ">= 100,000"))
    rows.append(("UKF vs filterpy UnscentedKalmanFilter (numpy fx/hx), same associated pulses",
                 f"{peer['speedup']:.1f} x ({peer['ours_updates_per_s']:.0f} vs {peer['peer_updates_per_s']:.0f} updates/s)",
                 f"ours: the whole tape, association included; final estimates differ by {peer['max_diff_sigma']:.2f} "
                 f"sigma at alpha 1e-3 (filterpy's sigma-point prediction loses precision), "
                 f"{peer['max_diff_sigma_alpha_0.1']:.4f} at 0.1", "report"))
    rb = robustness()
    for kind in ("ekf", "ukf"):
        w, c_ = rb[(kind, "wrong spin")], rb[(kind, "clean")]
        rows.append((f"Robustness ({kind.upper()}): 30 s gap, spin rate 0.5 % wrong, 300 noise pulses/s",
                     f"final NEES {w['nees']:.1f} (clean start {c_['nees']:.1f}), sigma(s0) "
                     f"{w['sigma_s0_arcsec']:.1f} (clean {c_['sigma_s0_arcsec']:.1f}) arcsec, {w['divergences']} "
                     f"divergence(s) ({c_['divergences']} from the clean start), {w['updates']} updates "
                     f"({c_['updates']})",
                     f"dim 7; wrong labels {100 * w['wrong_labels']:.1f} % (clean {100 * c_['wrong_labels']:.1f} %); "
                     f"final estimates {rb[(kind, 'wrong vs clean sigma')]:.3f} sigma apart", "same accuracy"))
    c = consistency(passes)
    for kind, r in c.items():
        rows.append((f"Consistency over {r['passes']} seeded passes ({kind.upper()}, 50 noise pulses/s, sddot)",
                     f"mean NIS {r['nis_mean']:.3f} ({r['nis_bounds95'][0]:.3f}-{r['nis_bounds95'][1]:.3f}); "
                     f"mean NEES {r['nees_mean']:.2f} ({r['nees_bounds95'][0]:.2f}-{r['nees_bounds95'][1]:.2f})",
                     f"{r['nis_passes_inside95']}/{r['passes']} passes with NIS inside", "inside 95 % bounds"))
    return rows


if __name__ == "__main__":
    main()
