"""Batched whole-tape engine for the sequential EKF and UKF (issue 5, speed).

The same filter as :class:`spintrack.filters.scanner.sequential.Filter` -- state, random-walk process noise, chi-square
gate, association window, score with the detection prior and the pulse-width likelihood, clutter
likelihood-ratio test, rarely-detected-source posterior test, look-ahead (the best pulse of a gate wins),
Joseph update, filterpy's Merwe sigma points -- run over a whole tape one data set at a time instead of
one pulse at a time:

1. **Acquisition** as the :class:`~spintrack.filters.scanner.sequential.Tracker` does it (identification + batch solve of
   the first data set, or ``initial=``; the tracker's ``_start`` builds the filter, the tracked sources
   and their detection prior); divergence re-acquires on the rest of the set, as the tracker.
2. **Sky**: the apparent directions of the tracked sources only, at the sets' nominal mid times
   (:class:`~spintrack.filters.scanner.sequential.Sky`'s definition), at nodes at most :data:`NODE_S` apart, interpolated
   linearly: the orbital aberration (3.07 km/s, 2.1 arcsec) turns once a day, so the interpolation error
   is below ``2.1 arcsec (2 pi 600 s / 86400 s)^2 / 8 = 5e-4 arcsec``. Sets spanning at most
   :data:`ONE_NODE_S` share one node at mid-span: the aberration moves by at most ``2.1 arcsec (2 pi /
   86400 s) 60 s = 0.009 arcsec`` (15 ns of transit time at 637 deg/s) from it.
3. **Candidates** per set from the estimate at its start: the closed-form crossing azimuths of the fixed
   axis (:meth:`SlitScanner.crossing_azimuths_deg`, numpy) and the inverted cubic azimuth; per pulse the
   :data:`K_CANDIDATES` nearest transits (``searchsorted``), kept if they can enter the pulse's window.
   Each candidate's batch residual ``r = g / (dg/dt)`` and its gradient are linearised once per set at the
   set's first state (GENTIME, :mod:`spintrack.filters.scanner.sequential`): closed-form chain rule in numpy
   (:func:`residual_gradient`, checked against jax's autodiff), predictions corrected to first order
   ``r + J dx``; a pulse whose prior moves past the per-pulse filter's tolerances
   (:data:`spintrack.filters.scanner.sequential.RELINEARISE`) is re-linearised at it.
4. **Association** (:meth:`_Run._one_pass`): every pulse of the set is associated under the prediction from
   the set's first state (its covariance propagated by ``Q dt``; after acquisition the state moves by much
   less than the gate within a set); given the associations, every pulse's prior follows from the Kalman
   recursion over the associated pulses (one jitted ``jax.lax.scan``, Joseph form, :func:`kalman_over`; for
   the UKF the measurement rows are its statistical linearisation, ``H = Pxz^T P^-1``, ``R_eff = S - H P
   H^T``, from the sigma points of each prior through the full residual -- the UKF's gain, update and
   ``S``). Under those priors every association is decided again, vectorised over the set
   (:meth:`SetPass.decide`: window, gate, score with the detection prior and the width models accumulated
   over the set's associations before each pulse, clutter likelihood-ratio and rare-source tests, one pulse
   per transit -- the best score); changed decisions are adopted and the recursion re-run until at most
   :data:`ONE_PASS_SETTLED` of the decisions still change (1-3 rounds after acquisition). A pulse's decision
   depends only on its prior (the updates before it), clutter count, width ratio and linearisation, so each
   round after the first re-runs the recursion (EKF) from the first update that changed and decides again
   from the first pulse with a changed input, copying the rest (bitwise the same as a full round); the
   decisions, width ratios and priors are computed on the valid (pulse, candidate) pairs only. Last, every update
   is checked under its final prior and dropped (the recursion re-run without it) if its decision no longer
   holds: no pulse that fails the gate, the window or the clutter test under its actual prior updates the
   state. Not bit-identical to the per-pulse filter (which holds an association until its gate closes and
   compares the next pulse under the prior without it): on the seeded passes of tests/test_scan_filter.py
   and bench_sequential the decisions agree on > 99.5 % of the pulses and the estimates agree with the batch
   solution of the same pulses. When the decisions do not settle within :data:`ONE_PASS_ROUNDS` rounds (a
   diffuse prior) the set falls back to the exact fixed point of the per-pulse filter (:class:`SetPass`,
   :meth:`_Run._fixed_point`: associations including the held-association rule, iterated until nothing
   changes; if that does not settle within :data:`MAX_ITERATIONS` the prefix whose decisions stopped
   changing is exact and kept, and the set restarts after it).
5. **Divergence** as the tracker's tests, on the set's outputs in numpy (windowed NIS every 10 updates,
   starvation, association rate); the set is cut at the first failing pulse, the segment closed and the
   tracker's acquisition restarts on the rest of the set. Starvation counts the transits predicted since
   the last update while pulses were arriving: a gap in the data (> 0.5 s without a pulse) is not one, as
   the tracker's transit table starts anew after it.

The history (priors and posteriors per update, converted from the engine's arrays when first read:
``_history_builder``, :class:`spintrack.filters.scanner.sequential.LazyHistory`; the filter's raw per-update
lists hold the per-set stacks until read, :class:`LazyRows`), ``Update`` records (NIS
and its acceptance region; created in bulk when first read, :class:`LazyUpdates`), width models, clutter count
and the final state land in an ordinary :class:`~spintrack.filters.scanner.sequential.Filter`, so
:func:`spintrack.filters.scanner.sequential.result_of` (RTS smoother, consistency block) works unchanged. Settings the engine
does not implement (``lookahead=False``, spin-acceleration process noise) fall back to the per-pulse engine.
Why not one ``lax.scan`` step per pulse: on XLA:CPU a bare 7-state Joseph step costs ~3 us and the full
association step ~20 us (per-operation dispatch inside the loop), slower than the per-pulse numpy path;
batching the association over a set leaves the scan only the plain recursion (~0.6 us a step, the kernel
called synchronously, :mod:`spintrack.models.jaxconfig`). The residual gradients stay in numpy: jitted by XLA:CPU the
same closed form is 1.3-3x slower (its sine and cosine). docs/performance.md has the time budget.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from spintrack.filters.scanner import sequential as sq

K_CANDIDATES = 4          # nearest predicted transits examined per pulse
MAX_ITERATIONS = 8        # fixed-point iterations per data set (associations and linearisation)
NODE_S = 600.0            # sky directions: interpolation nodes at most this far apart
ONE_NODE_S = 120.0        # sky directions: sets spanning at most this share one node at mid-span
ONE_PASS_ROUNDS = 4       # association rounds under the actual priors before the exact fixed point takes over
ONE_PASS_SETTLED = 0.002  # a set is settled when at most this fraction of its decisions still change
NEAR_S = 0.05             # nothing predicted within this of a pulse: noise (as the per-pulse filter)


# ------------------------------------------------------------------ sky
def set_directions(sky: "sq.Sky", keep: np.ndarray, set_times: dict) -> dict:
    """``{set_id: (len(keep), 3)}`` apparent directions (S1, rotated like :meth:`Sky.directions`) of
    the tracked sources at each set's nominal time, from nodes at most :data:`NODE_S` apart
    (linear interpolation, renormalised; error below 5e-4 arcsec, module docstring), or from one node at
    mid-span when the sets span at most :data:`ONE_NODE_S` (error below 0.009 arcsec)."""
    from skyfield.api import Star

    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    keep = np.asarray(keep, dtype=int)
    sids = sorted(set_times)
    times = np.array([float(set_times[s]) for s in sids])
    lo, hi = float(times.min()), float(times.max())
    n_nodes = 1 if hi - lo <= ONE_NODE_S else int(math.ceil((hi - lo) / NODE_S)) + 1
    nodes = np.linspace(lo, hi, n_nodes) if n_nodes > 1 else np.array([0.5 * (lo + hi)])
    n_star = len(sky.star_names)
    star_idx = keep[keep < n_star]
    planet_idx = keep[keep >= n_star] - n_star
    sc = sky.config.spacecraft
    tm = time_from_utc(sky.epoch, nodes)
    pos, vel = eph.spacecraft_geostationary(tm, sc.longitude_deg, sc.latitude_deg)
    out_nodes = np.zeros((n_nodes, keep.size, 3))
    col = {int(k): j for j, k in enumerate(keep)}
    if star_idx.size:
        st = sky.sky
        sub = Star(ra_hours=np.atleast_1d(st.ra.hours)[star_idx], dec_degrees=np.atleast_1d(st.dec.degrees)[star_idx],
                   ra_mas_per_year=np.atleast_1d(st.ra_mas_per_year)[star_idx],
                   dec_mas_per_year=np.atleast_1d(st.dec_mas_per_year)[star_idx],
                   parallax_mas=np.atleast_1d(st.parallax_mas)[star_idx], epoch=st.epoch)
        cols = [col[int(k)] for k in star_idx]
        for i in range(n_nodes):
            d = np.atleast_2d(eph.apparent_star_directions(sub, time_from_utc(sky.epoch, nodes[i]), pos[i], vel[i]))
            out_nodes[i, cols] = d
    # planets at each set's time itself (their parallax from the spacecraft turns once a day: ~1 arcsec a minute)
    planet_dirs = np.zeros((times.size, keep.size, 3))
    if planet_idx.size:
        tm_sets = time_from_utc(sky.epoch, times)
        pos_s, vel_s = eph.spacecraft_geostationary(tm_sets, sc.longitude_deg, sc.latitude_deg)
        for p in planet_idx:
            unit, _ = eph.apparent_body(sky.planets[int(p)], tm_sets, pos_s, vel_s)
            planet_dirs[:, col[int(p) + n_star]] = np.reshape(unit, (times.size, 3))
    is_planet = np.zeros(keep.size, dtype=bool)
    is_planet[[col[int(p) + n_star] for p in planet_idx]] = True
    rot = None if sky.rotation is None else np.asarray(sky.rotation, dtype=float)
    out = {}
    for i, (s, t) in enumerate(zip(sids, times)):
        if n_nodes == 1:
            d = out_nodes[0].copy()
        else:
            j = min(int(np.searchsorted(nodes, t, side="right")) - 1, n_nodes - 2)
            w = (t - nodes[j]) / (nodes[j + 1] - nodes[j])
            d = (1.0 - w) * out_nodes[j] + w * out_nodes[j + 1]
            d[~is_planet] /= np.linalg.norm(d[~is_planet], axis=1, keepdims=True)
        d[is_planet] = planet_dirs[i, is_planet]
        out[s] = d if rot is None else d @ rot.T
    return out


# ------------------------------------------------------------------ candidate transits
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


# ------------------------------------------------------------------ the compiled pieces
_KERNELS: dict = {}


def residual_gradient(q, tau_s, direction, slit_index, columns=None, source=None):
    """:func:`spintrack.filters.scanner.sequential.transit_residual` and its gradient over the nine parameters of
    :data:`spintrack.filters.scanner.sequential.PARAM_ORDER`, in closed form (numpy, broadcasting over rows): ``(r (M,),
    dr/dq (M, 9))`` with ``q`` a sequence of nine arrays (M,) or scalars. The chain rule through
    ``g = n . (R(s) u)`` and ``dg/dt = (n1 a2 - n2 a1) sdot pi/180`` (``u = H(xi1, xi2) S``, ``a = R(s) u``
    the first two components, ``n`` the slit normal); tests/test_scan_filter.py checks it against jax's
    autodiff of the same function. ``columns``: only these of the nine (in this order), e.g. the free
    parameters. ``source``: ``direction`` holds one row per source and ``source`` the row of each residual
    (the axis angles must then be the same for every row): the axis terms are computed once per source."""
    d = math.pi / 180.0
    x1, x2 = np.asarray(q[0]) * d, np.asarray(q[1]) * d
    c1, s1, c2, s2 = np.cos(x1), np.sin(x1), np.cos(x2), np.sin(x2)
    S1, S2, S3 = direction[..., 0], direction[..., 1], direction[..., 2]
    # u = H(xi1, xi2) S and its partials per radian of xi1 and xi2 (du3/dxi2 = u1)
    terms = (c2 * S1 + s1 * s2 * S2 - c1 * s2 * S3, c1 * S2 + s1 * S3, s2 * S1 - s1 * c2 * S2 + c1 * c2 * S3,
             c1 * s2 * S2 + s1 * s2 * S3, -s1 * S2 + c1 * S3, -c1 * c2 * S2 - s1 * c2 * S3,
             -s2 * S1 + s1 * c2 * S2 - c1 * c2 * S3)
    if source is not None:
        terms = tuple(np.broadcast_to(u, np.shape(direction)[:-1])[source] for u in terms)
    u1, u2, u3, u1_1, u2_1, u3_1, u1_2 = terms
    u3_2 = u1
    t = tau_s
    t2, t3 = t * t / 2.0, t * t * t / 6.0
    s = q[2] + q[3] * t + q[4] * t2 + q[5] * t3
    rate = q[3] + q[4] * t + q[5] * t2
    k6 = 1.0 - slit_index
    rho = (q[8] + k6 * q[6]) * d
    sg = q[7] * d
    sr, cr, ssg, csg = np.sin(rho), np.cos(rho), np.sin(sg), np.cos(sg)
    n1, n2, n3 = -sr * csg, cr, sr * ssg
    cs, sn = np.cos(s * d), np.sin(s * d)
    a1, a2 = cs * u1 + sn * u2, -sn * u1 + cs * u2
    g = n1 * a1 + n2 * a2 + n3 * u3
    D = n1 * a2 - n2 * a1
    dg = D * rate * d
    # partials of g and D
    gu1, gu2, gu3 = n1 * cs - n2 * sn, n1 * sn + n2 * cs, n3
    Du1, Du2 = -n1 * sn - n2 * cs, n1 * cs - n2 * sn
    g_x1 = (gu1 * u1_1 + gu2 * u2_1 + gu3 * u3_1) * d
    D_x1 = (Du1 * u1_1 + Du2 * u2_1) * d
    g_x2 = (gu1 * u1_2 + gu3 * u3_2) * d
    D_x2 = Du1 * u1_2 * d
    g_s, D_s = D * d, -(n1 * a1 + n2 * a2) * d                  # per degree of azimuth
    n1_r, n2_r, n3_r = -cr * csg, -sr, cr * ssg                 # per radian of rho
    g_rho, D_rho = (n1_r * a1 + n2_r * a2 + n3_r * u3) * d, (n1_r * a2 - n2_r * a1) * d
    g_sg, D_sg = (sr * ssg * a1 + sr * csg * u3) * d, sr * ssg * a2 * d
    inv = 1.0 / dg
    r = g * inv
    shape = np.broadcast(r, t).shape
    cols = tuple(range(9)) if columns is None else tuple(columns)
    out = np.empty(shape + (len(cols),))
    one = np.ones(shape)
    # r = g / (D rate d): dr = g_q / dg - r (D_q / D + rate_q / rate), per parameter (g_q, D_q, rate_q; None: 0)
    partial = {0: lambda: (g_x1, D_x1, None), 1: lambda: (g_x2, D_x2, None), 2: lambda: (g_s * one, D_s, None),
               3: lambda: (g_s * t, D_s * t, 1.0), 4: lambda: (g_s * t2, D_s * t2, t),
               5: lambda: (g_s * t3, D_s * t3, t2), 6: lambda: (g_rho * k6, D_rho * k6, None),
               7: lambda: (g_sg, D_sg, None), 8: lambda: (g_rho, D_rho, None)}
    r_D, r_rate = r / D, r / rate
    for j, i in enumerate(cols):
        g_q, D_q, rate_q = partial[i]()
        col = g_q * inv - D_q * r_D
        out[..., j] = col if rate_q is None else col - rate_q * r_rate
    return r, out


def linearise(n, free_cols, qfix, x, tau, dirs, slit, source=None):
    """Residuals and gradients over the free parameters at ``x`` (one state per row, ``(M, n)``, or one
    state for every row, ``(n,)``): :func:`residual_gradient` with the fixed parameters ``qfix`` (nine,
    :data:`sq.PARAM_ORDER`)."""
    q = [qfix[i] for i in range(9)]
    for j, col in enumerate(free_cols):
        q[col] = x[..., j]
    return residual_gradient(q, tau, dirs, slit, free_cols, source)


def _kf_kernel(n: int):
    """jit of the Kalman filter over given scalar measurements ``z = H dx + v`` (``v ~ N(0, R)``), with the
    random-walk prior ``P + diag(q dt)`` before each: ``jax.lax.scan``, Joseph form (written symmetric) -- the
    per-pulse filter's update once the associations and the measurement rows are known."""
    key = ("kf", n)
    if key not in _KERNELS:
        from spintrack.models.jaxconfig import jax, jnp

        def step(carry, inp):
            dx, P, q = carry
            H, z, R, dt = inp
            Pp = P + jnp.diag(q * dt)
            PH = jnp.sum(Pp * H[None, :], axis=1)
            S = jnp.sum(H * PH) + R
            K = PH / S
            # Joseph form (I - K H) P (I - K H)^T + R K K^T, expanded: P - (K PH^T + PH K^T) + S (K K^T), each
            # term symmetric as written (entry ij and ji are the same products summed in the other order), so no
            # symmetrisation step: the asymmetry left is rounding of fused multiply-adds, ~1e-19 of the entries
            Pn = Pp - (K[:, None] * PH[None, :] + PH[:, None] * K[None, :]) + S * (K[:, None] * K[None, :])
            nu = z - jnp.sum(H * dx)
            dxn = dx + K * nu
            return (dxn, Pn, q), (dxn, Pn, nu, S)

        chunk = 8

        @jax.jit
        def run(dx0, P0, q, H, z, R, dt, m):
            # chunks of 8 unrolled steps in a while loop that stops after the m real rows: the padded bucket
            # fixes the compiled shape, not the work; P0 symmetrised once (rounding does not accumulate over sets)
            P0 = 0.5 * (P0 + P0.T)
            size = H.shape[0]
            nch = size // chunk
            xs = (H.reshape(nch, chunk, n), z.reshape(nch, chunk), R.reshape(nch, chunk), dt.reshape(nch, chunk))
            bufs = (jnp.zeros((nch, chunk, n)), jnp.zeros((nch, chunk, n, n)), jnp.zeros((nch, chunk)),
                    jnp.zeros((nch, chunk)))

            def body(state):
                i, dx, P, b = state
                (dx, P, _), o = jax.lax.scan(step, (dx, P, q), tuple(x[i] for x in xs), unroll=chunk)
                return i + 1, dx, P, tuple(bb.at[i].set(oo) for bb, oo in zip(b, o))

            _, _, _, b = jax.lax.while_loop(lambda st: st[0] < (m + chunk - 1) // chunk, body, (0, dx0, P0, bufs))
            return tuple(bb.reshape((size,) + bb.shape[2:]) for bb in b)

        _KERNELS[key] = run
    return _KERNELS[key]


def kalman_over(P0, qdiag, H, z, R, dt, dx0=None, priors=True):
    """``(dx_prior, P_prior, dx_post, P_post, innovation, S)`` per measurement, from ``(dx0, P0)`` (``dx0``
    zeros by default) before the first (:func:`_kf_kernel`, which returns the posteriors only: the priors are the
    previous posteriors plus ``Q dt``, :func:`priors_of`; ``None`` with ``priors=False``; rows padded to a
    power-of-two bucket with measurements of infinite variance)."""
    from spintrack.models.sensors.base import bucket_size

    m = z.shape[0]
    size = bucket_size(max(m, 1), 256)
    pad = size - m
    if pad:
        H = np.concatenate([H, np.zeros((pad, H.shape[1]))])
        z = np.concatenate([z, np.zeros(pad)])
        R = np.concatenate([R, np.full(pad, 1e300)])
        dt = np.concatenate([dt, np.zeros(pad)])
    n = P0.shape[0]
    dx0 = np.zeros(n) if dx0 is None else dx0
    dx_post, P_post, nu, S = (np.asarray(o)[:m] for o in _kf_kernel(n)(dx0, P0, qdiag, H, z, R, dt, m))
    if not priors:
        return None, None, dx_post, P_post, nu, S
    dx_prior, P_prior = priors_of(dx0, P0, dx_post, P_post, qdiag, dt[:m])
    return dx_prior, P_prior, dx_post, P_post, nu, S


def priors_of(x0, P0, x_post, P_post, qdiag, dt):
    """The priors of a Kalman recursion from its posteriors: ``(x0, P0)`` before the first measurement, the
    previous posterior after it, each plus ``diag(q) dt`` (``dt`` per measurement)."""
    x_prior = np.concatenate([x0[None], x_post[:-1]])
    P_prior = np.concatenate([P0[None], P_post[:-1]])
    n = P0.shape[0]
    P_prior.reshape(-1, n * n)[:, ::n + 1] += qdiag[None, :] * dt[:, None]    # the diagonal (a view)
    return x_prior, P_prior


def inv_spd(M: np.ndarray) -> np.ndarray:
    """Inverses of a stack ``(..., n, n)`` of symmetric positive definite matrices, vectorised over the
    stack (Gauss-Jordan on the unit-diagonal equilibrated matrix ``D M D``, ``D = diag(M)^-1/2``; no
    pivoting is needed for a positive definite matrix). numpy's batched ``inv`` loops over the stack in
    LAPACK, ~3 us per 7 x 7 matrix; this costs a few dozen whole-stack operations."""
    d = 1.0 / np.sqrt(np.diagonal(M, axis1=-2, axis2=-1))
    A = M * d[..., :, None] * d[..., None, :]
    n = A.shape[-1]
    X = np.broadcast_to(np.eye(n), A.shape).copy()
    A = A.copy()
    for k in range(n):
        piv = 1.0 / A[..., k, k]
        A[..., k, :] *= piv[..., None]
        X[..., k, :] *= piv[..., None]
        col = A[..., :, k].copy()
        col[..., k] = 0.0
        A -= col[..., :, None] * A[..., k, None, :]
        X -= col[..., :, None] * X[..., k, None, :]
    X = X * d[..., :, None] * d[..., None, :]
    return 0.5 * (X + np.swapaxes(X, -1, -2))


def cholesky_lower(M: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors of a stack of positive definite matrices, vectorised over the stack
    (the same factor as ``np.linalg.cholesky``)."""
    n = M.shape[-1]
    Lo = np.zeros_like(M)
    for j in range(n):
        s = M[..., j, j] - np.sum(Lo[..., j, :j] ** 2, axis=-1)
        Lo[..., j, j] = np.sqrt(s)
        if j + 1 < n:
            Lo[..., j + 1:, j] = (M[..., j + 1:, j] - np.einsum("...ik,...k->...i", Lo[..., j + 1:, :j],
                                                                  Lo[..., j, :j])) / Lo[..., j, j, None]
    return Lo


class PriorCov:
    """The per-pulse prior covariances ``Ps[m] + diag(q) dt`` (``m``, ``dt`` per pulse), gathered for the rows
    asked for (``prior[rows]``) instead of built for every pulse."""

    def __init__(self, Ps, m, dt, qdiag):
        self.Ps, self.m, self.dt, self.q = Ps, m, dt, qdiag

    def __getitem__(self, rows):
        P = self.Ps[self.m[rows]]
        n = P.shape[-1]
        P.reshape(P.shape[:-2] + (n * n,))[..., ::n + 1] += self.q * self.dt[rows][..., None]   # the diagonal (a view)
        return P

    def quadratic(self, rows, JJ, JJq):
        """``J P J^T`` of the prior at each of ``rows`` (pulses) with its own row ``J``, given ``JJ``
        (:func:`outer_flat`) and ``JJq = (J * J) . q``: one product with the flattened covariances, no
        matrix-vector product per row."""
        n = self.Ps.shape[-1]
        return np.einsum("vk,vk->v", JJ, self.Ps.reshape(-1, n * n)[self.m[rows]]) + JJq * self.dt[rows]


def outer_flat(J: np.ndarray) -> np.ndarray:
    """The flattened outer products ``J_i J_j`` of each row of ``J`` (``(V, n)`` -> ``(V, n n)``):
    ``outer_flat(J) . P.ravel() = J P J^T``."""
    V, n = J.shape
    return (J[:, :, None] * J[:, None, :]).reshape(V, n * n)


class SetPass:
    """The filter over one data set's pulses, batched over the pulses (numpy), iterated to the fixed
    point of the per-pulse filter: each pulse's association (gate, window, score, clutter test, best
    pulse of a transit's gate) is decided with the prior of the per-pulse recursion at its time, and each
    prior follows from the associations before it.

    Given the associations, the priors and posteriors follow from the Kalman recursion over the
    associated pulses (:func:`kalman_over`, Joseph form, the random-walk ``Q dt`` between updates) with the
    measurement rows of the EKF (the batch residual linearised at each pulse's prior) or of the UKF
    (its statistical linearisation from filterpy's sigma points through the full residual: the same gain,
    update and ``S``); given the priors, every association follows (:meth:`associate`).
    """

    def __init__(self, f, x0, P0, t_last, t, cand, qfix, t_ref, free_cols, lin_fn, wstat=None, wnoise=None,
                 reach_guess=None):
        self.f = f
        self.wstat = f._wstat if wstat is None else wstat
        self.wnoise = f._wnoise if wnoise is None else wnoise
        self.n = f.layout.n
        self.x0, self.P0, self.t_last = x0, P0, float(t_last)
        self.t = t
        self.c = cand
        self.qfix, self.t_ref, self.free_cols = qfix, t_ref, free_cols
        self.lin_fn = lin_fn
        self.qdiag = f._qdiag
        self.c = cand = dict(cand)
        N, K = cand["cid"].shape
        self.N, self.K = N, K
        self.lin_x = np.broadcast_to(x0, (N, self.n)).copy()
        self.r = np.zeros((N, K))
        self.J = np.zeros((N, K, self.n))
        # linearise the nearest candidate of each pulse, then keep only the candidates that can enter its window:
        # |predicted - t| within 1.2 max(window_min, 6 sqrt(S0)) + 5 sqrt(S0) (S0 under the set's first prior,
        # which only shrinks within a set; 5 sqrt(S0) bounds how far the prediction moves meanwhile). A pulse
        # left without a candidate (a quarter of them: clutter far from every transit) fails every round's
        # window as it would with its nearest one: noise, its first association empty
        # (``reach_guess``, e.g. the previous set's largest reach: the other candidates within it are linearised
        # in the same call as the nearest ones, and only those beyond it that the reach keeps in a second)
        ar = np.arange(N)
        k0 = cand["k0"]
        near = cand["valid"][ar, k0]
        rows = np.flatnonzero(near)
        gap = np.abs(cand["tpred"] - t[:, None])
        done = np.zeros((N, K), dtype=bool)
        self.reach_max = 0.0
        if rows.size:
            pi, pk = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
            if reach_guess is not None:
                early = cand["valid"] & (gap <= reach_guess)
                early[ar, k0] = False
                pi, pk = np.nonzero(early)
            ri, rk = np.concatenate([rows, pi]), np.concatenate([k0[rows], pk])
            r0, J0 = self._linearise_pairs(ri, rk, x0)                  # every lin_x is x0 here
            self.r[ri, rk], self.J[ri, rk] = r0, J0
            done[ri, rk] = True
            J0 = J0[:rows.size]
            # J (P0 + diag(q) dt) J^T
            S0 = np.sum((J0 @ P0) * J0, axis=1) + (J0 * J0) @ self.qdiag * np.abs(t[rows] - t_last) + f.R
            w0 = np.maximum(f.settings.window_min_s, 6.0 * np.sqrt(S0))
            reach = np.zeros(N)
            reach[rows] = 1.2 * w0 + 5.0 * np.sqrt(S0)
            self.reach_max = float(reach.max())
            cand["valid"] = cand["valid"] & (gap <= reach[:, None])
        else:
            cand["valid"] = cand["valid"] & False
        i, k = np.nonzero(cand["valid"] & ~done)
        if i.size:
            self.r[i, k], self.J[i, k] = self._linearise_pairs(i, k, x0)
        self.lw = None
        if getattr(f.settings, "width_test", False) and cand.get("width") is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                wd = cand["width"]
                self.lw = np.where(wd > 0, np.log(np.where(wd > 0, wd, 1.0)), np.nan)
        self.win_group = np.zeros(0, dtype=np.int64)
        self._wcache = None
        self._ccache = None
        self._base_v = None
        # the valid (pulse, candidate) pairs, in pulse order: the decisions are computed on these only
        # (~1.2 per pulse of the K examined)
        self.pr, self.pk = np.nonzero(cand["valid"])
        self.has_pair = cand["valid"].any(axis=1)
        self.pid = np.full((N, K), -1, dtype=np.int64)
        self.pid[self.pr, self.pk] = np.arange(self.pr.size)
        self.k0p = np.maximum(self.pid[ar, k0], 0)
        self.cid_v = cand["cid"][self.pr, self.pk]
        self.logp_v = cand["logp"][self.pr, self.pk]
        self.group_v = cand["group"][self.pr, self.pk]
        self.lw_v = None if self.lw is None else self.lw[self.pr]
        self._sync_pairs()

    def _sync_pairs(self, v=None):
        """The per-pair copies (residual, gradient, linearisation point, gradient products) of every valid pair,
        or of the pairs ``v`` only."""
        if v is None:
            V, n = self.pr.size, self.n
            self.r_v, self.J_v, self.lin_v = np.empty(V), np.empty((V, n)), np.empty((V, n))
            self.JJ_v, self.JJq_v = np.empty((V, n * n)), np.empty(V)
            v = slice(None)
        i, k = self.pr[v], self.pk[v]
        self.r_v[v] = self.r[i, k]
        J = self.J[i, k]
        self.J_v[v] = J
        self.lin_v[v] = self.lin_x[i]
        self.JJ_v[v] = outer_flat(J)
        self.JJq_v[v] = (J * J) @ self.qdiag

    def _linearise_pairs(self, rows, ks, at=None):
        """Residual and gradient of candidates ``(rows, ks)`` at the rows' linearisation points (or at the
        one state ``at``, the same for every row: the axis and slit trigonometry is then done once)."""
        if at is not None and "src_dirs" in self.c:
            # one state: the axis terms once per source
            return self.lin_fn(self.n, self.free_cols, self.qfix, at, self.t[rows] - self.t_ref, self.c["src_dirs"],
                               self.c["slit"][rows, ks], source=self.c["src"][rows, ks])
        x = self.lin_x[rows] if at is None else at
        return self.lin_fn(self.n, self.free_cols, self.qfix, x, self.t[rows] - self.t_ref,
                           self.c["dirs"][rows, ks], self.c["slit"][rows, ks])

    def relinearise(self, rows):
        """Re-linearise the valid candidates of ``rows`` at their current ``lin_x``."""
        sub = np.zeros(self.N, dtype=bool)
        sub[rows] = True
        i, k = np.nonzero(self.c["valid"] & sub[:, None])
        if i.size:
            self.r[i, k], self.J[i, k] = self._linearise_pairs(i, k)
            self._sync_pairs(self.pid[i, k])

    # ------------------------------------------------------------------
    def decide(self, xp, Pp, ncl_before, first_win, limit, wl, start=0, prev=None):
        """The best gated candidate of every pulse under the priors ``(xp, Pp)`` (per pulse): window, gate,
        score (with the width log-likelihood ratio ``wl``, per valid pair), transits used before
        (``first_win[cid] < limit``; ``first_win=None``: none), the clutter likelihood-ratio test with the
        clutter counts ``ncl_before`` and the rarely-detected-source posterior test (:meth:`sq.Filter._associate`). Returns ``(valid, kb,
        cid, score, y, S, nis_limit)``. With ``prev`` (an earlier call's return) only the pulses from ``start``
        on are decided, the earlier ones copied from ``prev``: the caller guarantees that their inputs (prior,
        clutter count, width ratio, linearisation) are those of that call."""
        f, c = self.f, self.c
        s = f.settings
        N = self.N
        s0 = int(start) if prev is not None else 0
        p0 = int(np.searchsorted(self.pr, s0)) if s0 else 0
        ar = np.arange(s0, N)
        n_rows = N - s0
        pr, J = self.pr[p0:], self.J_v[p0:]
        y = self.r_v[p0:] + np.einsum("vn,vn->v", J, xp[pr] - self.lin_v[p0:])
        if isinstance(Pp, PriorCov) and Pp.Ps.shape[0] == 1:
            # one covariance for every pulse (the set's first state): J P0 J^T + (J * J) q dt, no per-pair gather
            S = np.sum((J @ Pp.Ps[0]) * J, axis=1) + self.JJq_v[p0:] * Pp.dt[pr] + f.R
        elif isinstance(Pp, PriorCov):
            S = Pp.quadratic(pr, self.JJ_v[p0:], self.JJq_v[p0:]) + f.R
        else:
            S = np.einsum("vj,vj->v", np.einsum("vi,vij->vj", J, Pp[pr]), J) + f.R
        V = S.size
        if V:
            w = np.maximum(s.window_min_s, 6.0 * np.sqrt(S[np.minimum(np.maximum(self.k0p[s0:] - p0, 0), V - 1)]))
        else:
            w = np.full(n_rows, s.window_min_s)
        nis = y * y / S
        ok = (np.abs(y) <= w[pr - s0]) & (nis <= f.gate)
        if first_win is not None:
            ok &= ~(first_win[self.cid_v[p0:]] < limit[pr])
        score = -0.5 * nis - 0.5 * np.log(S) + self.logp_v[p0:] + wl[p0:]
        dense = np.full((n_rows, self.K), -np.inf)
        dense[pr - s0, self.pk[p0:]] = np.where(ok, np.maximum(score, -1e300), -np.inf)
        kb = np.argmax(dense, axis=1)
        bp = self.pid[ar, kb]
        at = bp >= 0
        if V:
            bp = np.minimum(np.maximum(bp - p0, 0), V - 1)
            has = at & ok[bp]
            sb, Sb, nb, yb = score[bp], S[bp], nis[bp], y[bp]
        else:
            has = np.zeros(n_rows, dtype=bool)
            sb, Sb, nb, yb = np.zeros(n_rows), np.full(n_rows, f.R), np.zeros(n_rows), np.zeros(n_rows)
        nis_limit = np.full(n_rows, f.gate)
        if s.clutter_test:
            test = Sb < 4.0 * f.R
            rate = (ncl_before[s0:] + 1.0) / np.maximum(self.t[s0:] - f._t_first, 1.0)
            with np.errstate(invalid="ignore"):
                rest = sb + 0.5 * nb - f._log_2pi - np.log(rate)
                has &= ~(test & (rest - 0.5 * nb <= 0.0))
                nis_limit = np.where(test, np.minimum(f.gate, 2.0 * rest), nis_limit)
                msp = getattr(s, "min_source_posterior", None)
                if msp is not None:
                    p_d = np.exp(c["logp"][ar, kb])
                    q = rate * 2.0 * np.sqrt(np.maximum(nis_limit, 0.0) * Sb)
                    has &= ~(test & (p_d < 1.0) & (p_d < msp * (p_d + (1.0 - p_d) * q)))
        out = (has, kb, c["cid"][ar, kb], sb, yb, Sb, nis_limit)
        if s0:
            out = tuple(np.concatenate([u[:s0], v]) for u, v in zip(prev, out))
        return out

    def width_ratio(self, limit, W, first_clutter, start=0, prev=None):
        """``log f_source(w) - log f_clutter(w)`` (:meth:`sq.Filter.width_log_ratio`) of every pulse's
        candidates (per valid pair), with the source models from the associations before pulse ``limit`` and
        the clutter model from the pulses before it whose first association found nothing (``first_clutter``),
        each on top of the filter's models from earlier sets; zeros without the width test. With ``prev`` (an
        earlier return) the pairs of the pulses before ``start`` are copied from it (the caller guarantees
        the same associations and first-association results before them)."""
        if self.lw is None:
            return np.zeros(self.pr.size)
        p0 = int(np.searchsorted(self.pr, start)) if prev is not None and start > 0 else 0
        g = self.group_v[p0:]                                  # source * 3 + slit - 1 of the valid pairs
        big = self.N + 2
        if self._base_v is None:
            ws = self.wstat.reshape(-1, 3)
            n0, m0, M0 = ws[:, 0], ws[:, 1], ws[:, 2]
            base = np.stack([n0, n0 * m0, M0 + n0 * m0 * m0], axis=1)       # (G, 3): n, sum, sum of squares
            self._base_v = base[self.group_v]                               # the filter's models (fixed in a pass)
            self._n_groups = base.shape[0]
        lim_v = limit[self.pr[p0:]]
        if W.size == 0:
            st = self._base_v[p0:]
        else:
            ck = (W.tobytes(), self.win_group.tobytes())
            if self._wcache is None or self._wcache[0] != ck:
                # source models: per group, cumulative sums over the winners in pulse order
                lw_w = self.lw[W]
                okw = np.isfinite(lw_w)
                gw = self.win_group[okw]
                # W is in pulse order: a stable sort by group alone orders by (group, pulse) (radix sort on int16)
                order = np.argsort(gw.astype(np.int16) if self._n_groups < 2 ** 15 else gw, kind="stable")
                keys = (gw * big + W[okw])[order]
                lw_s = lw_w[okw][order]
                vals = np.stack([np.ones(order.size), lw_s, lw_s * lw_s], axis=1)
                cum = np.concatenate([np.zeros((1, 3)), np.cumsum(vals, axis=0)])
                # the first winner of each pair's group: the winners of the groups before it
                start = np.concatenate([[0], np.cumsum(np.bincount(gw, minlength=self._n_groups))])
                lo = start[self.group_v]
                self._wcache = (ck, self._base_v - cum[lo], keys, cum)     # all pairs (outlives start)
            _, base_lo, keys, cum = self._wcache
            hi = np.searchsorted(keys, g * big + lim_v, side="left")
            st = base_lo[p0:] + cum[hi]                                     # (V, 3)
        ckc = first_clutter.tobytes()
        if self._ccache is None or self._ccache[0] != ckc:
            fin = np.isfinite(self.lw)
            lwc = np.where(first_clutter & fin, self.lw, 0.0)
            cnt = (first_clutter & fin).astype(float)
            self._ccache = (ckc, np.concatenate([np.zeros((1, 3)), np.cumsum(np.stack([cnt, lwc, lwc * lwc], axis=1),
                                                                               axis=0)]))
        cc = self._ccache[1]
        # clutter model: cumulative over the pulses before
        b0 = self.wnoise
        bst = np.array([b0[0], b0[0] * b0[1], b0[2] + b0[0] * b0[1] ** 2]) + cc[np.minimum(lim_v, self.N)]
        nmin = sq.Filter.WIDTH_MIN_N
        floor = sq.Filter.WIDTH_SD_FLOOR
        with np.errstate(invalid="ignore", divide="ignore"):
            na, nb_ = st[:, 0], bst[:, 0]
            ma, mb = st[:, 1] / na, bst[:, 1] / nb_
            sa = np.maximum(np.sqrt(np.maximum(st[:, 2] - na * ma * ma, 0.0) / (na - 1.0)), floor)
            sb = np.maximum(np.sqrt(np.maximum(bst[:, 2] - nb_ * mb * mb, 0.0) / (nb_ - 1.0)), floor)
            lw = self.lw_v[p0:]
            za, zb = (lw - ma) / sa, (lw - mb) / sb
            r = -0.5 * za * za - np.log(sa) + 0.5 * zb * zb + np.log(sb)
        use = (na >= nmin) & (nb_ >= nmin) & np.isfinite(lw)
        out = np.where(use, r, 0.0)
        return np.concatenate([prev[:p0], out]) if p0 else out

    def associate(self, W, res, deadline, ncl_before, n_c, first_clutter):
        """Associations of every pulse given the previous iteration's winners ``W`` (their filter output
        ``res`` and gate deadlines): the per-pulse filter's rules -- a pulse inside the gate of the last
        association, still held, is first compared under the prior without it (same transit: the better
        pulse wins; nothing: noise; another transit: the held one commits and the pulse is associated
        under the prior with it); transits committed before are used; one pulse per transit.
        Returns ``(valid, kb, cid, score, y, S, nis_limit, first_clutter)``."""
        N = self.N
        ar = np.arange(N)
        m1 = np.searchsorted(W, ar, side="left") - 1             # last winner strictly before each pulse
        xs = np.concatenate([self.x0[None], res["x_post"]])
        Ps = np.concatenate([self.P0[None], res["P_post"]])
        ts = np.concatenate([[self.t_last], self.t[W]])
        eye = np.eye(self.n)[None]
        q = self.qdiag[None, :, None] * eye

        def prior(m):
            return xs[m + 1], Ps[m + 1] + q * np.abs(self.t - ts[m + 1])[:, None, None]

        first_win = np.full(max(n_c, 1), N + 1, dtype=np.int64)
        cid_w = res.get("cid", np.zeros(0, dtype=np.int64))
        first_win[cid_w] = W
        self.win_group = res.get("group", np.zeros(0, dtype=np.int64))
        wl1 = self.width_ratio(ar, W, first_clutter)
        d1 = self.decide(*prior(m1), ncl_before, first_win, ar, wl1)
        if W.size == 0:
            return d1 + (~d1[0],)
        has_j = m1 >= 0
        j = np.where(has_j, W[np.maximum(m1, 0)], -1)
        cj = np.where(has_j, cid_w[np.maximum(m1, 0)], -1)
        candp = has_j & (self.t <= deadline[np.maximum(m1, 0)])
        lim0 = np.where(has_j, j, ar)
        wl0 = self.width_ratio(lim0, W, first_clutter) if self.lw is not None else wl1
        d0 = self.decide(*prior(np.maximum(m1 - 1, -1)), ncl_before, first_win, lim0, wl0)
        v0, c0 = d0[0], d0[2]
        flag = candp & v0 & (c0 != cj)
        cf = np.cumsum(flag)
        pend = candp & ((cf - flag) - cf[np.maximum(j, 0)] == 0)
        use0 = pend & (~v0 | (c0 == cj))
        out = tuple(np.where(use0, u, v) for u, v in zip(d0, d1))
        return out + (~np.where(pend, v0, d1[0]),)

    @staticmethod
    def winners(valid, cid, score):
        """One pulse per transit: the best score (ties: the earlier pulse)."""
        win = np.zeros(valid.size, dtype=bool)
        i = np.flatnonzero(valid)
        if i.size:
            cb, sc = cid[i], score[i]
            best = np.full(int(cb.max()) + 1, -np.inf)
            np.maximum.at(best, cb, sc)
            top = sc == best[cb]                                  # the best score of its transit (ties: all)
            first = np.full(best.size, valid.size)
            np.minimum.at(first, cb[top], i[top])                 # the earliest of them
            win[first[first < valid.size]] = True
        return win

    def filter(self, win, kb, ukf_priors=None, prev=None, start=0):
        """Priors and posteriors at each associated pulse (:func:`kalman_over`); innovations, ``S``; UKF NIS.
        With ``prev`` (an earlier return) the updates before pulse ``start`` are copied from it and the
        recursion continues from its posterior there: the caller guarantees that they are the same
        associations with the same measurement rows (EKF)."""
        f = self.f
        n = self.n
        idx_all = np.flatnonzero(win)
        A = idx_all.size
        out = {"idx": idx_all}
        if A == 0:
            out.update(x_post=np.zeros((0, n)), P_post=np.zeros((0, n, n)), x_prior=np.zeros((0, n)),
                       P_prior=np.zeros((0, n, n)), y=np.zeros(0), S=np.zeros(0), ok=np.zeros(0, dtype=bool),
                       dx_post=np.zeros((0, n)), P_all=self.P0[None])
            return out
        x0 = self.x0
        a = 0
        if prev is not None and start > 0 and ukf_priors is None:
            a = min(int(np.searchsorted(idx_all, start)), prev["idx"].size)
            if a and not np.array_equal(prev["idx"][:a], idx_all[:a]):
                a = 0
        if a:
            P0, dx0, t_last = prev["P_post"][a - 1], prev["dx_post"][a - 1], self.t[idx_all[a - 1]]
        else:
            P0, dx0, t_last = self.P0, np.zeros(n), self.t_last
        idx = idx_all[a:]
        keys = ("x_post", "P_post", "y", "S", "ok", "dx_post")
        if idx.size == 0:
            out.update({k: prev[k][:a] for k in keys}, P_all=prev["P_all"][:a + 1])
            return out
        m = idx.size
        tj = self.t[idx]
        dt = np.diff(np.concatenate([[t_last], tj]))
        H = self.J[idx, kb[idx]]                                           # (m, n): d residual / dx
        # measurement (EKF): r0 + H (x - lin) = noise  ->  H dx = H (lin - x0) - r0, dx = x - x0
        z = np.einsum("an,an->a", H, self.lin_x[idx] - x0) - self.r[idx, kb[idx]]
        Reff = np.full(m, f.R)
        nis_u = None
        if ukf_priors is not None:
            H, z, Reff, y_u, S_u = self._ukf_linearisation(idx, kb, *ukf_priors)
            nis_u = y_u * y_u / S_u
        _, _, dx_post, P_post, nu, S_kf = kalman_over(P0, self.qdiag, H, z, Reff, np.abs(dt), dx0, priors=False)
        x_post = x0 + dx_post
        if ukf_priors is None:
            # the innovation of z = H dx + v is -(r + H (x_prior - lin)): the pulse time minus the prediction
            y, S = -nu, S_kf
        else:
            y, S = y_u, S_u
        new = dict(x_post=x_post, y=y, S=S, ok=np.ones(m, dtype=bool) if nis_u is None else nis_u <= f.gate,
                   dx_post=dx_post)
        if a:
            new = {k: np.concatenate([prev[k][:a], v]) for k, v in new.items()}
        # the covariances with the set's initial one first (the priors' source, :meth:`priors`), one copy
        P_all = np.concatenate([prev["P_all"][:a + 1] if a else self.P0[None], P_post])
        out.update(new, P_all=P_all, P_post=P_all[1:])
        return out

    def with_priors(self, res):
        """``res`` (a :meth:`filter` return) with the priors at its updates, ``x_prior`` and ``P_prior``
        (:func:`priors_of`; computed once for the final associations, not every round)."""
        idx = res["idx"]
        if idx.size == 0:
            res.setdefault("x_prior", np.zeros((0, self.n)))
            res.setdefault("P_prior", np.zeros((0, self.n, self.n)))
            return res
        dt = np.abs(np.diff(np.concatenate([[self.t_last], self.t[idx]])))
        res["x_prior"], res["P_prior"] = priors_of(self.x0, self.P0, res["x_post"], res["P_post"], self.qdiag, dt)
        return res

    def priors(self, res):
        """The per-pulse filter's prior at every pulse: the posterior of the last associated pulse before
        it (or the set's initial state) plus ``Q dt``."""
        idx = res["idx"]
        m = np.searchsorted(idx, np.arange(self.N), side="left") - 1       # last association strictly before
        xs = np.concatenate([self.x0[None], res["x_post"]])
        Ps = res["P_all"] if "P_all" in res else np.concatenate([self.P0[None], res["P_post"]])
        ts = np.concatenate([[self.t_last], self.t[idx]])
        dt = self.t - ts[m + 1]
        return xs[m + 1], PriorCov(Ps, m + 1, np.abs(dt), self.qdiag)

    def _ukf_linearisation(self, idx, kb, xp, Pp):
        """filterpy's sigma points (Merwe weights) of each associated pulse's prior through the full
        residual: innovation ``y``, ``S``, and the equivalent linear measurement ``(H, z, R_eff)``."""
        f = self.f
        n = self.n
        L = f.layout
        Wm, Wc = f.points.Wm, f.points.Wc
        P = Pp[idx]
        x = xp[idx]
        Lo = cholesky_lower(f._lambda_n * P)
        U = np.swapaxes(Lo, 1, 2)                                  # rows: sigma offsets
        sig = np.concatenate([x[:, None, :], x[:, None, :] + U, x[:, None, :] - U], axis=1)   # (A, 2n+1, n)
        q = [None] * 9
        for i in range(9):
            q[i] = self.qfix[i]
        for j, col in enumerate(self.free_cols):
            q[col] = sig[:, :, j]
        d = self.c["dirs"][idx, kb[idx]][:, None, :]
        sl = self.c["slit"][idx, kb[idx]][:, None]
        zs = -sq.transit_residual(np, q, (self.t[idx] - self.t_ref)[:, None], d, sl)   # (A, 2n+1)
        zp = zs @ Wm
        dz = zs - zp[:, None]
        S = (dz * dz) @ Wc + f.R
        # statistical linearisation H = Pxz^T P^-1, R_eff = S - H P H^T. The sigma offsets are the columns of
        # Lo (Lo Lo^T = lambda_n P) and Wc[1 + j] = Wc[1 + n + j], so Pxz = Lo v with v_j = Wc (dz_j+ - dz_j-),
        # P^-1 Pxz = lambda_n Lo^-T v (one back-substitution) and H P H^T = lambda_n |v|^2
        v = Wc[1:n + 1] * (dz[:, 1:n + 1] - dz[:, n + 1:])
        h = np.zeros_like(v)
        for i in range(n - 1, -1, -1):
            h[:, i] = (v[:, i] - np.sum(Lo[:, i + 1:, i] * h[:, i + 1:], axis=1)) / Lo[:, i, i]
        Hm = -f._lambda_n * h                                            # d residual / dx (sign of the EKF's J)
        Reff = S - f._lambda_n * np.sum(v * v, axis=1)
        y = -zp
        # innovation y = z - H dx_prior  ->  z = y + H (x_prior - x0) in the EKF's convention r + H dx = noise
        z = -y + np.einsum("an,an->a", Hm, x - self.x0)
        return Hm, z, np.maximum(Reff, 1e-6 * f.R), y, S


# ------------------------------------------------------------------ update records
class LazyUpdates(list):
    """The filter's :class:`sq.Update` records, created in bulk from the engine's per-set arrays the first time
    they are read (``len`` does not need them): an ordinary list afterwards."""

    _pending = ()
    _n_pending = 0

    def __init__(self, items=()):
        super().__init__(items)
        self._pending = []
        self._n_pending = 0

    def add(self, names, set_id, k_base, t, row, source, slit, innovation, S, nis, nis_limit):
        if not isinstance(self._pending, list):
            self._pending = []
        self._pending.append((names, set_id, k_base, t, row, source, slit, innovation, S, nis, nis_limit))
        self._n_pending += t.size

    def _fill(self):
        if not self._pending:
            return
        pending, self._pending, self._n_pending = self._pending, [], 0
        Update = sq.Update
        for names, set_id, k_base, t, row, source, slit, y, S, nis, lim in pending:
            nm = [names[i] for i in source.tolist()]
            list.extend(self, [Update(t=a, row=r, set_id=set_id, source=n_, slit=l_, innovation_s=y_, S_s2=S_, nis=v,
                                      k=k_base + j, nis_limit=lm)
                               for j, (a, r, n_, l_, y_, S_, v, lm) in
                               enumerate(zip(t.tolist(), row.tolist(), nm, slit.tolist(), y.tolist(), S.tolist(),
                                             nis.tolist(), lim.tolist()))])

    def __len__(self):
        return list.__len__(self) + self._n_pending

    def __bool__(self):
        return len(self) > 0


def _lazy(name):
    def method(self, *args, **kwargs):
        self._fill()
        return getattr(list, name)(self, *args, **kwargs)
    method.__name__ = name
    return method


class LazyRows(list):
    """A list of per-update arrays (the filter's raw history: ``x_prior[k]``, ``P_prior[k]``, ...) whose entries
    from the engine's per-set stacks are split into rows the first time they are read (``len`` does not need
    them; :func:`_history` reads the stacks): an ordinary list afterwards."""

    _pending = ()
    _n_pending = 0

    def add(self, stack):
        if not isinstance(self._pending, list):
            self._pending = []
        self._pending.append(stack)
        self._n_pending += len(stack)

    def _fill(self):
        if not self._pending:
            return
        pending, self._pending, self._n_pending = self._pending, [], 0
        for stack in pending:
            list.extend(self, list(stack))

    def __len__(self):
        return list.__len__(self) + self._n_pending

    def __bool__(self):
        return len(self) > 0


def _head(rows, n0):
    """The first ``n0`` entries of a raw-history list, without splitting a :class:`LazyRows`' pending stacks."""
    if isinstance(rows, LazyRows) and list.__len__(rows) >= n0:
        return list.__getitem__(rows, slice(0, n0))
    return rows[:n0]


for _name in ("__getitem__", "__iter__", "__reversed__", "__contains__", "__eq__", "__ne__", "__repr__", "__add__",
              "__mul__", "__iadd__", "__setitem__", "__delitem__", "append", "extend", "insert", "pop", "remove",
              "index", "count", "copy", "sort", "reverse", "clear", "__reduce_ex__"):
    setattr(LazyUpdates, _name, _lazy(_name))
    setattr(LazyRows, _name, _lazy(_name))
LazyUpdates.__hash__ = None
LazyRows.__hash__ = None


# ------------------------------------------------------------------ driver
class _Run:
    """The scan engine over one tape: acquisition and divergence through a :class:`sq.Tracker`."""

    def __init__(self, tape, tracker: "sq.Tracker"):
        self.tape = tape
        self.tr = tracker
        self.t = np.asarray(tape.t, dtype=float)
        self.sid = np.asarray(tape.set_id, dtype=np.int64)
        self.is_pulse = np.asarray(tape.kind) == "pulse"
        n = self.t.size
        # contiguous runs of one data set
        brk = np.flatnonzero(np.diff(self.sid) != 0) + 1
        self.run_start = np.concatenate([[0], brk]).astype(int)
        self.run_end = np.concatenate([brk, [n]]).astype(int)
        self.dirs = None
        self.reach_guess = None             # the last set's largest candidate reach (SetPass)

    def run_of(self, i):
        j = int(np.searchsorted(self.run_start, i, side="right")) - 1
        return int(self.run_start[j]), int(self.run_end[j])

    def acquire(self, a: int, b: int) -> bool:
        """The tracker's acquisition on rows ``[a, b)`` (identification + batch), without its replay."""
        from spintrack.filters.io.tape import Tape

        tr, tape = self.tr, self.tape
        rows = np.arange(a, b)
        if rows.size == 0:
            return False
        sub = Tape(epoch=tape.epoch, metadata={"format": "spintrack-tape/1", "epoch": tape.epoch},
                   set_id=self.sid[rows].tolist(), t=self.t[rows].tolist(), kind=np.asarray(tape.kind)[rows].tolist(),
                   width=np.asarray(tape.width, dtype=float)[rows].tolist(), amplitude=np.full(rows.size, np.nan))
        result, info = (tr.initializer(sub, rows) if tr.initializer else (None, {"status": "no initializer"}))
        if result is None:
            tr._event(event="acquisition failed", t=float(self.t[a]), set=int(self.sid[a]),
                      reason=info.get("status", "?"))
            return False
        params, cov = result
        tr._start(params, cov, float(self.t[a]),
                  f"identification + batch of set {int(self.sid[a])} ({info.get('status')})",
                  info.get("sources"), info.get("counts"))
        self.dirs = None
        return True

    def directions(self, set_id):
        if self.dirs is None:
            f = self.tr.filter
            sdot = f.spin_rate_deg_s
            times = {int(s): self.tr.first_t[int(s)] + 12.5 * 360.0 / sdot for s in np.unique(self.sid)}
            self.dirs = set_directions(self.tr.sky, self.tr.segments[-1].keep, times)
        return self.dirs[int(set_id)]

    # ------------------------------------------------------------------
    def track(self, a: int, b: int) -> int | None:
        """Track rows ``[a, b)`` (one data set's run); returns the row of a divergence or None."""
        tr = self.tr
        f = tr.filter
        L = f.layout
        idx = np.flatnonzero(self.is_pulse[a:b]) + a
        if idx.size == 0:
            return None
        tp_all = self.t[idx]
        set_id = int(self.sid[a])
        if f._t_first is None:
            f._t_first = float(tp_all[0])
        f._rereference(float(tp_all[0]))
        t_ref = f.t_ref
        lin = f._lin_state()
        p = lin.params(L)
        dirs = self.directions(set_id)
        tau, src, slit = predict_candidates(tr.sensor, p, lin.chain, dirs, tp_all[0] - t_ref - 2 * NEAR_S,
                                            tp_all[-1] - t_ref + 2 * NEAR_S)
        f.n_refresh += 1
        tpred = tau + t_ref
        n_c = tpred.size
        K = K_CANDIDATES
        N = idx.size
        M = N
        cid = np.zeros((M, K), dtype=np.int64)
        valid = np.zeros((M, K), dtype=bool)
        k0 = np.zeros(M, dtype=np.int64)
        cand_dirs = np.zeros((M, K, 3))
        cand_slit = np.zeros((M, K))
        logp = np.zeros((M, K))
        if n_c:
            i0 = np.searchsorted(tpred, tp_all)
            c_ = i0[:, None] + np.arange(-(K // 2), K - K // 2)[None, :]
            inside = (c_ >= 0) & (c_ < n_c)
            c_ = np.minimum(np.maximum(c_, 0), n_c - 1)
            gap = np.abs(tpred[c_] - tp_all[:, None])
            cid[:N] = c_
            valid[:N] = inside & (gap <= NEAR_S)
            k0[:N] = np.argmin(np.where(inside, gap, np.inf), axis=1)
            cand_dirs[:N] = dirs[src[c_]]
            cand_slit[:N] = slit[c_] - 1
            logp[:N] = f.log_prior[src[c_], slit[c_] - 1]
        group = np.zeros((N, K), dtype=np.int64)
        if n_c:
            group = src[cid] * 3 + slit[cid] - 1
        cand = {"cid": cid[:N], "valid": valid[:N], "k0": k0[:N], "dirs": cand_dirs[:N], "slit": cand_slit[:N],
                "logp": logp[:N], "group": group, "width": np.asarray(self.tape.width, dtype=float)[idx],
                "tpred": tpred[cid] if n_c else np.zeros((N, K))}
        if n_c:
            cand["src"] = src[cid]
        per_source = {"src_dirs": dirs}                      # not per pulse: passed whole to every SetPass
        free_cols = tuple(sq.PARAM_ORDER.index(k) for k in L.free)
        qfix = np.array([float(lin.chain[sq.CHAIN.index(k)]) if k in sq.CHAIN else float(p[k]) for k in sq.PARAM_ORDER])
        ukf = f.settings.kind == "ukf"
        # the fixed point over the whole set; when it does not settle (a diffuse prior: every decision moves
        # the state), the prefix whose decisions no longer change is exact (a pulse's prior depends only on
        # the pulses before it): keep it and restart the set from there
        x, P, t_last, ncl = f.xr.copy(), f.Pr.copy(), float(f.t), float(f._n_clutter)
        wstat, wnoise = f._wstat.copy(), f._wnoise.copy()
        parts = []
        first_clutter_all = np.zeros(N, dtype=bool)
        win_all = np.zeros(N, dtype=bool)
        s0 = 0
        while s0 < N:
            rng = slice(s0, N)
            sub = {k: v[rng] for k, v in cand.items()}
            if n_c:
                sub.update(per_source)
            sp = SetPass(f, x, P, t_last, tp_all[rng], sub, qfix, t_ref, free_cols, linearise, wstat, wnoise,
                         reach_guess=self.reach_guess)
            self.reach_guess = sp.reach_max
            res, win, kb, first_clutter, settled, p_stable = self._one_pass(sp, ncl, ukf, n_c, group[rng], L)
            n_sub = N - s0
            if settled:
                end = n_sub
            else:
                # keep the stable prefix, less the gates still open at its end (2 ms)
                end = int(np.searchsorted(sp.t, sp.t[min(p_stable, n_sub - 1)] - 2e-3, side="left"))
                end = max(end, 1)
                self.restarts = getattr(self, "restarts", 0) + 1
            keep_w = res["idx"] < end
            all_w = bool(keep_w.all())
            part = {k: (v[keep_w] if not all_w and isinstance(v, np.ndarray) and v.shape[:1] == res["idx"].shape else v)
                    for k, v in res.items()}
            part["idx"] = part["idx"] + s0
            part["kb"] = kb[res["idx"][keep_w]]
            parts.append(part)
            win_all[s0:s0 + end] = win[:end]
            first_clutter_all[s0:s0 + end] = first_clutter[:end]
            ncl += float(np.sum(~win[:end]))
            if sp.lw is not None:
                kw = res["idx"][keep_w]
                _merge_widths(wstat.reshape(-1, 3), group[rng][kw, kb[kw]], sp.lw[kw])
                fc = np.flatnonzero(first_clutter[:end])
                _merge_widths(wnoise[None, :], np.zeros(fc.size, dtype=np.int64), sp.lw[fc])
            if keep_w.any():
                x, P, t_last = part["x_post"][-1], part["P_post"][-1], float(sp.t[res["idx"][keep_w][-1]])
            s0 += end
        cat = lambda k: parts[0][k] if len(parts) == 1 else np.concatenate([q_[k] for q_ in parts])  # noqa: E731
        idx_w = cat("idx")
        kbw = cat("kb")
        out = {"t": tp_all[idx_w], "row": idx[idx_w], "cid": cid[idx_w, kbw], "y": cat("y"), "S": cat("S"),
               "nis_limit": cat("nis_limit"), "x_prior": cat("x_prior"), "P_prior": cat("P_prior"),
               "x_post": cat("x_post"), "P_post": cat("P_post")}
        step_of = idx_w                                  # the pulse of each update
        cut, reason = self._divergence(f, step_of, out, tp_all, tpred, N)
        keep = np.arange(idx_w.size) if cut is None else np.flatnonzero(step_of <= cut)
        self._commit(f, out if cut is None else {k: v[keep] for k, v in out.items()}, set_id, t_ref, src, slit, tpred)
        if cut is None:
            f._wstat[...] = wstat
            f._wnoise[...] = wnoise
            f._n_clutter = int(round(ncl))
        else:
            last = cut + 1
            kept = idx_w[keep]
            lw = np.log(np.where(cand["width"] > 0, cand["width"], np.nan))
            if getattr(f.settings, "width_test", False):
                _merge_widths(f._wstat.reshape(-1, 3), group[kept, kbw[keep]], lw[kept])
                fc = np.flatnonzero(first_clutter_all[:last])
                _merge_widths(f._wnoise[None, :], np.zeros(fc.size, dtype=np.int64), lw[fc])
            f._n_clutter += int(np.sum(~win_all[:last]))
            tr._diverge(float(tp_all[min(cut, N - 1)]), reason)
            return int(idx[min(cut, N - 1)])
        return None

    def _one_pass(self, sp: "SetPass", ncl0: float, ukf: bool, n_c: int, group: np.ndarray, L):
        """Associations of a whole set from few passes, then a check (module docstring, step 4). First every
        pulse is associated under the prediction from the set's first state (its covariance propagated by
        ``Q dt``; after acquisition the state moves by much less than the gate within a set); the Kalman
        recursion over those associations gives each pulse's actual prior, under which every association is
        decided again (:meth:`SetPass.decide`: window, gate, score, clutter and rare-source tests; one pulse
        per transit, the best score); changed decisions are adopted and the recursion re-run, until at most
        :data:`ONE_PASS_SETTLED` of the pulses still change. Then an update whose decision does not hold
        under its final prior is dropped and the recursion re-run without it (until none fails), so no pulse
        that fails the gate, the window or the clutter test under its actual prior updates the state. When
        the decisions keep changing after :data:`ONE_PASS_ROUNDS` rounds (a diffuse prior: acquisition) the
        set falls back to the exact fixed point (:meth:`_fixed_point`). Same returns as
        :meth:`_fixed_point`."""
        f = sp.f
        N = sp.N
        ar = np.arange(N)
        rate0 = f.clutter_rate_hz(float(sp.t[0])) if f._t_first is not None else 30.0
        ncl_before = ncl0 + rate0 * (sp.t - sp.t[0])
        empty = np.zeros(0, dtype=np.int64)
        wl = sp.width_ratio(ar, empty, np.zeros(N, dtype=bool))
        no_use = None                                    # no transit is used before the set: no such test
        P_first = PriorCov(sp.P0[None], np.zeros(N, dtype=np.int64), np.abs(sp.t - sp.t_last), sp.qdiag)
        valid, kb, cb, sb, _, _, lim = sp.decide(np.broadcast_to(sp.x0, (N, sp.n)), P_first, ncl_before, no_use,
                                                 ar, wl)
        first_clutter = ~valid
        win = sp.winners(valid, cb, sb)
        drop = np.zeros(N, dtype=bool)
        ukf_priors = None
        settled = False
        # after the first round a pulse's decision can change only if an input of it changed: its prior (the
        # updates before it), clutter count, width ratio or linearisation. Each round re-runs the recursion
        # from the first update that differs from the previous round's and decides again from the first pulse
        # with a changed input; before it both are the previous round's (EKF: the UKF's rows follow every prior)
        prev_res = prev_in = prev_dec = prev_ncl = prev_wl = wl_in = None
        stale_first = N
        for it in range(ONE_PASS_ROUNDS + 8):
            w = win & ~drop
            start = 0
            if prev_in is not None and not ukf:
                nz = np.flatnonzero((w != prev_in[0]) | (w & (kb != prev_in[1])))
                start = min(int(nz[0]) if nz.size else N, stale_first)
            res = sp.filter(w, kb, ukf_priors, prev_res, start)
            prev_res, prev_in = res, (w, kb)
            if ukf_priors is not None and not np.all(res["ok"]):
                drop[res["idx"][~res["ok"]]] = True            # UKF NIS past the gate: no update
                w = win & ~drop
                res = sp.filter(w, kb, ukf_priors)
            xp, Pp = sp.priors(res)
            move = np.abs(xp - sp.lin_x) > L.tol[None, :]
            stale = np.flatnonzero(np.any(move, axis=1) & sp.has_pair)
            if stale.size:
                sp.lin_x[stale] = xp[stale]
                sp.relinearise(stale)
            stale_first = int(stale[0]) if stale.size else N
            if ukf:
                ukf_priors = (xp, Pp)
            ncl_before = ncl0 + np.concatenate([[0], np.cumsum(~w)[:-1]])
            if not settled:
                # the width models with the set's associations before each pulse (after settling, the few
                # changed associations leave them as they are)
                W = res["idx"]
                sp.win_group = group[W, kb[W]]
                ws = 0
                if wl_in is not None:
                    nz = np.flatnonzero((w != wl_in[0]) | (w & (kb != wl_in[1])) | (first_clutter != wl_in[2]))
                    ws = int(nz[0]) if nz.size else N
                wl = sp.width_ratio(ar, W, first_clutter, ws, None if wl_in is None else wl)
                wl_in = (w, kb, first_clutter)
            ds = 0
            if prev_dec is not None and not ukf:
                ds = min(start, stale_first)
                nz = np.flatnonzero(ncl_before != prev_ncl)
                if nz.size:
                    ds = min(ds, int(nz[0]))
                if wl is not prev_wl:
                    nz = np.flatnonzero(wl != prev_wl)
                    if nz.size:
                        ds = min(ds, int(sp.pr[nz[0]]))
            dec = sp.decide(xp, Pp, ncl_before, no_use, ar, wl, ds, prev_dec)
            prev_dec, prev_ncl, prev_wl = dec, ncl_before, wl
            v2, kb2, cb2, sb2, _, _, lim2 = dec
            if not settled:
                first_clutter = ~v2
                win2 = sp.winners(v2, cb2, sb2)
                changed = int(np.sum(np.where(win2, cb2, -1) != np.where(w, cb, -1)))
                first = it == 0
                win, kb, cb, lim = win2, kb2, cb2, lim2
                drop[:] = False
                if first and ukf:
                    continue                              # the UKF's rows need each pulse's prior first
                if changed <= ONE_PASS_SETTLED * N and not stale.size:
                    settled = True
                    if changed == 0:
                        break
                elif it + 1 >= ONE_PASS_ROUNDS:
                    self.fallbacks = getattr(self, "fallbacks", 0) + 1
                    return self._fixed_point(sp, ncl0, ukf, n_c, group, L)
                continue
            # settled: drop the updates whose decision fails under their final prior
            fail = w & ~(v2 & (kb2 == kb))
            lim = np.where(w, lim2, lim)
            if not fail.any() and not stale.size:
                break
            drop |= fail
        W = res["idx"]
        res["cid"] = cb[W]
        res["group"] = group[W, kb[W]]
        res["nis_limit"] = lim[W]
        self.dropped = getattr(self, "dropped", 0) + int(np.sum(win & ~w))
        sp.with_priors(res)
        return res, w, kb, first_clutter | (win & ~w), True, N

    @staticmethod
    def _fixed_point(sp: "SetPass", ncl0: float, ukf: bool, n_c: int, group: np.ndarray, L):
        """Iterate associations and filter to the per-pulse filter's fixed point. Returns ``(res, win, kb,
        first_clutter, settled, p_stable)``: the filter output, winners, their candidate, the pulses whose
        first association found nothing, whether it settled within :data:`MAX_ITERATIONS`, and otherwise
        the first pulse whose decision still changed in the last iteration."""
        f = sp.f
        N = sp.N
        # first guess of the clutter counts: the rate measured so far (refined by the iteration)
        rate0 = f.clutter_rate_hz(float(sp.t[0])) if f._t_first is not None else 30.0
        ncl_before = ncl0 + rate0 * (sp.t - sp.t[0])
        W = np.zeros(0, dtype=np.int64)
        res = sp.filter(np.zeros(N, dtype=bool), np.zeros(N, dtype=np.int64))
        res["cid"] = np.zeros(0, dtype=np.int64)
        res["group"] = np.zeros(0, dtype=np.int64)
        res["nis_limit"] = np.zeros(0)
        deadline = np.zeros(0)
        prev = None
        prev_dec = None
        reject = np.zeros(N, dtype=bool)
        ukf_priors = None
        stale = np.zeros(0, dtype=np.int64)
        first_clutter = np.zeros(N, dtype=bool)
        settled = False
        p_stable = 0
        for it in range(MAX_ITERATIONS):
            valid_, kb, cb, sb, yb, Sb, lim, first_clutter = sp.associate(W, res, deadline, ncl_before, n_c,
                                                                          first_clutter)
            win = sp.winners(valid_ & ~reject, cb, sb)
            dec = np.where(win, cb, -1)
            key = (win.tobytes(), kb[win].tobytes())
            if key == prev and not stale.size and (not ukf or it > 2):
                settled = True
                break
            if prev_dec is not None:
                ch = np.flatnonzero(dec != prev_dec)
                p_stable = int(ch[0]) if ch.size else N
            prev_dec = dec
            res = sp.filter(win, kb, ukf_priors)
            if ukf_priors is not None and not np.all(res["ok"]):
                reject[res["idx"][~res["ok"]]] = True       # UKF NIS past the gate: no update, clutter
                win &= ~reject
                res = sp.filter(win, kb, ukf_priors)
            W = res["idx"]
            res["cid"] = cb[W]
            res["group"] = group[W, kb[W]]
            res["nis_limit"] = lim[W]
            deadline = sp.t[W] - yb[W] + np.sqrt(f.gate * Sb[W])
            xp, Pp = sp.priors(res)
            if ukf:
                ukf_priors = (xp, Pp)
            ncl_before = ncl0 + np.concatenate([[0], np.cumsum(~win)[:-1]])
            # re-linearise the pulses whose prior moved from their linearisation point
            move = np.abs(xp - sp.lin_x) > L.tol[None, :]
            stale = np.flatnonzero(np.any(move, axis=1) & sp.has_pair)
            if stale.size:
                sp.lin_x[stale] = xp[stale]
                sp.relinearise(stale)
            prev = key
        sp.with_priors(res)
        return res, win, kb, first_clutter, settled, p_stable

    def _commit(self, f, out, set_id, t_ref, src, slit, tpred):
        """The updates into the :class:`sq.Filter` (history, Update records, used transits, state)."""
        m = out["t"].size
        if m == 0:
            return
        raw = f._raw
        k_base = len(raw["t"])
        ts, rows, cids, ys, Ss = out["t"], out["row"], out["cid"], out["y"], out["S"]
        nis = ys * ys / Ss
        raw["t"].extend(ts.tolist())
        raw["t_ref"].extend([t_ref] * m)
        for key in ("x_prior", "P_prior", "x_post", "P_post"):
            if not isinstance(raw[key], LazyRows):
                raw[key] = LazyRows(raw[key])
            raw[key].add(out[key])
        raw["tail"].extend([f.tail] * m)
        parts = f.__dict__.setdefault("_scan_parts", [])
        parts.append({"t": ts, "t_ref": np.full(m, t_ref), "x_prior": out["x_prior"], "P_prior": out["P_prior"],
                      "x_post": out["x_post"], "P_post": out["P_post"],
                      "tail": np.broadcast_to(f.tail, (m, f.tail.size)), "nis": nis})
        names = f.names
        srcs = src[cids]
        sls = slit[cids]
        if not isinstance(f.updates, LazyUpdates):
            f.updates = LazyUpdates(f.updates)
        f.updates.add(names, set_id, k_base, ts, rows, srcs, sls, ys, Ss, nis, out["nis_limit"])
        f._used_t.extend(tpred[cids].tolist())
        f._used_code.extend((src[cids] * 4 + slit[cids]).tolist())
        f.xr = np.array(out["x_post"][-1])
        f.Pr = np.array(out["P_post"][-1])
        f.t = float(out["t"][-1])
        f._hist = None
        if self.tr.on_update is not None:
            for u in f.updates[-m:]:
                self.tr.on_update(u, f)

    def _divergence(self, f, step_of, out, tp_all, tpred, N):
        """The first pulse (step) at which the tracker's divergence tests fire, or (None, None)."""
        tr = self.tr
        s = f.settings
        W = s.divergence_window
        first = []
        # the time the pulses last resumed after a gap in the data (> 0.5 s without a pulse), at each pulse
        prev_t = np.concatenate([[tr._last_pulse_t], tp_all[:-1]])
        resumed = np.maximum.accumulate(np.where(tp_all - prev_t > 0.5, tp_all, -np.inf))
        # windowed NIS, every 10 updates once W are in
        n0 = len(f.updates)
        nis = out["y"] ** 2 / out["S"]
        if step_of.size:
            allnis = np.concatenate([_scan_column(f, "nis")[-W:], nis]) if n0 else nis
            off = min(n0, W)
            counts = n0 + np.arange(1, step_of.size + 1)
            cs = np.concatenate([[0.0], np.cumsum(allnis)])
            sel = np.flatnonzero((counts >= W) & (counts % 10 == 0))
            e = off + sel + 1
            ms = (cs[e] - cs[e - W]) / W
            bad = np.flatnonzero(~((tr.nis_lo <= ms) & (ms <= tr.nis_hi)))
            if bad.size:
                j, m = sel[bad[0]], float(ms[bad[0]])
                first.append((int(step_of[j]), f"windowed NIS {m:.2f} outside [{tr.nis_lo:.2f}, "
                                               f"{tr.nis_hi:.2f}] over {W} updates"))
        # starvation: steps without an update
        period = 360.0 / f.spin_rate_deg_s
        last0 = float(_scan_column(f, "t")[-1]) if len(f.updates) else tr.segments[-1].start_t
        done = np.zeros(N, dtype=bool)
        done[step_of] = True
        upd_t = np.full(N, -np.inf)
        upd_t[step_of] = out["t"]
        last = np.maximum.accumulate(np.maximum(upd_t, last0))
        cand = np.flatnonzero(~done & (tp_all - last >= s.starve_scans * period))
        if cand.size:
            # the transits predicted since the last update while pulses were arriving: not those of a gap in the
            # data (> 0.5 s without a pulse, the rate check's rule; the tracker's transit table starts anew after
            # one), which no filter could have seen
            since = np.maximum(last[cand], resumed[cand] - 0.01)
            passed = np.searchsorted(tpred, tp_all[cand]) - np.searchsorted(tpred, since, side="right")
            hit = np.flatnonzero(passed >= 10)
            if hit.size:
                i = int(cand[hit[0]])
                first.append((i, f"no association for {tp_all[i] - last[i]:.2f} s while {int(passed[hit[0]])} "
                                 f"transits were predicted"))
        # association rate (needs the initialisation's detection counts)
        if f.detections_per_scan is not None:
            expected = f.detections_per_scan * f.spin_rate_deg_s / 360.0 * sq.RATE_WINDOW_S
            if expected >= 20:
                all_t = np.concatenate([_scan_column(f, "t"), out["t"]])
                # the updates are in time order (sets in order, pulses in order within a set); sort if not
                order_t = all_t if np.all(all_t[1:] >= all_t[:-1]) else np.sort(all_t)
                start_t = tr.segments[-1].start_t
                # the tracker's checks (once a second, after a gap of > 0.5 s the window restarts), vectorised
                since = np.maximum(resumed, tr._rate_since)
                # the pulses at which the tracker checks: the first at least 1 s after the last check
                nxt = _first_at_least(tp_all, tp_all, 1.0)
                i = int(_first_at_least(tp_all, np.array([tr._rate_checked]), 1.0)[0])
                at = []
                while i < N:
                    at.append(i)
                    i = int(nxt[i])
                at = np.array(at, dtype=np.int64)
                checked = tr._rate_checked
                fired = None
                if at.size:
                    tc = tp_all[at]
                    W_r = sq.RATE_WINDOW_S
                    n_upd = n0 + np.searchsorted(step_of, at, side="right")
                    n_win = n_upd - np.minimum(np.searchsorted(order_t, tc - W_r, side="left"), n_upd)
                    fire = ~((tc - start_t < 2 * W_r) | (tc - since[at] < W_r)) & (n_win < 0.25 * expected)
                    j = int(np.argmax(fire)) if fire.any() else at.size - 1
                    checked = float(tc[j])
                    if fire.any():
                        fired = int(at[j])
                        first.append((fired, f"{int(n_win[j])} associations over {W_r:.0f} s where "
                                              f"{expected:.0f} were expected"))
                end = N - 1 if fired is None else fired
                tr._last_pulse_t, tr._rate_since, tr._rate_checked = float(tp_all[end]), float(since[end]), checked
        if not first:
            return None, None
        return min(first)


def _first_at_least(t: np.ndarray, after: np.ndarray, gap: float) -> np.ndarray:
    """For each time of ``after``, the index of the first of the sorted times ``t`` with ``t - after >= gap``
    (``t.size`` if none), decided on the difference as the tracker does (not on ``after + gap``)."""
    k = np.searchsorted(t, after + gap, side="left")
    n = t.size
    while True:                                   # rounding: a - b >= gap and a < b + gap can disagree
        back = (k > 0) & (t[np.maximum(k - 1, 0)] - after >= gap)
        fwd = (k < n) & (t[np.minimum(k, n - 1)] - after < gap)
        if not (back.any() or fwd.any()):
            return k
        k = k - back + fwd


def _merge_widths(stats: np.ndarray, groups: np.ndarray, log_widths: np.ndarray) -> None:
    """Add log widths to Welford statistics ``(n, mean, M2)`` per group in place (Chan's merge,
    vectorised over the groups)."""
    ok = np.isfinite(log_widths)
    groups, x = groups[ok], log_widths[ok]
    if groups.size == 0:
        return
    G = stats.shape[0]
    n_b = np.bincount(groups, minlength=G).astype(float)
    s1 = np.bincount(groups, weights=x, minlength=G)
    has = n_b > 0
    m_b = np.where(has, s1 / np.where(has, n_b, 1.0), 0.0)
    M_b = np.bincount(groups, weights=(x - m_b[groups]) ** 2, minlength=G)
    n_a, m_a, M_a = stats[:, 0], stats[:, 1], stats[:, 2]
    n = n_a + n_b
    d = m_b - m_a
    nn = np.where(has, n, 1.0)
    new = np.stack([n, m_a + d * n_b / nn, M_a + M_b + d * d * n_a * n_b / nn], axis=1)
    stats[has] = new[has]


def _scan_column(f, key: str) -> np.ndarray:
    """A column (``t`` or ``nis``) of the filter's updates, from the scan engine's arrays when they hold all
    of them, else from the Update records."""
    parts = f.__dict__.get("_scan_parts")
    if parts and sum(p["t"].size for p in parts) == len(f.updates):
        return np.concatenate([p[key] for p in parts])
    return np.array([getattr(u, key) for u in f.updates], dtype=float)


def _history(f) -> None:
    """:attr:`sq.Filter.history` from the scan engine's arrays (the same conversion, without the per-update
    lists; priors, posteriors and chains as ``(K, ...)`` arrays, which index, iterate and convert as the
    lists do): stored as the filter's cached history when the arrays hold every update."""
    parts = f.__dict__.get("_scan_parts")
    raw = f._raw
    K = len(raw["t"])
    if not parts:
        return
    n0 = K - sum(p["t"].size for p in parts)
    if n0 < 1:
        return
    L = f.layout
    col = {k: np.concatenate([np.asarray(_head(raw[k], n0), dtype=float).reshape((n0,) + np.shape(p0[k])[1:])]
                             + [p[k] for p in parts]) for p0 in parts[:1]
           for k in ("t", "t_ref", "x_prior", "P_prior", "x_post", "P_post", "tail")}
    t = col["t"]
    tau = t - col["t_ref"]
    nc = L.nc
    # the Taylor transition about each update time: term a becomes sum_b tau^(b-a) / (b-a)! term b
    coef = [np.ones(K), tau, tau * tau / 2.0, tau ** 3 / 6.0]
    ic = [int(i) for i in L.i_chain]

    def shift(A, idx, axis):
        out_ = A.copy()
        at = (lambda i: (slice(None), i)) if axis == 1 else (lambda i: (slice(None), slice(None), i))  # noqa: E731
        for i, ia in enumerate(idx):
            acc = A[at(ia)].copy()
            for j in range(i + 1, len(idx)):
                acc += coef[j - i].reshape((K,) + (1,) * (acc.ndim - 1)) * A[at(idx[j])]
            out_[at(ia)] = acc
        return out_

    out = {"t": t.tolist()}
    tails = col["tail"].reshape(K, 4 - nc)
    for key in ("prior", "post"):
        x = col["x_" + key]
        P = col["P_" + key]
        # T = identity but the chain block: only the chain rows and columns change (in place on the concatenated
        # copy, rows then columns, ascending: each row or column added is still the original), then the
        # symmetrisation 0.5 (Ps + Ps^T) of Filter.history
        Ps = P
        if nc:
            xs = shift(x, ic, 1)
            for i, ia in enumerate(ic):
                for j in range(i + 1, len(ic)):
                    Ps[:, ia, :] += coef[j - i][:, None] * Ps[:, ic[j], :]
            for i, ia in enumerate(ic):
                for j in range(i + 1, len(ic)):
                    Ps[:, :, ia] += coef[j - i][:, None] * Ps[:, :, ic[j]]
        else:
            xs = x.copy()
        Ps = 0.5 * (Ps + np.transpose(Ps, (0, 2, 1)))
        if key == "post":
            chain = shift(np.concatenate([x[:, ic], tails], axis=1), [0, 1, 2, 3], 1)
            chain[:, 0] %= 360.0
            out["chain"] = chain
        if L.i_s is not None:
            xs[:, L.i_s] %= 360.0
        out["x_" + key] = xs
        out["P_" + key] = Ps
    f._hist = out


def scan_supported(settings: "sq.FilterSettings") -> bool:
    """Whether the batched engine implements these settings (else :func:`track_tape_scan` falls back to
    the per-pulse engine): look-ahead association, no spin-acceleration process noise."""
    return settings.lookahead and settings.process.spin_accel_per_sqrt_s == 0.0


def track_tape_scan(tape, config, free: Sequence[str], settings: "sq.FilterSettings | None" = None,
                    initializer=None, initial=None, inflate: float = 100.0, smooth: bool = False, rotation=None,
                    on_update=None, on_event=None) -> "sq.TrackResult":
    """:func:`spintrack.filters.scanner.sequential.track_tape` with the compiled whole-tape engine (module docstring).
    ``on_update(Update, Filter)`` is called after each data set for its updates (the filter then holds
    the set's last state)."""
    settings = settings or sq.FilterSettings(sigma_us=config.sensor.transit_sigma_us)
    if not scan_supported(settings):
        return sq.track_tape(tape, config, free, settings, initializer=initializer, initial=initial,
                             inflate=inflate, smooth=smooth, rotation=rotation, on_update=on_update)
    if initializer is None and initial is None:
        initializer = sq.batch_initializer(config, free, rotation=rotation, frame=config.frame)
    tr = sq.Tracker(tape.epoch, config, free, settings, initializer=initializer, initial=initial, inflate=inflate,
                    rotation=rotation, on_update=on_update, on_event=on_event)
    run = _Run(tape, tr)
    kinds = np.asarray(tape.kind)
    tr.n_rows = int(kinds.size)
    tr.n_pulses = int(np.sum(kinds == "pulse"))
    tr.n_sun = int(np.sum(kinds == "sun"))
    for s, t in zip(run.sid[run.run_start].tolist(), run.t[run.run_start].tolist()):
        tr.first_t.setdefault(int(s), float(t))
    pos = 0
    n = run.t.size
    while pos < n:
        a, b = run.run_of(pos)
        if tr.filter is None:
            if initial is not None and not tr.segments:
                tr._start(initial[0], np.asarray(initial[1]), float(run.t[pos]), "a-priori")
            elif not run.acquire(pos, b):
                pos = b
                continue
        cut = run.track(pos, b)
        pos = b if cut is None else cut + 1
    for seg in tr.segments:
        seg.filter._history_builder = _history           # converted when the history is first read
    return sq.result_of(tr, smooth)
