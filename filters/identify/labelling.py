"""Labels on the fold: GENTIME + COMPAR on the raw pulses of an identified set, and the Moon.

Every peak matched to a prediction (triplet members, single- and double-slit detections,
planets), weak clusters at the predicted places of sources seen elsewhere, the Moon's
trailing-edge egress (pulse centre + width/2, Chapter 2 E), the rest noise; transit-time conflicts
(two predictions within a rotational slit width, ROTSW) are reported. This is the fallback of the
posterior labelling (:mod:`spintrack.filters.identify.likelihood`), which shares the Moon labels.
"""
from __future__ import annotations

import numpy as np

from spintrack.filters.identify.attitude_fit import match_peaks, predict_phases
from spintrack.filters.identify.folding import circ_diff
from spintrack.filters.identify.geometry import Geometry
from spintrack.filters.identify.link import SetData
from spintrack.filters.identify.pool import Pool
from spintrack.models.sensors.slit_scanner import slit_phase_deg

WEAK_FALSE_PROBABILITY = 1e-4  # a faint source's cluster at its predicted place: Poisson false-alarm level


def rotational_slit_width_s(geometry, rate):
    """ROTSW: the rotational slit width in time (7.6 arcmin at 600 deg/s: 211 us)."""
    return geometry.slit_width_arcmin / 60.0 / rate


def label_set(sd: SetData, pool: Pool, geometry: Geometry, moon=None):
    """Labels for every pulse of an identified set: ``(source_idx (n,), slit (n,),
    conflicts list, peak table)``; source index -1 is noise, -2 the Moon."""
    m = sd.match
    n = sd.t.size
    lab_src = np.full(n, -1)
    lab_slit = np.zeros(n, dtype=int)
    pool_dirs = pool.directions_for_set(sd.set_id)
    tau, vis, _ = predict_phases(m.Q, pool_dirs, sd.rate, sd.period, geometry, m.sigma_deg, m.epsilon_deg)
    sigma = _pulse_sigma_s(sd, geometry)
    rotsw = rotational_slit_width_s(geometry, sd.rate)
    src, slit = np.nonzero(vis)
    pred = tau[src, slit]
    conflicts = _predicted_conflicts(sd, pool, src, slit, pred, rotsw)
    # matched peaks (tight tolerance)
    tol = max(5.0 * m.rms_s, 40e-6) if np.isfinite(m.rms_s) else 100e-6
    matched, peak_count, source_count = _matched_transits(sd, pool, tau, vis, tol)
    weak = _weak_clusters(sd, tau, src, slit, matched, sigma, tol, rotsw)
    matched.update(weak)
    cand = _compar_candidates(sd, matched, weak, sigma)
    blocked = _ambiguous_transits(sd, pool, matched, weak, src, pred, sigma, rotsw, source_count, peak_count,
                                  conflicts)
    _assign_nearest([cd for cd in cand if (cd[2], cd[3]) not in blocked], lab_src, lab_slit)
    # the Moon: trailing-edge egress = centre + width/2 (Chapter 2 E)
    if moon is not None:
        unit, radius_deg = moon
        moon_lab = label_moon(sd, m, unit, radius_deg, geometry, lab_src)
        for r, j in moon_lab:
            lab_src[r], lab_slit[r] = -2, j
    return lab_src, lab_slit, conflicts, matched


def _pulse_sigma_s(sd, geometry):
    """Per-pulse timing noise: the configured value, or the spread measured in
    the repeating peaks if larger (daylight residuals reach 45-90 us)."""
    spread = [p.sigma_s * np.sqrt(p.count) for p in sd.peaks if p.count >= 8]
    return max(geometry.transit_sigma_s, float(np.median(spread)) if spread else 0.0)


