"""Blended pulses: one pulse from two sources' transits on the same slit (the tracking engine).

Two sources crossing the same slit within a pulse width of each other (a double star, two stars at nearly the
same co-latitude and azimuth, a planet beside a star) give ONE pulse, at a time between the two transits that
belongs to neither (the simulator's :func:`~spintrack.models.simulator.blend_groups`: at the flux-weighted mean).
Taken as a clean transit of either source it biases the state and inflates the NIS, so the engine leaves such
pulses out of the update and counts them. The test needs only the predicted transits (the catalogue): a pair of
predicted transits of different sources on the same slit closer than their mean pulse width plus ``k`` sigma of
the predicted separation is a *blend pair*, and a pulse whose window -- the pair's span widened by ``k`` sigma of
the prediction and the timing noise -- holds a blend pair is a blend (:func:`blend_pulses`). The pulse width of
each (source, slit) is the slit's width on the sky over the crossing rate (:func:`predicted_widths`, the same
``2 sin(zeta) / |d(n.S)/dt|`` as :meth:`SlitScanner.predict_transits
<spintrack.models.sensors.slit_scanner.SlitScanner.predict_transits>`). Everything is vectorised over the set's
transits and pulses.
"""
from __future__ import annotations

import numpy as np

K_SIGMA = 3.0             # the margin of the blend test, in sigma of the prediction


def predicted_widths(sensor, params: dict, directions: np.ndarray) -> np.ndarray:
    """``(N, 3)``: the pulse width (s) of each source on each slit for the fixed axis ``params``: ``2 sin(zeta)``
    over the crossing rate ``|d(n_j . S)/dt| = sdot |B cos(phi) - A sin(phi)|`` of the closed form of
    :meth:`SlitScanner.crossing_azimuths_deg <spintrack.models.sensors.slit_scanner.SlitScanner.crossing_azimuths_deg>`
    (``n_j . S = A cos(phi) + B sin(phi) + C``, ``phi = a - s``)."""
    from spintrack.models.frames import H_matrix
    from spintrack.models.sensors.slit_scanner import slit_phase_deg

    directions = np.atleast_2d(np.asarray(directions, dtype=float))
    H = np.asarray(H_matrix(float(params["xi1_deg"]), float(params["xi2_deg"])))
    u = directions @ H.T
    z_deg = np.degrees(np.arccos(np.clip(u[:, 2], -1.0, 1.0)))
    sigma = float(params["sigma_deg"])
    phi, _, _ = slit_phase_deg(z_deg, sigma, float(params["gamma_deg"]), float(params["epsilon_deg"]),
                               sensor.optical_axis_offset_deg, sensor.field_halfwidth_deg)
    g, e0 = float(params["gamma_deg"]), float(params["epsilon_deg"])
    rho = np.radians(np.array([e0 + g, e0, e0 - g]))[None, :]
    sz = np.sin(np.radians(z_deg))[:, None]
    A = -np.sin(rho) * np.cos(np.radians(sigma)) * sz
    B = np.cos(rho) * sz
    ph = np.radians(phi)
    rate = np.radians(abs(float(params["sdot_deg_s"]))) * np.abs(B * np.cos(ph) - A * np.sin(ph))
    with np.errstate(divide="ignore"):
        return 2.0 * np.sin(sensor.half_width_rad(sigma)) / rate


