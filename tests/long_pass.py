"""A long pass with the eclipse spin-up, tracked and solved: shared by tests/test_long_pass.py and
tests/benchmarks/bench_long_pass.py (issue 14, "Long pass").

:func:`run` simulates a seeded pass of a scenario (``data/scenarios/ats3-longpass.toml`` or a shorter copy of
it), tracks it with :func:`~spintrack.filters.scanner.scan_engine.track_tape` (the configuration's free set plus
``sddot_deg_s2``, as ``spintrack track``; identification and the batch of the first set start it) and solves the
batch over the very pulses the filter used (their labels from the filter, the cubic azimuth: ``sdddot_deg_s3``
free as well, since the truth's spin acceleration changes over the pass). :func:`compare` sets the filter's final
state against the batch and the truth at the time of the last update: the azimuth terms are compared there,
not at the epoch, because the filter holds no jerk and its state is a local one.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from spintrack.filters.estimation import batch, observations
from spintrack.filters.estimation.kalman import wrap180
from spintrack.filters.io.config import load_config
from spintrack.filters.io.scenarios import load_scenario
from spintrack.filters.io.simulation import simulation_to_tape
from spintrack.filters.scanner.scan_engine import track_tape
from spintrack.filters.scanner.state import CHAIN, FilterSettings, ProcessNoise, taylor_shift
from spintrack.models.paths import data_dir
from spintrack.models.simulator import simulate

CONFIG = data_dir() / "sensors" / "ats3-scns.toml"
# Table 3-VI, Day 269: Gamma fixed (Appendix D), sigma and epsilon free (the scenario's slits are 0.23 deg
# from the configuration's nominal ones)
FREE = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]


def simulate_pass(scenario="ats3-longpass", seed=5, n_sets=None, **changes):
    """``(scenario, simulation, tape)`` of a seeded pass (``n_sets`` and ``changes`` replace the scenario's)."""
    sc = load_scenario(scenario)
    if n_sets is not None:
        changes["n_sets"] = n_sets
    if "attitude" in changes:
        changes["attitude"] = {**sc.attitude, **changes["attitude"]}
    sc = dataclasses.replace(sc, **changes)
    sim = simulate(sc, seed)
    return sc, sim, simulation_to_tape(sc, sim)


def track(tape, noise: ProcessNoise | None = None, kind="ekf", free=FREE):
    """``(TrackResult, seconds)`` of the tracking engine on the tape, the configuration's initialisation."""
    cfg = load_config(CONFIG)
    settings = FilterSettings(kind=kind, sigma_us=cfg.sensor.transit_sigma_us,
                              process=ProcessNoise() if noise is None else noise)
    t0 = time.perf_counter()
    res = track_tape(tape, cfg, free, settings)
    return res, time.perf_counter() - t0


def batch_same_pulses(res, tape, truth, free=FREE):
    """The batch over the pulses the filter used, with their labels, from the truth (its cubic azimuth: free plus
    ``sdddot_deg_s3``), no rejection."""
    cfg = load_config(CONFIG)
    sources = [None] * len(tape)
    slits = np.zeros(len(tape), dtype=np.int64)
    for u in res.updates:
        sources[u.row], slits[u.row] = u.source, u.slit
    obs = observations.observations_from_labels(tape, sources, slits, cfg, skip=())
    start = {k: v for k, v in truth.items() if k not in ("ra_deg", "dec_deg")}
    return batch.solve(obs, start, list(dict.fromkeys([*free, "sdddot_deg_s3"])), sigma_us=cfg.sensor.transit_sigma_us,
                       reject_k=None)


def _chain_at(params: dict, labels, cov, t):
    """Parameters over ``labels`` with the azimuth terms about ``t`` and their covariance (Taylor shift)."""
    M = taylor_shift(4, t)
    chain = M @ np.array([float(params.get(k, 0.0)) for k in CHAIN])
    x = np.array([float(params[k]) for k in labels])
    T = np.eye(len(labels))
    ic = [labels.index(k) for k in CHAIN if k in labels]
    ks = [CHAIN.index(k) for k in CHAIN if k in labels]
    for a, k in zip(ic, ks):
        x[a] = chain[k]
    T[np.ix_(ic, ic)] = M[np.ix_(ks, ks)]
    return x, T @ cov @ T.T


def compare(res, sol, truth: dict) -> dict:
    """Per free parameter of the filter, at the time of its final state: ``(filter - batch) / sqrt(sigma_f^2 +
    sigma_b^2)`` (NaN without a batch ``sol``) and ``(filter - truth) / sigma_f``; with ``t_end``."""
    st = res.filter.state
    labels = list(res.layout.free)
    xt, _ = _chain_at(truth, labels, np.zeros((len(labels), len(labels))), st.t)
    if sol is not None:
        xb, Pb = _chain_at(sol.parameters, list(sol.labels), sol.covariance_apriori, st.t)
    out = {"t_end": float(st.t)}
    for i, k in enumerate(labels):
        sf = float(np.sqrt(st.P[i, i]))
        d_t = st.x[i] - xt[i]
        d_t = wrap180(d_t) if k == "s0_deg" else d_t
        to_batch = float("nan")
        if sol is not None:
            j = list(sol.labels).index(k)
            d_b = st.x[i] - xb[j]
            d_b = wrap180(d_b) if k == "s0_deg" else d_b
            to_batch = float(d_b / np.hypot(sf, np.sqrt(Pb[j, j])))
        out[k] = (to_batch, float(d_t / sf))
    return out


def summary(res) -> dict:
    """Divergence alarms, segments, updates and pulses of a tracking result."""
    return {"alarms": sum(1 for e in res.events if e["event"] == "divergence"),
            "segments": sum(1 for e in res.events if e["event"] == "start"),
            "updates": len(res.updates), "pulses": res.n_pulses}
