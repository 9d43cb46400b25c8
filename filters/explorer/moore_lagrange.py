"""Appendix IV as printed: direction cosines with Lagrange multipliers (Moore 1960, seed 000).

Moore's unknowns are the nine elements of the rotation matrix ``A`` of the
local frame at the reference time and the rotation frequency omega
("rotation matrix and frequency of rotation; n = 10 parameters")::

    o = A o1,   o1 = (cos wt, sin wt, 0),   do/dt = w A (-sin wt, cos wt, 0)

with A's columns x1 (the direction of observation at T0), x2 = x3 x x1 and
x3 (the angular momentum). In the body-frame convention of
:mod:`spintrack.models.attitude_explorer` the satellite matrix is ``M(t) = R3(wt) A^T``
(so ``A = M(0)^T``: x1 = i4, x2 = j4, x3 = k4 at the epoch), which is all
the sensor constraints need (:class:`MooreMatrixSpin`); the residuals and
their derivatives are the batch solver's own kernels
(:func:`spintrack.filters.estimation.residual_kernels._kernels_sun_earth`) evaluated on this model.

"Constraints": the nine elements are tied by the six orthonormality
conditions ``x_i . x_j = delta_ij`` (i <= j), linearised about the current
matrix as ``delta_ij - x_i . x_j = dx_i . x_j + x_i . dx_j``. Adding them to
the normal equations with six Lagrange multipliers gives the bordered
system (Fig. 6)::

    | N   C^T | | db     |   | -J^T W r          |
    | C   0   | | lambda | = | delta - x_i . x_j |

``N = J^T W J``, ``W`` the inverse squared accuracies, ``r`` the residuals
(observed - computed; ``J = dr/db``). "Matrix inversion": the inverse of
the bordered matrix gives the correction and, in its upper-left 10 x 10
block, the covariance of the direction cosines (the "correlation matrix
... for obtaining statistical estimates of accuracy"); iterate "until no
further corrections are necessary".

The minimal parametrisation of :mod:`spintrack.filters.estimation.batch` (xi1, xi2, s0, omega)
spans the same 4-dimensional set of rigid flat spins, so both solutions
and both covariances of the axis x3 must agree (tests/test_sun_earth_batch.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spintrack.filters.estimation import residual_kernels
from spintrack.models.jaxconfig import jnp

ELEMENTS = tuple(f"a{i}{j}" for j in (1, 2, 3) for i in (1, 2, 3))   # column by column: x1, x2, x3
PAIRS = tuple((i, j) for i in range(3) for j in range(i, 3))            # the six products x_i . x_j


class MooreMatrixSpin:
    """Rigid flat spin with Moore's unknowns: ``M(t) = R3(omega t) A^T``."""

    name = "moore-matrix"
    parameters = ELEMENTS + ("omega_deg_s",)
    defaults = {}

    @staticmethod
    def matrix(p, t):
        from spintrack.models.frames import R_matrix

        A = jnp.stack([jnp.stack([p[f"a{i}{j}"] for j in (1, 2, 3)]) for i in (1, 2, 3)])
        return R_matrix(p["omega_deg_s"] * jnp.asarray(t)) @ A.T


def matrix_from_params(params) -> np.ndarray:
    """A = M(0)^T of an :class:`~spintrack.models.attitude_explorer.ExplorerSpin` parameter set (flat spin)."""
    from spintrack.models.attitude_explorer import ExplorerSpin

    M0 = np.asarray(ExplorerSpin.matrix({k: jnp.asarray(float(v)) for k, v in params.items()}, 0.0))
    return M0.T


def _vector(A, omega):
    return np.concatenate([A[:, 0], A[:, 1], A[:, 2], [omega]])


def _unpack(b):
    return np.column_stack([b[0:3], b[3:6], b[6:9]]), float(b[9])


def constraints(b):
    """(c (6,), C (6, 10)): ``c = x_i . x_j - delta_ij`` and its derivative."""
    A, _ = _unpack(b)
    c = np.zeros(6)
    C = np.zeros((6, 10))
    for k, (i, j) in enumerate(PAIRS):
        c[k] = A[:, i] @ A[:, j] - (1.0 if i == j else 0.0)
        C[k, 3 * i:3 * i + 3] += A[:, j]
        C[k, 3 * j:3 * j + 3] += A[:, i]
    return c, C


def residuals_and_jacobian(obs, b, sensor_params):
    """Residuals (batch units per row) and ``dr/db`` over Moore's 10 unknowns."""
    from spintrack.models.sensors.base import bucket_size, pad_rows

    A, omega = _unpack(b)
    free = {f"a{i + 1}{j + 1}": jnp.asarray(float(A[i, j])) for i in range(3) for j in range(3)}
    free["omega_deg_s"] = jnp.asarray(omega)
    fixed = {k: jnp.asarray(float(v)) for k, v in sensor_params.items()}
    n = len(obs)
    r = np.zeros(n)
    J = np.zeros((n, 10))
    for kind in np.unique(obs.kind):
        idx = np.flatnonzero(obs.kind == kind)
        size = bucket_size(idx.size)
        rows = tuple(jnp.asarray(pad_rows(a[idx], size)) for a in (obs.t, obs.directions, obs.target, obs.extra))
        _, fj = residual_kernels._kernels_sun_earth(MooreMatrixSpin, int(kind), 1)
        rk, (jf, _) = fj(fixed, free, {}, *rows)
        r[idx] = np.asarray(rk)[:idx.size]
        for col, name in enumerate(ELEMENTS + ("omega_deg_s",)):
            J[idx, col] = np.asarray(jf[name])[:idx.size]
    return r, J


