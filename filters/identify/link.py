"""One data set from pulses to an attitude: MODULO to IDONT, then LINK and its verification.

:func:`analyse_set` runs the per-set steps (period refinement, fold peaks, triplets);
:func:`identify_set` matches the inter-triplet separations (independent of the axis) against the
catalogue pair table (LINK, Chapter 3 I.B step 6): closed triangles with the right handedness,
ranked by RMS; then a two-star match when only two triplets exist (co-latitudes about the
a-priori axis and further confirmed peaks make it unique). Each candidate is fitted and verified
(:mod:`spintrack.filters.identify.attitude_fit`) and kept only if enough predictions are confirmed
by observed peaks and no other candidate comes close. :func:`identify_set_with_axis` identifies a
set with the axis the other sets agree on, by a one-dimensional vote on the azimuth origin.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from spintrack.filters.identify.attitude_fit import (Match, evaluate_attitude, fit_set_attitude, kabsch,
                                                     multi_slit_only, predict_phases)
from spintrack.filters.identify.folding import circ_diff, detect_peaks
from spintrack.filters.identify.geometry import Geometry, band_mask
from spintrack.filters.identify.period import estimate_period, refine_period
from spintrack.filters.identify.pool import Pool
from spintrack.filters.identify.triplets import find_triplets

# LINK's tolerances (EID is Table 3-II's; the search uses the wider SEPARATION_TOL_DEG)
EID_DEG = 0.20             # SCAT's separation tolerance (we widen it for slit-parameter errors)
SEPARATION_TOL_DEG = 0.35  # tolerance on triplet-pair separations (nominal sigma may be 0.25 deg off)
VERIFY_TOL_DEG = 0.45      # azimuth tolerance of the first GENTIME check, before the fit
BRIGHT_TIER_MAG = 3.0      # first LINK pool: instrument magnitude <= this
# a set's own PERIOD is searched within this fraction of the tape's (the eclipse spin-up of Table 3-VI changes
# the rate by ~7e-4 within a night; 2e-3 leaves room and still holds only the first multiple of the period)
OWN_PERIOD_WINDOW = 2e-3


@dataclass
class SetData:
    set_id: int
    rows: np.ndarray          # tape rows of this set's pulses (all widths)
    t: np.ndarray
    width: np.ndarray
    star_mask: np.ndarray     # width <= MAXWD (or unknown)
    t_ref: float
    period: float = np.nan
    period_sigma: float = np.inf
    n_scans: int = 0
    peaks: list = field(default_factory=list)
    threshold: int = 0
    triplets: list = field(default_factory=list)
    match: Match | None = None
    status: str = ""
    method: str = ""

    @property
    def rate(self):
        return 360.0 / self.period

    def centres(self):
        return np.array([p.centre_s for p in self.peaks])

    def sigmas(self):
        return np.array([p.sigma_s for p in self.peaks])

    def weights(self):
        return np.array([float(p.count) for p in self.peaks])


def analyse_set(sd: SetData, period0: float, geometry: Geometry):
    """PERIOD refinement, MODULO, SIMAT and IDONT for one data set (``period0``: the tape's PERIOD,
    replaced by :func:`set_period` when the set spins at another rate)."""
    t = sd.t[sd.star_mask]
    w = sd.width[sd.star_mask]
    span = float(t.max() - t.min()) if t.size else 0.0
    sd.n_scans = max(1, int(round(span / period0)))
    period0 = set_period(t, period0, sd.n_scans, geometry.transit_sigma_s)
    period = period0
    sigma = geometry.transit_sigma_s
    for _ in range(2):
        drift = 1e-6 * period * sd.n_scans / 2 if period is period0 else 0.0
        peaks, thr = detect_peaks(t, w, sd.t_ref, period, np.hypot(sigma, drift), sd.n_scans)
        if not peaks:
            break
        period, psig = refine_period(t, sd.t_ref, period, peaks, sigma)
        sd.period_sigma = psig
    sd.period = period
    peaks, thr = detect_peaks(t, w, sd.t_ref, period, sigma, sd.n_scans)
    # members index the star-mask subset: map to set-local indices
    local = np.nonzero(sd.star_mask)[0]
    for p in peaks:
        p.members = local[p.members]
    sd.peaks, sd.threshold = peaks, thr
    sd.triplets = find_triplets(peaks, period, geometry)
    return sd


def set_period(t, period0, n_scans, sigma_s):
    """The period a data set is folded at: the tape's ``period0`` (Chapter 3 I.B step 1, over all sets),
    unless the set's own PERIOD histogram (its pulse times ``t`` alone, within ``OWN_PERIOD_WINDOW`` of
    ``period0``) puts the period so far from it that folding at ``period0`` would smear a star's pulses
    over more than the fold's window, three timing sigmas, across half the set (``|P - period0| n_scans / 2
    > 3 sigma_s``; the set's own estimate, from one set's differences, is a few us less precise than the
    tape's, so a smaller difference keeps the tape's): a night's later sets, spun up during the eclipse
    (Table 3-VI), are folded at their own rate (issue 15)."""
    own, count = estimate_period([t], period0 * (1.0 - OWN_PERIOD_WINDOW), period0 * (1.0 + OWN_PERIOD_WINDOW))
    if own is None or count < 5 or abs(own - period0) * n_scans / 2.0 <= 3.0 * sigma_s:
        return period0
    return own


def _same_attitude(Q1, Q2, tol_deg=0.5):
    c = (np.trace(Q1 @ Q2.T) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0))) < tol_deg


def _finish_candidate(sd, Q, pool_dirs, geometry, axis_prior=None):
    """Fit a candidate on its matched peaks, then verify with a tight tolerance.

    Only peaks of sources seen in at least two slits enter the fit, and
    residuals beyond 4 robust sigma are dropped before the refit (a noise
    peak next to a faint star's prediction must not pull the attitude)."""
    centres, sig, wts = sd.centres(), sd.sigmas(), sd.weights()
    m = evaluate_attitude(Q, pool_dirs, centres, wts, sd.rate, sd.period, geometry, VERIFY_TOL_DEG / sd.rate)
    sg, ep = geometry.sigma_deg, geometry.epsilon_deg
    rms = np.inf
    for tol_deg in (0.15, 0.05, None):
        ps, pl = multi_slit_only(m.peak_source, m.peak_slit)
        for _ in range(2):
            Q, sg, ep, rms = fit_set_attitude(Q, pool_dirs, centres, sig, ps, pl, sd.rate, sd.period, geometry,
                                              axis_prior)
            if not np.isfinite(rms):
                return m
            tau, _, _ = predict_phases(Q, pool_dirs, sd.rate, sd.period, geometry, sg, ep)
            ok = ps >= 0
            r = np.zeros(ps.size)
            r[ok] = circ_diff(tau[ps[ok], pl[ok] - 1], centres[ok], sd.period)
            robust = 1.4826 * float(np.median(np.abs(r[ok]))) if ok.any() else 0.0
            bad = ok & (np.abs(r) > max(4.0 * robust, 4.0 * float(np.median(sig)), 15e-6))
            if not bad.any():
                break
            ps, pl = ps.copy(), pl.copy()
            ps[bad], pl[bad] = -1, 0
        tol = (tol_deg / sd.rate) if tol_deg else max(5.0 * rms, 25e-6)
        m = evaluate_attitude(Q, pool_dirs, centres, wts, sd.rate, sd.period, geometry, tol, sg, ep)
    m.rms_s = rms
    return m


def _triangle_candidates(trips, pool_dirs, sep, pi, pj, allowed, tol_deg):
    """LINK: catalog triangles matching three triplets' separations, with the
    same handedness; sorted by RMS separation error."""
    u = np.array([t.unit for t in trips])
    d = [np.degrees(np.arccos(np.clip(u[a] @ u[b], -1, 1))) for a, b in ((0, 1), (1, 2), (2, 0))]
    edges = []
    for dd in d:
        lo, hi = np.searchsorted(sep, dd - tol_deg), np.searchsorted(sep, dd + tol_deg, side="right")
        i, j, s = pi[lo:hi], pj[lo:hi], sep[lo:hi]
        ok = allowed[i] & allowed[j]
        i, j, s = i[ok], j[ok], s[ok]
        edges.append((np.concatenate([i, j]), np.concatenate([j, i]), np.concatenate([s, s]) - dd))
    (ax, ay, ae), (bx, by, be), (cx, cy, ce) = edges
    if ax.size == 0 or bx.size == 0 or cx.size == 0:
        return []
    n = len(allowed)
    ca = dict(zip((cx.astype(np.int64) * n + cy).tolist(), ce.tolist()))  # key C*n + A
    order = np.argsort(bx, kind="stable")
    bxs = bx[order]
    out = []
    sign_obs = np.sign(np.linalg.det(u))
    for x, y, e1 in zip(ax.tolist(), ay.tolist(), ae.tolist()):
        lo, hi = np.searchsorted(bxs, y), np.searchsorted(bxs, y, side="right")
        for q in order[lo:hi]:
            zc = int(by[q])
            if zc == x:
                continue
            e3 = ca.get(zc * n + x)
            if e3 is None:
                continue
            cat = pool_dirs[[x, y, zc]]
            if np.sign(np.linalg.det(cat)) != sign_obs:
                continue
            rms = np.sqrt((e1 ** 2 + be[q] ** 2 + e3 ** 2) / 3.0)
            out.append((rms, (x, y, zc)))
    out.sort()
    return out


def _pair_candidates(trips, pool_dirs, sep, pi, pj, allowed, tol_deg, apriori_axis, geometry):
    """Two-star match: catalog pairs with the separation of two triplets and,
    with an a-priori axis, co-latitudes and azimuth difference near it."""
    u = np.array([t.unit for t in trips[:2]])
    dd = np.degrees(np.arccos(np.clip(u[0] @ u[1], -1, 1)))
    lo, hi = np.searchsorted(sep, dd - tol_deg), np.searchsorted(sep, dd + tol_deg, side="right")
    i, j = pi[lo:hi], pj[lo:hi]
    ok = allowed[i] & allowed[j]
    i, j = np.concatenate([i[ok], j[ok]]), np.concatenate([j[ok], i[ok]])
    err = np.abs(np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", pool_dirs[i], pool_dirs[j]), -1, 1))) - dd)
    if apriori_axis is not None and i.size:
        z1 = np.degrees(np.arccos(np.clip(pool_dirs[i] @ apriori_axis, -1, 1)))
        z2 = np.degrees(np.arccos(np.clip(pool_dirs[j] @ apriori_axis, -1, 1)))
        keep = (np.abs(z1 - trips[0].z_deg) < 2.5) & (np.abs(z2 - trips[1].z_deg) < 2.5)
        i, j, err = i[keep], j[keep], err[keep]
    order = np.argsort(err)
    return [(float(err[k]), (int(i[k]), int(j[k]))) for k in order]


def identify_set(sd: SetData, pool: Pool, pairs, geometry: Geometry, apriori_axis=None, max_combos=12):
    """LINK + GENTIME verification for one analysed set; sets ``sd.match`` and
    ``sd.status`` ("identified" or "not identified: why")."""
    trips = sorted(sd.triplets, key=lambda tr: -tr.count)
    if len(trips) < 2:
        sd.status = (f"not identified: {len(trips)} triplet(s) among {len(sd.peaks)} repeating peaks "
                     "(at least two usable stars are needed)")
        return sd
    pool_dirs = pool.directions_for_set(sd.set_id)
    n_all = len(pool_dirs)
    sep, pi, pj = pairs
    base = np.zeros(n_all, dtype=bool)
    base[:pool.n_stars] = True
    if apriori_axis is not None:
        base &= band_mask(pool_dirs, apriori_axis, geometry, 4.0)
    planets = np.zeros(n_all, dtype=bool)
    planets[pool.n_stars:] = True
    tiers = [base & (pool.mag[:n_all] <= BRIGHT_TIER_MAG), base]
    prior = (apriori_axis, 3.0) if apriori_axis is not None else None
    best, tried = None, []
    top = trips[:6]

    def consider(Q):
        nonlocal best
        for other in tried:
            if _same_attitude(Q, other):
                return None
        tried.append(Q)
        m = _finish_candidate(sd, Q, pool_dirs, geometry, prior)
        if not (np.isfinite(m.rms_s) and m.rms_s <= _rms_limit_s(sd)):
            m.n_sources = min(m.n_sources, 1)   # a fit that leaves more than the noise confirms nothing
        if best is None or (m.n_sources, m.n_matched, -m.rms_s) > (best.n_sources, best.n_matched, -best.rms_s):
            if best is not None and best.n_sources >= 2:
                m.runner_up = best
            best = m
        elif best is not None and m.n_sources >= 2:
            ru = getattr(best, "runner_up", None)
            if ru is None or (m.n_sources, m.n_matched) > (ru.n_sources, ru.n_matched):
                best.runner_up = m
        return m

    # Triangles (three usable stars), SCAT order: largest total count first
    if len(top) >= 3:
        combos = sorted(combinations(range(len(top)), 3), key=lambda c: -sum(top[k].count for k in c))[:max_combos]
        for tier in tiers:
            for combo in combos:
                tri = [top[k] for k in combo]
                cands = _triangle_candidates(tri, pool_dirs, sep, pi, pj, tier, SEPARATION_TOL_DEG)
                # planets are not in the pair table: they enter through verification
                for rms, (x, y, zc) in cands[:8]:
                    obs = np.array([t.unit for t in tri])
                    Q = kabsch(obs, pool_dirs[[x, y, zc]])
                    consider(Q)
                if _explains_most(best, sd):
                    break
            if _explains_most(best, sd):
                break
    # Two usable stars
    if best is None or best.n_sources < 3:
        for a, b in list(combinations(range(min(len(top), 4)), 2)):
            pair_trips = [top[a], top[b]]
            for tier in tiers:
                cands = _pair_candidates(pair_trips, pool_dirs, sep, pi, pj, tier, SEPARATION_TOL_DEG,
                                         apriori_axis, geometry)
                for err, (x, y) in cands[:40]:
                    obs = np.array([t.unit for t in pair_trips])
                    Q = kabsch(obs, pool_dirs[[x, y]])
                    consider(Q)
            if best is not None and best.n_sources >= 3:
                break
    return _decide(sd, best, apriori_axis, geometry, pool)


def _rms_limit_s(sd):
    """Largest acceptable fold-peak RMS: 4 x the median peak-centre error, at least 20 us."""
    return max(20e-6, 4.0 * float(np.median(sd.sigmas()))) if sd.peaks else 20e-6


def _explains_most(m, sd):
    """A candidate good enough to stop searching: it fits to the noise and
    confirms at least 70 % of the triplets (and at least four sources)."""
    return (m is not None and np.isfinite(m.rms_s) and m.rms_s <= _rms_limit_s(sd)
            and m.n_sources >= max(4, int(np.ceil(0.7 * len(sd.triplets)))))


def _decide(sd, best, apriori_axis, geometry, pool, method="link"):
    if best is None:
        sd.status = f"not identified: no catalog match for {len(sd.triplets)} triplet(s)"
        return sd
    ru = getattr(best, "runner_up", None)
    rms_limit = _rms_limit_s(sd)
    if not np.isfinite(best.rms_s) or best.rms_s > rms_limit:
        sd.status = (f"not identified: best match leaves {best.rms_s * 1e6:.0f} us RMS on the fold peaks "
                     f"(limit {rms_limit * 1e6:.0f} us)")
        return sd
    need = 3
    if apriori_axis is not None or best.n_matched >= 9:
        need = 2
    if best.n_sources < need:
        sd.status = (f"not identified: only {best.n_sources} source(s) confirmed by predicted transits "
                     f"({best.n_matched} peaks), {need} needed")
        return sd
    if ru is not None and ru.n_sources >= best.n_sources and ru.n_matched >= best.n_matched - 1:
        sd.status = (f"not identified: ambiguous, two attitudes confirm {best.n_sources} sources "
                     f"({best.n_matched} and {ru.n_matched} peaks)")
        return sd
    sd.match = best
    sd.method = method
    sd.status = "identified"
    return sd


def identify_set_with_axis(sd: SetData, ref_Q, ref_sigma, ref_eps, pool: Pool, geometry: Geometry):
    """A set identified with a known axis (from the other sets): vote on the
    azimuth-origin shift delta, Q = R(delta) ref_Q, then fit and verify."""
    if not sd.peaks:
        sd.status = "not identified: no repeating peaks"
        return sd
    pool_dirs = pool.directions_for_set(sd.set_id)
    tau, vis, _ = predict_phases(ref_Q, pool_dirs, sd.rate, sd.period, geometry, ref_sigma, ref_eps)
    bright = pool.mag[:len(pool_dirs)] <= BRIGHT_TIER_MAG + 0.5
    pred = tau[vis & bright[:, None]]
    c = sd.centres()
    if pred.size == 0:
        sd.status = "not identified: no catalog source predicted in the field"
        return sd
    shifts = ((pred[None, :] - c[:, None]) % sd.period).ravel()
    binw = 4 * geometry.transit_sigma_s
    hist, edges = np.histogram(shifts, bins=np.arange(0, sd.period + binw, binw))
    hist2 = hist + np.roll(hist, -1)
    k = int(np.argmax(hist2))
    shift = edges[k] + binw
    second = np.max(np.delete(hist2, [(k + d) % hist2.size for d in (-1, 0, 1)]))
    delta_deg = shift * sd.rate
    from spintrack.models.frames import R_matrix

    Q = np.asarray(R_matrix(delta_deg)) @ ref_Q
    m = _finish_candidate(sd, Q, pool_dirs, geometry, None)
    if hist2[k] < 3 or hist2[k] < 2 * second:
        sd.status = f"not identified: azimuth vote with the known axis is not decisive ({hist2[k]} vs {second})"
        return sd
    if m.n_matched < 4:
        sd.status = f"not identified: only {m.n_matched} peaks confirmed with the known axis"
        return sd
    m.runner_up = None
    return _decide(sd, m, ref_Q[2], geometry, pool, method="known-axis")
