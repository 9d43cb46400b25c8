"""Labelling after identification (Chapter 3 I.B steps 8-13): batch refinement, GENTIME, likelihood.

Each identified set's attitude is refined by batch least squares on its confidently labelled
pulses (ATTUD4), every catalog source's transits are predicted (GENTIME), and each pulse is
labelled by the posterior of its (source, slit) hypotheses against noise (COMPAR made
probabilistic): a pulse is labelled only when one hypothesis has posterior > POSTERIOR_GATE.
"""
from __future__ import annotations

import numpy as np

from spintrack.filters.identify.attitude_fit import multi_slit_only, params_from_set_frame
from spintrack.filters.identify.folding import circ_diff
from spintrack.filters.identify.geometry import Geometry, band_mask
from spintrack.filters.identify.labelling import label_moon, rotational_slit_width_s
from spintrack.filters.identify.link import SetData
from spintrack.filters.identify.pool import Pool

POSTERIOR_GATE = 0.995     # a pulse is labelled only if its source/slit hypothesis has this posterior
WINDOW_SIGMA = 5.0         # candidate pulses within this many sigma of a predicted transit
P_DETECT_FLOOR = 0.01      # (source, slit) hit rates below this are not hypotheses (a faint star's
                           # occasional pulse is then left unlabelled, never given to a neighbour)
KEY_FALSE_PROBABILITY = 1e-4  # a (source, slit) whose hits noise explains this often is not a hypothesis
ENUMERATE_MAX = 12         # largest component (transits + pulses) solved exactly; larger ones: unlabelled
C_KM_S = 299792.458


def observer_velocity_km_s(epoch, mids, config):
    """(n_sets, 3) ICRS barycentric velocity of the geostationary spacecraft at
    each set's mid time (the Earth's from DE421 plus the GEO rotation speed)."""
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    times = time_from_utc(epoch, np.asarray(mids, dtype=float))
    _, vel = eph.spacecraft_geostationary(times, config.spacecraft.longitude_deg, config.spacecraft.latitude_deg)
    earth = np.asarray(eph.ephemeris()["earth"].at(times).velocity.km_per_s, dtype=float).T
    return np.atleast_2d(earth + vel)


def aberrate(directions, velocity_km_s):
    """Apparent directions (stellar aberration to first order in v/c, error
    ~(v/c)^2 = 1e-8 rad): u' = (u + beta - (u . beta) u) / |...|. The
    differential aberration across the 30 deg field (~10 arcsec, ~4 us) is
    what a rotation of the catalog frame cannot absorb."""
    beta = np.asarray(velocity_km_s, dtype=float) / C_KM_S
    u = np.asarray(directions, dtype=float)
    v = u + beta[None, :] - (u @ beta)[:, None] * u
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _scanner(geometry: Geometry):
    from spintrack.models.sensors.slit_scanner import SlitScanner

    return SlitScanner(slit_width_arcmin=geometry.slit_width_arcmin, field_halfwidth_deg=geometry.halfwidth_deg,
                       optical_axis_offset_deg=geometry.offset_deg,
                       transit_sigma_us=geometry.transit_sigma_s * 1e6)


def confident_transits(sd: SetData, excluded=None):
    """Pulses of the repeating peaks matched to sources seen in >= 2 slits,
    one per scan (nearest the peak centre): ``(pulse index, source, slit)``
    arrays for the batch refinement (SCAT's identified peaks, TTI/MST/MSL)."""
    m = sd.match
    ps, pl = multi_slit_only(m.peak_source, m.peak_slit)
    rows, srcs, slits = [], [], []
    for k, p in enumerate(sd.peaks):
        if ps[k] < 0:
            continue
        mem = np.asarray(p.members)
        if excluded is not None:
            mem = mem[~excluded[mem]]
        if mem.size == 0:
            continue
        d = circ_diff((sd.t[mem] - sd.t_ref) % sd.period, p.centre_s, sd.period)
        scan = np.round((sd.t[mem] - sd.t_ref - p.centre_s) / sd.period).astype(np.int64)
        order = np.lexsort((np.abs(d), scan))
        first = np.ones(order.size, dtype=bool)
        first[1:] = scan[order][1:] != scan[order][:-1]
        keep = mem[order[first]]
        rows.append(keep)
        srcs.append(np.full(keep.size, ps[k]))
        slits.append(np.full(keep.size, pl[k]))
    if not rows:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0, int)
    return np.concatenate(rows), np.concatenate(srcs), np.concatenate(slits)


