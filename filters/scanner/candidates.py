"""Candidate transits of a data set's pulses (the tracking engine).

:func:`predict_candidates` predicts every visible (source, slit) transit over a window from one state: the
closed-form crossing azimuths of the fixed axis (:meth:`SlitScanner.crossing_azimuths_deg <spintrack.models.sensors.slit_scanner.SlitScanner.crossing_azimuths_deg>`) plus whole
revolutions, timed by inverting the cubic azimuth. :func:`set_candidates` gives each pulse of a set its
:data:`K_CANDIDATES` nearest predicted transits (``searchsorted``), those within :data:`NEAR_S` valid, with their
directions, slits, detection priors and (source, slit) groups: the table
:class:`~spintrack.filters.scanner.set_pass.SetPass` decides on.
"""
from __future__ import annotations

import numpy as np

K_CANDIDATES = 4          # nearest predicted transits examined per pulse
NEAR_S = 0.05             # nothing predicted within this of a pulse: noise


def predict_candidates(sensor, params: dict, chain: np.ndarray, directions: np.ndarray, tau_a: float,
                       tau_b: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted transits ``(tau, source, slit)`` (tau relative to the chain's reference time, sorted)
    of every visible (source, slit) in ``[tau_a, tau_b]``: closed-form crossing azimuths of the fixed
    axis plus ``360 k``, times by Newton on the cubic azimuth ``chain`` (4 terms about the reference)."""
    s_cross, _, visible = sensor.crossing_azimuths_deg(params, directions)
    rows, cols = np.nonzero(visible)
    if rows.size == 0:
        z = np.zeros(0, dtype=np.int64)
        return np.zeros(0), z, z
    c = chain
    poly = lambda tau: c[0] + c[1] * tau + c[2] * tau * tau / 2.0 + c[3] * tau ** 3 / 6.0  # noqa: E731
    rate = lambda tau: c[1] + c[2] * tau + c[3] * tau * tau / 2.0  # noqa: E731
    s_lo, s_hi = poly(tau_a), poly(tau_b)
    target0 = s_cross[rows, cols]
    k_lo = np.ceil((s_lo - target0) / 360.0)
    k_hi = np.floor((s_hi - target0) / 360.0)
    counts = np.maximum(k_hi - k_lo + 1, 0).astype(int)
    rep = np.repeat(np.arange(rows.size), counts)
    k = k_lo[rep] + (np.arange(rep.size) - np.repeat(np.cumsum(counts) - counts, counts))
    target = target0[rep] + 360.0 * k
    tt = tau_a + (target - s_lo) / rate(0.5 * (tau_a + tau_b))
    for _ in range(8):                                 # quadratic convergence: 2-3 steps from the linear guess
        step = (poly(tt) - target) / rate(tt)
        tt = tt - step
        if step.size == 0 or np.max(np.abs(step)) < 1e-13:
            break
    order = np.argsort(tt, kind="stable")
    return tt[order], rows[rep][order].astype(np.int64), (cols[rep][order] + 1).astype(np.int64)


def set_candidates(sensor, params: dict, chain: np.ndarray, directions: np.ndarray, t_ref: float,
                   t_pulses: np.ndarray, log_prior: np.ndarray, widths: np.ndarray):
    """The candidate transits of one data set's pulses at ``t_pulses`` (s, in order): every transit predicted
    from ``params`` and ``chain`` (about ``t_ref``) over the pulses' span and ``2 NEAR_S`` either side
    (:func:`predict_candidates`), and each pulse's :data:`K_CANDIDATES` nearest, valid within :data:`NEAR_S`.
    Returns ``(tpred, src, slit, cand)``: the predicted times (s), sources and slits of the transits, and per
    pulse and candidate ``(N, K)`` arrays: ``cid`` (the transit), ``valid``, ``k0`` (per pulse: the nearest),
    ``dirs`` (the source's direction), ``slit`` (0..2, float), ``logp`` (its detection prior from
    ``log_prior``, per source and slit), ``group`` (source * 3 + slit - 1), ``tpred``, ``width`` (per pulse:
    ``widths``) and, when anything is predicted, ``src``."""
    tau, src, slit = predict_candidates(sensor, params, chain, directions, t_pulses[0] - t_ref - 2 * NEAR_S,
                                        t_pulses[-1] - t_ref + 2 * NEAR_S)
    tpred = tau + t_ref
    n_c = tpred.size
    N, K = t_pulses.size, K_CANDIDATES
    if n_c == 0:
        cand = {"cid": np.zeros((N, K), dtype=np.int64), "valid": np.zeros((N, K), dtype=bool),
                "k0": np.zeros(N, dtype=np.int64), "dirs": np.zeros((N, K, 3)), "slit": np.zeros((N, K)),
                "logp": np.zeros((N, K)), "group": np.zeros((N, K), dtype=np.int64), "width": widths,
                "tpred": np.zeros((N, K))}
        return tpred, src, slit, cand
    c_ = np.searchsorted(tpred, t_pulses)[:, None] + np.arange(-(K // 2), K - K // 2)[None, :]
    inside = (c_ >= 0) & (c_ < n_c)
    cid = np.minimum(np.maximum(c_, 0), n_c - 1)
    gap = np.abs(tpred[cid] - t_pulses[:, None])
    c_src, c_slit = src[cid], slit[cid]
    cand = {"cid": cid, "valid": inside & (gap <= NEAR_S), "k0": np.argmin(np.where(inside, gap, np.inf), axis=1),
            "dirs": directions[c_src], "slit": (c_slit - 1).astype(float), "logp": log_prior[c_src, c_slit - 1],
            "group": c_src * 3 + c_slit - 1, "width": widths, "tpred": tpred[cid], "src": c_src}
    return tpred, src, slit, cand
