"""The Kalman recursion over known scalar measurements, compiled, and the vectorised linear algebra around it.

:func:`kalman_over` runs the random-walk prior ``P + diag(q) dt`` and the Joseph update over a sequence of
scalar measurements ``z = H dx + v`` in one jitted ``jax.lax.scan`` (:func:`_kf_kernel`, rows padded to a
power-of-two bucket); :func:`priors_of` recovers the priors from the posteriors. :class:`PriorCov` gathers
per-pulse prior covariances lazily; :func:`inv_spd`, :func:`cholesky_lower` and :func:`outer_flat` work on whole
stacks of small matrices at once. Used by the tracking engine; nothing here knows about transits
(docs/sequential.md, "The tracking engine").
"""
from __future__ import annotations

import numpy as np


_KERNELS: dict = {}


def _kf_kernel(n: int):
    """jit of the Kalman filter over given scalar measurements ``z = H dx + v`` (``v ~ N(0, R)``), with the
    random-walk prior ``P + diag(q dt)`` before each: ``jax.lax.scan``, Joseph form (written symmetric) -- the
    filter's update, pulse by pulse, once the associations and the measurement rows are known."""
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