@dataclass
class LagrangeSolution:
    A: np.ndarray                  # (3, 3): columns x1, x2, x3 in S1
    omega_deg_s: float
    axis: np.ndarray               # x3, the angular momentum
    covariance: np.ndarray         # (10, 10) a-priori covariance of (x1, x2, x3, omega), the inverse's block
    covariance_scaled: np.ndarray  # times the variance factor
    variance_factor: float
    multipliers: np.ndarray        # the six Lagrange multipliers of the last iteration
    orthonormality_error: float    # max |x_i . x_j - delta_ij| at the end
    iterations: int
    converged: bool
    bordered_inverse: np.ndarray   # (16, 16)

    @property
    def axis_covariance(self) -> np.ndarray:
        return self.covariance[6:9, 6:9]


def solve_lagrange(obs, params0, sensor_params, weights=None, max_iter: int = 30,
                   tol: float = 1e-10, xtol_sigma: float = 1e-3) -> LagrangeSolution:
    """Iterate Moore's bordered normal equations from the flat spin ``params0``
    (ExplorerSpin keys) on sun/earth ``obs`` (:class:`spintrack.filters.estimation.observations.Observations`
    with per-row sigma). ``weights`` (N,) overrides ``1 / obs.sigma**2``
    (e.g. zero for rejected rows). Converged when the largest correction of
    a direction cosine is below ``tol``, or every correction below
    ``xtol_sigma`` times its 1-sigma (terminator rows are only piecewise
    smooth, see :data:`spintrack.filters.explorer.observations.XTOL_SUN_EARTH`)."""
    w = 1.0 / obs.sigma ** 2 if weights is None else np.asarray(weights, dtype=float)
    b = _vector(matrix_from_params(params0), float(params0["sdot_deg_s"]))
    converged = False
    it = 0
    lam = np.zeros(6)
    K_inv = None
    for it in range(1, max_iter + 1):
        r, J = residuals_and_jacobian(obs, b, sensor_params)
        N = J.T @ (w[:, None] * J)
        g = -J.T @ (w * r)
        c, C = constraints(b)
        K = np.block([[N, C.T], [C, np.zeros((6, 6))]])
        rhs = np.concatenate([g, -c])
        # scale the omega column (deg/s vs direction cosines) for a well-conditioned inverse
        D = np.sqrt(np.abs(np.diag(K)))
        D[10:] = 1.0
        D = np.where(D > 0, D, 1.0)
        K_inv = np.linalg.inv(K / np.outer(D, D)) / np.outer(D, D)
        sol = K_inv @ rhs
        db, lam = sol[:10], sol[10:]
        b = b + db
        sd = np.sqrt(np.clip(np.diag(K_inv[:10, :10]), 0.0, None))
        if np.max(np.abs(db[:9])) < tol or np.all(np.abs(db) <= xtol_sigma * sd):
            converged = True
            break
    r, J = residuals_and_jacobian(obs, b, sensor_params)
    dof = int(np.sum(w > 0)) - (10 - 6)
    vf = float(np.sum(w * r ** 2) / dof) if dof > 0 else float("nan")
    A, omega = _unpack(b)
    cov = K_inv[:10, :10]
    c, _ = constraints(b)
    return LagrangeSolution(A=A, omega_deg_s=omega, axis=A[:, 2] / np.linalg.norm(A[:, 2]), covariance=cov,
                            covariance_scaled=cov * vf, variance_factor=vf, multipliers=lam,
                            orthonormality_error=float(np.max(np.abs(c))), iterations=it, converged=converged,
                            bordered_inverse=K_inv)


def minimal_axis_covariance(sol) -> np.ndarray:
    """(3, 3) covariance of k3 from a :class:`spintrack.filters.estimation.batch.BatchSolution`'s
    a-priori (xi1, xi2) covariance (degrees) through ``d k3 / d xi``."""
    from spintrack.models.frames import spin_axis

    x1, x2 = float(sol.parameters["xi1_deg"]), float(sol.parameters["xi2_deg"])
    h = 1e-6
    G = np.column_stack([(spin_axis(x1 + h, x2) - spin_axis(x1 - h, x2)) / (2 * h),
                         (spin_axis(x1, x2 + h) - spin_axis(x1, x2 - h)) / (2 * h)])
    i = [sol.labels.index("xi1_deg"), sol.labels.index("xi2_deg")]
    return G @ sol.covariance_apriori[np.ix_(i, i)] @ G.T
