"""Attitude in the set frame, ``u' = Q S`` with ``Q = R(s_ref) H``: fit, prediction, peak matching.

Each LINK candidate becomes an attitude (Kabsch), is refined by a small least-squares fit on the
fold peaks (axis, azimuth origin, sigma, epsilon) and is verified GENTIME-style: every source's
crossings are predicted in the fold (:func:`predict_phases`) and matched to the observed peaks
(:func:`match_peaks`). The coarse fit here is a local least squares on fold peaks; the batch
solver refines it on the raw pulses (:mod:`spintrack.filters.identify.likelihood`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spintrack.filters.identify.folding import circ_diff
from spintrack.filters.identify.geometry import Geometry
from spintrack.models.frames import H_matrix, axis_to_ra_dec, well_conditioned_frame


def kabsch(observed, catalog, weights=None):
    """Rotation Q minimising sum w |observed - Q catalog|^2 (rows are vectors)."""
    w = np.ones(len(observed)) if weights is None else np.asarray(weights, dtype=float)
    M = (observed * w[:, None]).T @ catalog
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def _rotvec_matrix(v):
    theta = float(np.linalg.norm(v))
    if theta < 1e-15:
        return np.eye(3)
    k = v / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def predict_phases(Q, directions, rate, period, geometry: Geometry, sigma_deg=None, epsilon_deg=None):
    """Fold phases (s) of every source's crossing of each slit for the set
    attitude Q (GENTIME in the fold): ``(tau (N,3), visible (N,3), off_axis (N,3))``."""
    u = directions @ Q.T
    z = np.degrees(np.arccos(np.clip(u[:, 2], -1.0, 1.0)))
    a = np.degrees(np.arctan2(u[:, 1], u[:, 0]))
    phi, off, vis = geometry.phases(z, sigma_deg, epsilon_deg)
    tau = ((a[:, None] - phi) % 360.0) / rate
    return tau % period, vis, off


@dataclass
class Match:
    Q: np.ndarray
    sigma_deg: float
    epsilon_deg: float
    peak_source: np.ndarray   # per peak: pool row or -1
    peak_slit: np.ndarray     # per peak: 1..3 or 0
    n_matched: int
    n_sources: int            # sources with >= 2 matched slits
    rms_s: float
    score: float


def evaluate_attitude(Q, pool_dirs, centres, weights, rate, period, geometry, tol_s, sigma_deg=None, epsilon_deg=None):
    tau, vis, _ = predict_phases(Q, pool_dirs, rate, period, geometry, sigma_deg, epsilon_deg)
    ps, pl, miss = match_peaks(tau, vis, centres, period, tol_s)
    ok = ps >= 0
    if ok.any():
        per_source = np.bincount(ps[ok], minlength=len(pool_dirs))
        n_sources = int(np.sum(per_source >= 2))
        rms = float(np.sqrt(np.mean(miss[ok] ** 2)))
        score = float(np.sum(weights[ok] * (per_source[ps[ok]] >= 2)))
    else:
        n_sources, rms, score = 0, np.inf, 0.0
    return Match(Q, geometry.sigma_deg if sigma_deg is None else sigma_deg,
                 geometry.epsilon_deg if epsilon_deg is None else epsilon_deg,
                 ps, pl, int(ok.sum()), n_sources, rms, score)


def fit_set_attitude(Q0, pool_dirs, centres, sigmas, ps, pl, rate, period, geometry, axis_prior=None,
                     free_slits=True):
    """Small least squares on matched peaks: rotation (3), and sigma,
    epsilon when there are enough peaks (priors 0.5 deg on each; a prior on
    the axis when ``axis_prior`` = (axis_in_Q_frame_unused, unit_S1, sigma_deg))."""
    from scipy.optimize import least_squares

    ok = ps >= 0
    idx = np.nonzero(ok)[0]
    if idx.size < 3:
        return Q0, geometry.sigma_deg, geometry.epsilon_deg, np.inf
    dirs = pool_dirs[ps[idx]]
    slits = pl[idx] - 1
    obs = centres[idx]
    w = 1.0 / np.maximum(sigmas[idx], 2e-6)
    n_slit = 2 if (free_slits and idx.size >= 7) else (1 if (free_slits and idx.size >= 5) else 0)

    def unpack(x):
        Q = _rotvec_matrix(x[:3]) @ Q0
        sg = geometry.sigma_deg + (x[3] if n_slit >= 1 else 0.0)
        ep = geometry.epsilon_deg + (x[4] if n_slit >= 2 else 0.0)
        return Q, sg, ep

    def resid(x):
        Q, sg, ep = unpack(x)
        u = dirs @ Q.T
        z = np.degrees(np.arccos(np.clip(u[:, 2], -1.0, 1.0)))
        a = np.degrees(np.arctan2(u[:, 1], u[:, 0]))
        phi, _, _ = geometry.phases(z, sg, ep)
        tau = ((a - phi[np.arange(idx.size), slits]) % 360.0) / rate
        r = circ_diff(tau, obs, period) * w
        extra = []
        if n_slit >= 1:
            extra.append(x[3] / 0.5)
        if n_slit >= 2:
            extra.append(x[4] / 0.5)
        if axis_prior is not None:
            axis_s1, prior_deg = axis_prior
            ang = np.degrees(np.arccos(np.clip(Q[2] @ axis_s1, -1.0, 1.0)))
            extra.append(ang / prior_deg)
        return np.concatenate([r, np.array(extra)])

    x0 = np.zeros(3 + n_slit)
    sol = least_squares(resid, x0, method="trf", x_scale=np.r_[np.full(3, 1e-3), np.full(n_slit, 0.1)],
                        max_nfev=60)
    Q, sg, ep = unpack(sol.x)
    r = sol.fun[:idx.size] / w
    return Q, sg, ep, float(np.sqrt(np.mean(r ** 2)))


def params_from_set_frame(Q, t_ref, rate_deg_s, sigma_deg, gamma_deg, epsilon_deg):
    """Fixed-axis parameters (ICRF, t = 0 at the tape epoch) from Q = R(s_ref) H."""
    from spintrack.models.attitude import fixed_axis_in_frame

    axis = Q[2] / np.linalg.norm(Q[2])
    P, xi1, xi2 = well_conditioned_frame(axis)
    H = np.asarray(H_matrix(xi1, xi2)) @ P       # acts on S1 components
    Rm = Q @ H.T
    s_ref = float(np.degrees(np.arctan2(Rm[0, 1], Rm[0, 0])))
    params = dict(xi1_deg=xi1, xi2_deg=xi2, s0_deg=s_ref - rate_deg_s * t_ref, sdot_deg_s=rate_deg_s,
                  sddot_deg_s2=0.0, sdddot_deg_s3=0.0, gamma_deg=float(gamma_deg), sigma_deg=float(sigma_deg),
                  epsilon_deg=float(epsilon_deg))
    if P is not np.eye(3) and not np.allclose(P, np.eye(3)):
        params = fixed_axis_in_frame(params, P.T)
    ra, dec = axis_to_ra_dec(axis)
    params["ra_deg"], params["dec_deg"] = float(ra), float(dec)
    params["s0_deg"] = float(params["s0_deg"]) % 360.0
    return params


def match_peaks(tau, vis, centres, period, tol_s, mag=None, mag_weight=0.15):
    """Assign each observed peak to a visible prediction within ``tol_s``
    (one peak per prediction, closest first). With ``mag`` (per source) the
    cost is ``d / tol + mag_weight * mag``: of two predictions inside the
    tolerance the brighter source wins, as the brighter pulse does on the
    detector (Chapter 3 I.B, GENTIME's transit-time conflicts)."""
    src, slit = np.nonzero(vis)
    m = centres.size
    ps = np.full(m, -1)
    pl = np.zeros(m, dtype=int)
    miss = np.full(m, np.inf)
    if src.size == 0 or m == 0:
        return ps, pl, miss
    pred = tau[src, slit]
    order = np.argsort(pred)
    pred_s = pred[order]
    pad = min(2, order.size)
    ext = np.concatenate([pred_s[-pad:] - period, pred_s, pred_s[:pad] + period])
    ext_k = np.concatenate([order[-pad:], order, order[:pad]])
    pos = np.searchsorted(ext, centres)
    offs = np.arange(-2, 2)
    cand = np.clip(pos[:, None] + offs[None, :], 0, ext.size - 1)        # (m, 4)
    d = np.abs(ext[cand] - centres[:, None])
    k = ext_k[cand]
    cost = d / tol_s
    if mag is not None:
        cost = cost + mag_weight * np.asarray(mag, dtype=float)[src[k]]
    cost = np.where(d <= tol_s, cost, np.inf)
    best_col = np.argmin(cost, axis=1)
    rows = np.arange(m)
    kbest, dbest, cbest = k[rows, best_col], d[rows, best_col], cost[rows, best_col]
    ok = np.isfinite(cbest)
    taken = {}
    for i in np.nonzero(ok)[0][np.argsort(cbest[ok])]:
        if kbest[i] not in taken:
            taken[kbest[i]] = i
    for kk, i in taken.items():
        ps[i], pl[i], miss[i] = src[kk], slit[kk] + 1, dbest[i]
    return ps, pl, miss



def multi_slit_only(ps, pl):
    ps, pl = ps.copy(), pl.copy()
    ok = ps >= 0
    if ok.any():
        counts = np.bincount(ps[ok])
        single = ok & (counts[np.where(ok, ps, 0)] < 2)
        ps[single], pl[single] = -1, 0
    return ps, pl