def refine_set_attitude(sd: SetData, directions, geometry: Geometry, sigma_us=None, excluded=None):
    """Batch weighted least squares (:func:`spintrack.filters.estimation.batch.solve`, Chapter 3
    I.B step 9) on the confidently labelled pulses of one set, started from
    the fold fit. Free: axis (xi1, xi2), s0, sdot, and sigma, epsilon when
    at least three sources in >= 2 slits constrain them (Gamma fixed: it is
    not separable from sigma on one set, Appendix D). sddot is left fixed:
    over one 25-scan set (14 s) the observed 1.4e-4 deg/s^2 bends the
    azimuth by < 3 us after the linear fit, well under the 30 us noise.

    Returns ``(params, solution)`` or ``(None, None)`` if the fit fails.
    """
    from spintrack.filters.estimation.batch import solve
    from spintrack.filters.estimation.observations import Observations

    idx, src, slit = confident_transits(sd, excluded)
    if idx.size < 8:
        return None, None
    m = sd.match
    p0 = params_from_set_frame(m.Q, sd.t_ref, sd.rate, m.sigma_deg, geometry.gamma_deg, m.epsilon_deg)
    p0 = {k: v for k, v in p0.items() if k not in ("ra_deg", "dec_deg")}
    free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]
    if len(set(src.tolist())) >= 3 and idx.size >= 40:
        free += ["sigma_deg", "epsilon_deg"]
    obs = Observations(t=sd.t[idx], directions=directions[src], slit=slit, row=idx, source=list(src))
    sigma_us = geometry.transit_sigma_s * 1e6 if sigma_us is None else sigma_us
    try:
        sol = solve(obs, p0, free, sigma_us=sigma_us, reject_k=3.0, reject_passes=2)
    except (ValueError, np.linalg.LinAlgError):
        return None, None
    if not sol.converged or not np.isfinite(sol.rms_residual_us):
        return None, None
    return dict(sol.parameters), sol


def predict_set_transits(params, directions, geometry: Geometry, t_start, t_end, sources=None):
    """GENTIME: every transit of the given sources (rows of ``directions``)
    across the three slits in [t_start, t_end]
    (:meth:`SlitScanner.predict_transits <spintrack.models.sensors.slit_scanner.SlitScanner.predict_transits>`)."""
    sources = np.arange(len(directions)) if sources is None else np.asarray(sources)
    if sources.size == 0:
        return {"t": np.zeros(0), "source": np.zeros(0, int), "slit": np.zeros(0, int), "width_s": np.zeros(0)}
    tr = _scanner(geometry).predict_transits(params, directions[sources], t_start, t_end)
    tr["source"] = sources[tr["source"]]
    return tr


def _component_posteriors(T, R, edges, p, mag, merge_pairs):
    """Exact posteriors for one small component of transits ``T`` and pulses
    ``R`` (local indices) joined by ``edges`` = {(transit, pulse): likelihood
    ratio p N(dt) / lambda}. Each transit gives at most one pulse, each pulse
    is one transit or noise. An undetected transit weighs (1 - p); a transit
    hidden by a brighter one detected within a pulse width (the detector
    gives one pulse, the brighter's) weighs 1. Returns {(t, r): posterior}."""
    by_t = {t: [] for t in T}
    for (t, r), w in edges.items():
        by_t[t].append((r, w))
    post = {e: 0.0 for e in edges}
    total = 0.0
    order = list(T)

    def rec(i, used, assigned, weight):
        nonlocal total
        if i == len(order):
            wt = weight
            for t in order:
                if t in assigned:
                    continue
                hidden = any(b in assigned for b in merge_pairs.get(t, ()))
                wt *= 1.0 if hidden else (1.0 - p[t])
            total += wt
            for t, r in assigned.items():
                post[(t, r)] += wt
            return
        t = order[i]
        rec(i + 1, used, assigned, weight)
        for r, w in by_t[t]:
            if r in used:
                continue
            used.add(r)
            assigned[t] = r
            rec(i + 1, used, assigned, weight * w)
            del assigned[t]
            used.discard(r)

    rec(0, set(), {}, 1.0)
    return {e: v / total for e, v in post.items()} if total > 0 else post