def _predicted_conflicts(sd, pool, src, slit, pred, rotsw):
    """Conflicts: predicted transits (any slit; fold phases ``pred`` of sources
    ``src`` in slits ``slit``) closer than ROTSW, as GENTIME reports them."""
    period = sd.period
    order = np.argsort(pred)
    conflicts = []
    if order.size > 1:
        ps_sorted = pred[order]
        gaps = np.diff(np.concatenate([ps_sorted, ps_sorted[:1] + period]))
        for q in np.nonzero(gaps < rotsw)[0]:
            a, b = order[q], order[(q + 1) % order.size]
            conflicts.append({"set": int(sd.set_id), "sources": [pool.names[src[a]], pool.names[src[b]]],
                              "slits": [int(slit[a] + 1), int(slit[b] + 1)],
                              "separation_us": float(gaps[q] * 1e6)})
    return conflicts


def _matched_transits(sd, pool, tau, vis, tol):
    """Fold peaks matched to predictions within ``tol`` (the brighter source
    wins a tie): ``{(source, slit): (centre, median width)}``, the matched
    peak's count per (source, slit), and each source's largest peak count."""
    centres = sd.centres()
    ps, pl, _ = match_peaks(tau, vis, centres, sd.period, tol, pool.mag[:len(tau)])
    matched = {(int(ps[i]), int(pl[i])): (centres[i], sd.peaks[i].width_s) for i in range(len(sd.peaks))
               if ps[i] >= 0}
    peak_count = {(int(ps[i]), int(pl[i])): sd.peaks[i].count for i in range(len(sd.peaks)) if ps[i] >= 0}
    source_count = {}
    for (s_i, _j), c in peak_count.items():
        source_count[s_i] = max(source_count.get(s_i, 0), c)
    return matched, peak_count, source_count


def _weak_clusters(sd, tau, src, slit, matched, sigma, tol, rotsw):
    """Weak clusters at predicted transits of other sources (no look-elsewhere:
    a fixed place), among the pulses outside the repeating peaks, kept when
    their count passes the Poisson false-alarm level WEAK_FALSE_PROBABILITY:
    ``{(source, slit): (centre, nan)}``."""
    from scipy.stats import poisson

    period = sd.period
    in_peak = np.zeros(sd.t.size, dtype=bool)
    for p in sd.peaks:
        in_peak[p.members] = True
    ts = sd.t[sd.star_mask & ~in_peak]
    ph = np.sort((ts - sd.t_ref) % period)
    hw = 3.0 * sigma
    mu = ts.size * 2 * (hw + tol) / period
    k_weak = max(3, int(poisson.isf(WEAK_FALSE_PROBABILITY, mu)) + 1)
    strong = np.array([c for c, _ in matched.values()])
    strong_sources = {s_i for (s_i, _j) in matched}
    weak = {}
    for s_i, j in zip(src, slit):
        key = (int(s_i), int(j + 1))
        if key in matched or int(s_i) not in strong_sources:
            continue   # weak clusters only complete sources that repeat in another slit
        c = tau[s_i, j]
        if strong.size and np.min(np.abs(circ_diff(strong, c, period))) < rotsw:
            continue
        d = circ_diff(ph, c, period)
        sel = np.abs(d) <= hw + tol
        if sel.sum() >= k_weak:
            weak[key] = ((c + float(np.median(d[sel]))) % period, np.nan)
    return weak


def _compar_candidates(sd, matched, weak, sigma):
    """COMPAR: raw pulses against the labelled peaks (within 3.5 sigma, 2.5
    for weak clusters, and of the peak's width where it is known):
    ``(|offset|, pulse, source, slit, scan)`` for every candidate pairing."""
    period = sd.period
    phase = (sd.t - sd.t_ref) % period
    tol_p = 3.5 * sigma
    cand = []
    for (s_i, j), (c, wmed) in matched.items():
        d = circ_diff(phase, c, period)
        tol_here = tol_p if (s_i, j) not in weak else 2.5 * sigma
        sel = np.nonzero((np.abs(d) <= tol_here) & sd.star_mask)[0]
        if np.isfinite(wmed) and wmed > 0:
            sel = sel[np.abs(np.log(sd.width[sel] / wmed)) <= 0.35]
        for r in sel:
            cand.append((abs(d[r]), int(r), s_i, j, int(np.round((sd.t[r] - sd.t_ref - c) / period))))
    return cand


