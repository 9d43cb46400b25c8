"""The Kalman pieces every filter here shares: the Joseph-form update and the RTS recursion."""
from __future__ import annotations

import numpy as np


def wrap180(x):
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def joseph_update(x, P, H, y, S, R, I=None):
    """Scalar Kalman update in Joseph form: ``K = P H^T / S``, ``x + K y``,
    ``(I - K H) P (I - K H)^T + K R K^T`` (symmetrised); keeps P symmetric
    positive definite under round-off."""
    K = (P @ H) / S
    A = (np.eye(P.shape[0]) if I is None else I) - np.outer(K, H)
    Pn = A @ P @ A.T + R * np.outer(K, K)
    return x + K * y, 0.5 * (Pn + Pn.T)


def rts_recursion(transition_of, x_prior, P_prior, x_post, P_post, angle_index=None, reduce_angle=False) -> dict:
    """The Rauch-Tung-Striebel fixed-interval recursion every filter here smooths with.

    ``transition_of(k)``: F from step k to k + 1. ``C_k = P[k] F_k^T P_prior[k+1]^-1``,
    ``x_s[k] = x[k] + C_k (x_s[k+1] - x_prior[k+1])``, ``P_s[k] = P[k] + C_k (P_s[k+1] - P_prior[k+1]) C_k^T``.
    ``angle_index``: a state entry in degrees whose differences are wrapped to (-180, 180]
    (``reduce_angle``: and whose smoothed value is reduced to [0, 360)). Returns ``{"x", "P"}``."""
    N = len(x_post)
    xs = [None] * N
    Ps = [None] * N
    xs[-1] = np.array(x_post[-1], dtype=float, copy=True)
    Ps[-1] = np.array(P_post[-1], dtype=float, copy=True)
    for k in range(N - 2, -1, -1):
        F = transition_of(k)
        Pk = P_post[k]
        Pp = P_prior[k + 1]
        C = np.linalg.solve(Pp.T, (Pk @ F.T).T).T
        d = xs[k + 1] - x_prior[k + 1]
        if angle_index is not None:
            d[angle_index] = wrap180(d[angle_index])
        xs[k] = x_post[k] + C @ d
        if angle_index is not None and reduce_angle:
            xs[k][angle_index] %= 360.0
        P = Pk + C @ (Ps[k + 1] - Pp) @ C.T
        Ps[k] = 0.5 * (P + P.T)
    return {"x": xs, "P": Ps}