def likelihood_labels(t, pred_t, pred_key, pred_mag, pred_width, p_key, sigma_s, noise_rate_hz, available,
                      width_ratio=None):
    """Posterior of every (pulse, predicted transit) pairing.

    ``width_ratio(pulse, key)``, if given, multiplies each pairing's
    likelihood ratio by the pulse width's density under that (source, slit)
    over its density among noise pulses.

    ``t`` pulse times; ``pred_t`` predicted transit times with ``pred_key``
    (index of its (source, slit)), ``pred_mag`` (brightness, for the merge
    rule), ``pred_width`` (pulse duration); ``p_key`` detection probability
    per key; ``available`` pulses that may be a star. The star density at a
    pulse is ``p N(dt; sigma)``, the noise density ``lambda``; components of
    transits and pulses linked by a window of +-WINDOW_SIGMA sigma are solved
    exactly (:func:`_component_posteriors`). Returns ``(pulse, transit,
    posterior)`` arrays of every candidate pairing.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    use_t = p_key[pred_key] >= P_DETECT_FLOOR
    tr_idx = np.nonzero(use_t)[0]
    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros(0))
    if tr_idx.size == 0:
        return empty
    order = np.argsort(pred_t[tr_idx])
    tr_idx = tr_idx[order]
    tp = pred_t[tr_idx]
    pulses = np.nonzero(available)[0]
    tt = t[pulses]
    half = WINDOW_SIGMA * sigma_s
    lo = np.searchsorted(tp, tt - half)
    hi = np.searchsorted(tp, tt + half, side="right")
    cnt = hi - lo
    if cnt.sum() == 0:
        return empty
    e_pulse = np.repeat(np.arange(pulses.size), cnt)
    e_tr = lo[e_pulse] + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    d = tt[e_pulse] - tp[e_tr]
    pk = p_key[pred_key[tr_idx[e_tr]]]
    ratio = pk * np.exp(-0.5 * (d / sigma_s) ** 2) / (np.sqrt(2 * np.pi) * sigma_s * noise_rate_hz)
    if width_ratio is not None:
        ratio = ratio * width_ratio(pulses[e_pulse], pred_key[tr_idx[e_tr]])
    # merge pairs: transits closer than their mean pulse width
    gaps = np.diff(tp)
    close = np.nonzero(gaps < 0.5 * (pred_width[tr_idx][1:] + pred_width[tr_idx][:-1]))[0]
    # graph: transits 0..nT-1, pulses nT..nT+nR-1; merge pairs and pulse edges link them
    nT, nR = tp.size, pulses.size
    rows = np.concatenate([e_tr, close])
    cols = np.concatenate([nT + e_pulse, close + 1])
    g = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(nT + nR, nT + nR))
    _, comp = connected_components(g, directed=False)
    e_comp = comp[e_tr]
    post = np.zeros(e_tr.size)
    # single-transit components (the usual case): closed form
    n_tr_in = np.bincount(comp[:nT], minlength=nT + nR)
    single = n_tr_in[e_comp] == 1
    if single.any():
        p_t = pk[single]
        s_ratio = np.bincount(e_comp[single], weights=ratio[single], minlength=nT + nR)
        post[single] = ratio[single] / ((1.0 - p_t) + s_ratio[e_comp[single]])
    multi = np.nonzero(~single)[0]
    if multi.size:
        merge_of = {}
        for q in close:
            a, b = int(q), int(q) + 1
            ma, mb = pred_mag[tr_idx[a]], pred_mag[tr_idx[b]]
            if ma <= mb:
                merge_of.setdefault(b, []).append(a)   # b hidden when a (brighter) is detected
            if mb <= ma:
                merge_of.setdefault(a, []).append(b)
        groups = {}
        for k in multi:
            groups.setdefault(int(e_comp[k]), []).append(int(k))
        tr_of_comp = {}
        for q in np.nonzero(n_tr_in[comp[:nT]] > 1)[0]:
            tr_of_comp.setdefault(int(comp[q]), []).append(int(q))
        for c, ks in groups.items():
            T = tr_of_comp.get(c, [])
            R = sorted({int(e_pulse[k]) for k in ks})
            if len(T) + len(R) > ENUMERATE_MAX:
                continue   # left unlabelled: too entangled to call
            edges = {(int(e_tr[k]), int(e_pulse[k])): float(ratio[k]) for k in ks}
            pt = {q: float(p_key[pred_key[tr_idx[q]]]) for q in T}
            res = _component_posteriors(T, R, edges, pt, None, {q: merge_of.get(q, ()) for q in T})
            for k in ks:
                post[k] = res[(int(e_tr[k]), int(e_pulse[k]))]
    return pulses[e_pulse], tr_idx[e_tr], post


def _width_model(log_w, available, pu, tq, post, pred_key, pred_width_s, n_keys, bin_log=0.04, prior_n=3.0):
    """Pulse-width likelihood ratio from the set itself (None if widths are unknown).

    Star pulses of one (source, slit) have nearly one width (the rotational
    slit width scaled by brightness, Chapter 2 footnote 6); noise pulses
    spread widely. Star side: per (source, slit) a normal in log width, mean
    from the posterior-weighted pulses (shrunk toward the predicted width
    plus the set's common offset with ``prior_n`` pseudo-pulses), one common
    scatter. Noise side: a smoothed histogram of the log widths of pulses no
    source explains (posterior < 0.5), half a count per bin as floor.
    """
    ok = np.isfinite(log_w)
    if ok.sum() < 50:
        return None
    w_post = post * np.isfinite(log_w[pu])
    lw = np.nan_to_num(log_w[pu])
    kq = pred_key[tq]
    s0 = np.bincount(kq, weights=w_post, minlength=n_keys)
    if s0.sum() < 20:
        return None
    s1 = np.bincount(kq, weights=w_post * lw, minlength=n_keys)
    lw_pred = np.log(np.bincount(pred_key, weights=pred_width_s, minlength=n_keys)
                     / np.maximum(np.bincount(pred_key, minlength=n_keys), 1))
    seen = s0 > 3
    offset = float(np.median(s1[seen] / s0[seen] - lw_pred[seen])) if seen.any() else 0.0
    mean = (s1 + prior_n * (lw_pred + offset)) / (s0 + prior_n)
    resid = lw - mean[kq]
    scatter = max(float(np.sqrt(np.sum(w_post * resid ** 2) / max(w_post.sum(), 1.0))), 0.02)
    var_k = scatter ** 2 * (1.0 + 1.0 / (s0 + prior_n))
    explained = np.zeros(log_w.size)
    np.add.at(explained, pu, post)
    bg = available & ok & (explained < 0.5)
    if bg.sum() < 30:
        return None
    lo, hi = float(np.nanmin(log_w[ok])) - 3 * bin_log, float(np.nanmax(log_w[ok])) + 3 * bin_log
    edges = np.arange(lo, hi + bin_log, bin_log)
    hist, _ = np.histogram(log_w[bg], bins=edges)
    hist = np.convolve(hist.astype(float), [0.25, 0.5, 0.25], mode="same") + 0.5
    dens = hist / (hist.sum() * bin_log)

    def ratio(pulse, key):
        x = log_w[pulse]
        good = np.isfinite(x)
        xs = np.where(good, x, 0.0)
        star = np.exp(-0.5 * (xs - mean[key]) ** 2 / var_k[key]) / np.sqrt(2 * np.pi * var_k[key])
        b = np.clip(np.searchsorted(edges, xs) - 1, 0, dens.size - 1)
        return np.where(good, star / dens[b], 1.0)

    return ratio


def label_set_likelihood(sd: SetData, pool: Pool, geometry: Geometry, velocity_km_s=None, moon=None,
                         em_iterations=3):
    """Labels of one identified set after a batch refinement (SCAT steps 8-13).

    1. Refine the attitude on the confidently labelled pulses
       (:func:`refine_set_attitude`).
    2. Predict every catalog source's transits (GENTIME).
    3. Label each pulse by likelihood: a (source, slit) hypothesis has
       density ``p_det N(dt; sigma_fit)``, noise has the set's measured rate
       ``lambda``; ``p_det`` is the set's own hit rate of that (source, slit)
       and ``lambda`` the rate of pulses not explained by sources, both
       re-estimated from the posteriors (EM, ``em_iterations``). A pulse is
       labelled only when one hypothesis has posterior > POSTERIOR_GATE;
       two sources within a slit width compete in the same posterior, and
       the pulse stays unlabelled unless one dominates.

    Returns ``(source_idx (n,), slit (n,), conflicts, info)`` like
    :func:`~spintrack.filters.identify.labelling.label_set` (-1 noise, -2
    Moon), or None when the refinement fails (the caller falls back to
    :func:`~spintrack.filters.identify.labelling.label_set`).
    """
    n = sd.t.size
    lab_src = np.full(n, -1)
    lab_slit = np.zeros(n, dtype=int)
    moon_rows, excluded = _moon_rows(sd, geometry, moon, lab_src)
    pool_dirs = pool.directions_for_set(sd.set_id).copy()
    if velocity_km_s is not None:
        pool_dirs[:pool.n_stars] = aberrate(pool_dirs[:pool.n_stars], velocity_km_s)
    params, sol = refine_set_attitude(sd, pool_dirs, geometry, excluded=excluded)
    if params is None:
        return None
    sigma_fit = float(sol.sigma_us * np.sqrt(max(sol.variance_factor, 0.25))) * 1e-6
    from spintrack.models.attitude import FixedAxis

    axis = np.asarray(FixedAxis.spin_axis(params), dtype=float)
    band = np.nonzero(band_mask(pool_dirs, axis, geometry, 1.0))[0]
    t_lo, t_hi = float(sd.t.min()) - 0.01, float(sd.t.max()) + 0.01
    pred = predict_set_transits(params, pool_dirs, geometry, t_lo, t_hi, band)
    key_src, key_slit = pred["source"], pred["slit"]
    keys, pred_key = np.unique(key_src * 4 + key_slit, return_inverse=True)
    n_pred_key = np.bincount(pred_key, minlength=keys.size).astype(float)
    pred_mag = pool.mag[key_src] + 0.009 * pred["off_axis_deg"] ** 2
    available = sd.star_mask & ~excluded
    span = max(t_hi - t_lo, 1e-3)
    lam, p_key, significant = _starting_rates(sd.t, pred["t"], pred_key, n_pred_key, available, sigma_fit, span)
    pu, tq, post, p_key, lam = _em_posteriors(sd, pred, pred_key, pred_mag, n_pred_key, p_key, significant,
                                              sigma_fit, lam, available, span, em_iterations)
    good = (post > POSTERIOR_GATE) & significant[pred_key[tq]]
    lab_src[pu[good]] = key_src[tq[good]]
    lab_slit[pu[good]] = key_slit[tq[good]]
    for r, j in moon_rows:
        lab_src[r], lab_slit[r] = -2, j
    rotsw = rotational_slit_width_s(geometry, sd.rate)
    conflicts = _transit_conflicts(sd, pool, pred, pred_key, p_key, sigma_fit, rotsw, lab_src)
    info = {"params": params, "solution": sol, "sigma_s": sigma_fit, "noise_rate_hz": lam,
            "p_detect": {(int(k // 4), int(k % 4)): float(p) for k, p in zip(keys, p_key) if p > 0}}
    return lab_src, lab_slit, conflicts, info


def _moon_rows(sd, geometry, moon, lab_src):
    """The Moon's pulses ``[(pulse, slit)]`` (:func:`label_moon`; none without
    ``moon``) and the mask of them, kept out of the star fit and labels."""
    moon_rows = []
    if moon is not None:
        unit, radius_deg = moon
        moon_rows = label_moon(sd, sd.match, unit, radius_deg, geometry, lab_src)
    excluded = np.zeros(sd.t.size, dtype=bool)
    for r, _j in moon_rows:
        excluded[r] = True
    return moon_rows, excluded


def _starting_rates(t, pred_t, pred_key, n_pred_key, available, sigma_fit, span):
    """Starting values of the EM: ``(noise rate lambda, hit rate per key,
    significant per key)``. A key's hit rate is its hit rate in +-2 sigma
    minus the noise expected there; a (source, slit) is a hypothesis only if
    its hits are not explained by noise: Poisson tail of the hit count below
    KEY_FALSE_PROBABILITY (otherwise noise pulses in its windows would make
    their own hit rate)."""
    from scipy.stats import poisson

    n_keys = n_pred_key.size
    lam = float(available.sum()) / span
    ts = np.sort(t[available])
    hits = (np.searchsorted(ts, pred_t + 2 * sigma_fit) - np.searchsorted(ts, pred_t - 2 * sigma_fit)) > 0
    noise_hit = 1.0 - np.exp(-lam * 4 * sigma_fit)
    rate = np.bincount(pred_key, weights=hits, minlength=n_keys) / n_pred_key
    p_key = np.clip((rate - noise_hit) / max(0.954 - noise_hit, 1e-3), 0.0, 0.995)
    n_hits = np.bincount(pred_key, weights=hits, minlength=n_keys)
    significant = poisson.sf(n_hits - 1, n_pred_key * noise_hit) < KEY_FALSE_PROBABILITY
    return lam, p_key, significant


def _em_posteriors(sd, pred, pred_key, pred_mag, n_pred_key, p_key, significant, sigma_fit, lam, available, span,
                   em_iterations):
    """The posteriors of :func:`likelihood_labels` after ``em_iterations``
    re-estimates of the hit rates, the noise rate and the width model:
    ``(pulse, transit, posterior, hit rate per key, noise rate)``."""
    n_keys = n_pred_key.size
    log_w = np.log(np.where(np.isfinite(sd.width) & (sd.width > 0), sd.width, np.nan))
    width_ratio = None
    for it in range(em_iterations + 1):
        pu, tq, post = likelihood_labels(sd.t, pred["t"], pred_key, pred_mag, pred["width_s"], p_key, sigma_fit,
                                         lam, available, width_ratio)
        if it == em_iterations:
            break
        width_ratio = _width_model(log_w, available, pu, tq, post, pred_key, pred["width_s"], n_keys)
        # M step (Beta(1, 1) prior on each hit rate); noise: pulses not explained by sources
        expected = np.bincount(pred_key[tq], weights=post, minlength=n_keys)
        p_key = np.clip((expected + 1.0) / (n_pred_key + 2.0), 0.0, 0.995)
        p_key[expected < 0.5] = 0.0
        # keys noise may explain compete for pulses (a faint star's real
        # pulse is not given to its neighbour) but are never labels
        p_key[~significant] = np.minimum(p_key[~significant], 0.5)
        lam = max((float(available.sum()) - float(post.sum())) / span, 1.0 / span)
    return pu, tq, post, p_key, lam


def _transit_conflicts(sd, pool, pred, pred_key, p_key, sigma_fit, rotsw, lab_src):
    """Conflicts: predicted transits of two detectable sources closer than
    ROTSW (reported, as GENTIME does), ``"unlabelled"`` when no pulse near
    either transit got a label."""
    key_src, key_slit = pred["source"], pred["slit"]
    conflicts = []
    live = np.nonzero(p_key[pred_key] >= P_DETECT_FLOOR)[0]
    order = live[np.argsort(pred["t"][live])]
    seen = set()
    for a, b in zip(order[:-1], order[1:]):
        if pred["t"][b] - pred["t"][a] < rotsw and key_src[a] != key_src[b]:
            pair = (int(key_src[a]), int(key_slit[a]), int(key_src[b]), int(key_slit[b]))
            if pair in seen:
                continue
            seen.add(pair)
            both = [r for r in np.nonzero((np.abs(sd.t - pred["t"][a]) < 3 * sigma_fit) |
                                          (np.abs(sd.t - pred["t"][b]) < 3 * sigma_fit))[0]]
            conflicts.append({"set": int(sd.set_id), "sources": [pool.names[pair[0]], pool.names[pair[2]]],
                              "slits": [pair[1], pair[3]],
                              "separation_us": float((pred["t"][b] - pred["t"][a]) * 1e6),
                              "unlabelled": bool(both) and all(lab_src[r] == -1 for r in both)})
    return conflicts
