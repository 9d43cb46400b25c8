"""The star scanner's measurement: a pulse time against the transit of a source across a slit.

The residual of a pulse at ``t_obs`` is the batch solver's ``r = g / (dg/dt)`` (one Newton step of the slit
constraint ``g = n_j . (R(s(t)) H(xi1, xi2) S)`` from the pulse time; seed 001, Chapter 3 I.A), so the predicted
transit time is ``t_obs - r``. :func:`transit_residual` is its scalar formula over the nine parameters of
:data:`PARAM_ORDER` (numpy or jax.numpy); its gradient comes in closed form (:func:`residual_gradient`,
:func:`linearise`: numpy; tests/test_scan_filter.py checks it against jax's forward-mode autodiff of the same
function, and tests/test_sequential.py against the batch solver's kernel).
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from spintrack.filters.scanner.state import CHAIN


PARAM_ORDER = ("xi1_deg", "xi2_deg") + CHAIN + ("gamma_deg", "sigma_deg", "epsilon_deg")


def parameter_vector(params: Mapping, chain: np.ndarray) -> np.ndarray:
    """The nine parameters of :data:`PARAM_ORDER` as an array: the azimuth terms from ``chain`` (four, about
    its reference time), the rest from ``params``."""
    return np.array([float(chain[CHAIN.index(k)]) if k in CHAIN else float(params[k]) for k in PARAM_ORDER])


def transit_residual(xp, q, tau_s, direction, slit_index):
    """The batch residual ``r = g / (dg/dt)`` (one Newton step from the pulse time, as
    :func:`spintrack.filters.estimation.residual_kernels._row_residual` with ``newton_steps=1``) as scalar formulas, for ``xp`` =
    numpy or jax.numpy, broadcasting over rows and parameter sets (e.g. sigma points).

    ``g = n_j . (R(s(t)) H(xi1, xi2) S)`` (Chapter 3 I.A; H, R and the slit normal n_j = second row
    of B(sigma, rho_j) as in :mod:`spintrack.models.frames`, rho_j = eps + (2 - j) Gamma for slits j = 1, 2, 3);
    ``q`` the nine parameters in :data:`PARAM_ORDER` (azimuth terms about the reference time, first
    axis), ``tau_s`` the pulse time relative to it, ``direction`` (..., 3) in S1, ``slit_index`` 0..2.
    The predicted transit time is ``t_obs - r`` (s)."""
    d = math.pi / 180.0
    x1, x2 = q[0] * d, q[1] * d
    c1, s1, c2, s2 = xp.cos(x1), xp.sin(x1), xp.cos(x2), xp.sin(x2)
    S1, S2, S3 = direction[..., 0], direction[..., 1], direction[..., 2]
    u1 = c2 * S1 + s1 * s2 * S2 - c1 * s2 * S3
    u2 = c1 * S2 + s1 * S3
    u3 = s2 * S1 - s1 * c2 * S2 + c1 * c2 * S3
    t = tau_s
    s = q[2] + q[3] * t + q[4] * t * t / 2.0 + q[5] * t * t * t / 6.0
    rate = q[3] + q[4] * t + q[5] * t * t / 2.0
    rho = (q[8] + (1.0 - slit_index) * q[6]) * d
    sg = q[7] * d
    sr = xp.sin(rho)
    n1, n2, n3 = -sr * xp.cos(sg), xp.cos(rho), sr * xp.sin(sg)
    cs, sn = xp.cos(s * d), xp.sin(s * d)
    a1, a2 = cs * u1 + sn * u2, -sn * u1 + cs * u2
    g = n1 * a1 + n2 * a2 + n3 * u3
    dg = (n1 * a2 - n2 * a1) * rate * d
    return g / dg


def residual_gradient(q, tau_s, direction, slit_index, columns=None, source=None):
    """:func:`transit_residual` and its gradient over the nine parameters of
    :data:`PARAM_ORDER`, in closed form (numpy, broadcasting over rows): ``(r (M,),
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
    :data:`PARAM_ORDER`)."""
    q = [qfix[i] for i in range(9)]
    for j, col in enumerate(free_cols):
        q[col] = x[..., j]
    return residual_gradient(q, tau, dirs, slit, free_cols, source)