def blend_pairs(tpred: np.ndarray, src: np.ndarray, slit: np.ndarray, width: np.ndarray, sep_sigma=None,
                k: float = K_SIGMA, usable=None, bound: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The blend pairs among predicted transits ``tpred`` (s, sorted) of sources ``src`` on slits ``slit``
    with pulse widths ``width``: neighbours in time on the same slit, of different sources, closer than
    ``(w_a + w_b) / 2 + k sigma_ab``, ``sigma_ab`` the sigma of their predicted separation: ``sep_sigma(a, b)``
    (s), or ``bound`` for every pair when ``sep_sigma`` is None; and (``usable``, per transit, optional) one of
    them a transit the filter could use. Returns the indices ``(a, b)`` of each pair's earlier and later
    transit."""
    n = tpred.size
    z = np.zeros(0, dtype=np.int64)
    if n < 2:
        return z, z
    order = np.lexsort((tpred, slit))
    a, b = order[:-1], order[1:]
    gap = tpred[b] - tpred[a] - 0.5 * (width[a] + width[b])
    close = (slit[a] == slit[b]) & (src[a] != src[b]) & (gap < k * bound)
    if usable is not None:
        close &= usable[a] | usable[b]
    a, b, gap = a[close], b[close], gap[close]
    if sep_sigma is not None and a.size:
        ok = gap < k * np.minimum(sep_sigma(a, b), bound)
        a, b = a[ok], b[ok]
    return a, b


def blend_pulses(t_pulses: np.ndarray, tpred: np.ndarray, a: np.ndarray, b: np.ndarray, sigma: np.ndarray,
                 sigma_meas_s: float, k: float = K_SIGMA) -> np.ndarray:
    """``(N,)`` bool: the pulses at ``t_pulses`` whose window holds a blend pair ``(a, b)``
    (:func:`blend_pairs`): within ``[t_a - h_a, t_b + h_b]``, ``h = k sqrt(sigma^2 + sigma_meas^2)`` (the blended
    pulse lies between the two transits, up to the prediction's and the timing's noise)."""
    if a.size == 0 or t_pulses.size == 0:
        return np.zeros(t_pulses.size, dtype=bool)
    lo = tpred[a] - k * np.hypot(sigma[a], sigma_meas_s)
    hi = tpred[b] + k * np.hypot(sigma[b], sigma_meas_s)
    # intervals holding each pulse: those started at or before it less those ended before it
    inside = np.searchsorted(np.sort(lo), t_pulses, side="right") - np.searchsorted(np.sort(hi), t_pulses, side="left")
    return inside > 0


def set_blends(sensor, params: dict, directions: np.ndarray, tpred: np.ndarray, src: np.ndarray, slit: np.ndarray,
               t_pulses: np.ndarray, gradients, P: np.ndarray, sigma_meas_s: float, k: float = K_SIGMA,
               tracked=None) -> np.ndarray:
    """The blended pulses of one data set (``(N,)`` bool): the set's predicted transits ``(tpred, src, slit)``
    of the catalogue's sources at ``directions`` (:func:`~spintrack.filters.scanner.candidates.predict_candidates`),
    their widths from ``params`` (:func:`predicted_widths`), the blend pairs (:func:`blend_pairs`, one of the
    pair a ``tracked`` source (bool per source, optional)) with the sigma of each predicted separation from the
    transits' ``gradients(rows)`` (``J``, s per state unit) and the state covariance ``P``: ``sqrt((J_a - J_b) P
    (J_a - J_b)^T)`` (two neighbouring sources' predictions move together: it is much smaller than either's),
    at most ``sqrt(2)`` times the timing sigma (a diffuse prior, acquisition, would blend every neighbouring
    pair); the pulses in the pairs' windows (:func:`blend_pulses`, with each transit's own sigma
    ``sqrt(J P J^T)``, at most the timing sigma)."""
    N = t_pulses.size
    if tpred.size < 2 or N == 0:
        return np.zeros(N, dtype=bool)
    W = predicted_widths(sensor, params, directions)
    width = W[src, slit - 1]
    usable = None if tracked is None else np.asarray(tracked)[src]
    bound = np.sqrt(2.0) * sigma_meas_s
    a, b = blend_pairs(tpred, src, slit, width, None, k, usable, bound)
    if a.size == 0:
        return np.zeros(N, dtype=bool)
    rows = np.unique(np.concatenate([a, b]))
    J = np.zeros((tpred.size, P.shape[0]))
    J[rows] = gradients(rows)

    def sep_sigma(i, j):
        d = J[i] - J[j]
        return np.sqrt(np.maximum(np.sum((d @ P) * d, axis=1), 0.0))

    a, b = blend_pairs(tpred, src, slit, width, sep_sigma, k, usable, bound)
    sig = np.minimum(np.sqrt(np.maximum(np.sum((J @ P) * J, axis=1), 0.0)), sigma_meas_s)
    return blend_pulses(t_pulses, tpred, a, b, sig, sigma_meas_s, k)


def transit_gradients(f, qfix: np.ndarray, free_cols: tuple, tau: np.ndarray, dirs: np.ndarray,
                      slit: np.ndarray) -> np.ndarray:
    """``(M, n)``: the gradient (s per state unit) of predicted transit times ``tau`` (about the filter's
    reference time) of sources ``dirs`` on slits ``slit`` (1..3) at the filter ``f``'s state
    (:func:`~spintrack.filters.scanner.measurement.linearise`)."""
    from spintrack.filters.scanner.measurement import linearise

    _, J = linearise(f.layout.n, free_cols, qfix, f.xr, tau, dirs, (np.asarray(slit) - 1).astype(float))
    return J


def without_blends(engine, f, params: dict, chain: np.ndarray, t_ref: float, idx: np.ndarray, t_pulses: np.ndarray,
                   cand: dict, free_cols: tuple, commit: bool = True):
    """One set's pulses (tape-order ``idx`` into the engine's rows, times ``t_pulses``, candidate table ``cand`` of
    :func:`~spintrack.filters.scanner.candidates.set_candidates`) without the blends: :func:`set_blends` on the
    transits of every catalogue source of the pass's sky (:func:`catalogue_directions`; a faint star the filter
    does not track blends a tracked one's pulse all the same) predicted under the filter ``f``, pairs with a
    tracked source only. The blends' tape rows are added to the tracker's ``blend_rows`` when ``commit``.
    Returns ``(idx, t_pulses, cand)``."""
    from spintrack.filters.scanner.candidates import NEAR_S, predict_candidates
    from spintrack.filters.scanner.measurement import parameter_vector

    tr = engine.tr
    dirs = catalogue_directions(engine, engine.set_id)
    tau, src, slit = predict_candidates(tr.sensor, params, chain, dirs, t_pulses[0] - t_ref - 2 * NEAR_S,
                                        t_pulses[-1] - t_ref + 2 * NEAR_S)
    tpred = tau + t_ref
    tracked = np.zeros(len(dirs), dtype=bool)
    tracked[tr.segments[-1].keep] = True
    qfix = parameter_vector(params, chain)
    bl = set_blends(tr.sensor, params, dirs, tpred, src, slit, t_pulses,
                    lambda r: transit_gradients(f, qfix, free_cols, tau[r], dirs[src[r]], slit[r]), f.Pr,
                    float(np.sqrt(f.R)), tracked=tracked)
    if not bl.any():
        return idx, t_pulses, cand
    if commit:
        tr.blend_rows.update(engine.row[idx[bl]].tolist())
    keep = ~bl
    return idx[keep], t_pulses[keep], {k: v[keep] for k, v in cand.items()}


def catalogue_directions(engine, set_id: int) -> np.ndarray:
    """Every source of the pass's sky (``engine.tr.sky.names``: the catalogue band and the planets) at the set's
    nominal time, as :meth:`ScanTracker.directions <spintrack.filters.scanner.scan_engine.ScanTracker.directions>`
    gives the tracked ones (:func:`~spintrack.filters.scanner.sky.set_directions`, its own node cache), cached
    per (set, nominal time) on the engine."""
    from spintrack.filters.scanner.sky import set_directions

    tr = engine.tr
    t_mid = tr.first_t[set_id] + 12.5 * 360.0 / tr.filter.spin_rate_deg_s
    cache = engine.__dict__.setdefault("_catalogue", {"nodes": {}})
    key = (int(set_id), float(t_mid))
    if key not in cache:
        cache[key] = set_directions(tr.sky, np.arange(len(tr.sky.names)), {set_id: t_mid}, cache["nodes"])[set_id]
    return cache[key]