def _ambiguous_transits(sd, pool, matched, weak, src, pred, sigma, rotsw, source_count, peak_count, conflicts):
    """Ambiguous conflicts: a matched transit with another source's prediction
    within ROTSW, both bright enough to be seen. Returns the set of such
    (source, slit), whose pulses are left unlabelled, and marks their entries
    of ``conflicts`` ``"unlabelled"``."""
    period = sd.period
    seen = {s_i for (s_i, j) in matched if (s_i, j) not in weak}   # sources with a repeating peak
    blocked = []
    for (s_i, j), (c, _w) in matched.items():
        near = np.abs(circ_diff(pred, c, period)) < min(rotsw, 3.0 * sigma)
        for q in np.nonzero(near)[0]:
            other = int(src[q])
            if other == s_i:
                continue
            # ambiguous only if the other source repeats about as often as this transit's peak
            if (other in seen and abs(pool.mag[other] - pool.mag[s_i]) < 1.0
                    and source_count.get(other, 0) >= 0.5 * peak_count.get((s_i, j), 0)):
                blocked.append((s_i, j))
                for cf in conflicts:
                    if {pool.names[s_i], pool.names[other]} == set(cf["sources"]):
                        cf["unlabelled"] = True
    return set(blocked)


def _assign_nearest(cand, lab_src, lab_slit):
    """Label the pulses of ``cand`` (COMPAR pairings) nearest first: one pulse
    per transit and scan, one transit per pulse (``lab_src``/``lab_slit`` in place)."""
    taken_transit = set()
    for d, r, s_i, j, k in sorted(cand):
        if lab_src[r] != -1 or (s_i, j, k) in taken_transit:
            continue
        taken_transit.add((s_i, j, k))
        lab_src[r], lab_slit[r] = s_i, j


def label_moon(sd, m, unit, radius_deg, geometry, lab_src):
    zeta = 0.5 * geometry.slit_width_arcmin / 60.0 * np.pi / 180.0 * np.sin(np.radians(geometry.zenith_centre_deg))
    offset = np.sin(np.radians(radius_deg) + zeta)
    u = m.Q @ unit
    z = np.degrees(np.arccos(np.clip(u[2], -1, 1)))
    a = np.degrees(np.arctan2(u[1], u[0]))
    phi, off, vis = slit_phase_deg(z, m.sigma_deg, geometry.gamma_deg, m.epsilon_deg, geometry.offset_deg,
                                   geometry.halfwidth_deg + radius_deg, egress_offset=offset)
    out = []
    w = np.nan_to_num(sd.width, nan=0.0)
    egress = sd.t + 0.5 * w
    phase = (egress - sd.t_ref) % sd.period
    free = lab_src == -1
    for j in range(3):
        if not vis[0, j]:
            continue
        c = ((a - phi[0, j]) % 360.0) / sd.rate
        d = circ_diff(phase, c, sd.period)
        sel = np.nonzero(free & (np.abs(d) <= 400e-6) & (w > 300e-6))[0]
        if sel.size < 3:
            continue
        centre = float(np.median(d[sel]))
        spread = max(4.0 * 1.4826 * float(np.median(np.abs(d[sel] - centre))), 30e-6)
        sel = sel[np.abs(d[sel] - centre) <= spread]
        if sel.size < 3:
            continue
        scan = np.round((egress[sel] - sd.t_ref - c - centre) / sd.period)
        best = {}
        for r, k in zip(sel, scan):
            if k not in best or abs(d[r] - centre) < abs(d[best[k]] - centre):
                best[k] = r
        out.extend((int(r), j + 1) for r in best.values())
    return out
