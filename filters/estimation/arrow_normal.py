"""Arrow-shaped normal equations of the batch problem, solved by Schur complement (issue 19).

The free vector of :class:`~spintrack.filters.estimation.batch_problem.Problem`
is the shared terms (``ns``: axis, slit, sensor), then per group of rows
(one per data set when the solution is joint, else one) its azimuth terms
(``nc`` each). A row of group ``k`` depends on the shared terms and on
group ``k``'s terms only, so the normal matrix ``J^T W J`` is an arrow::

    [ N_gg   N_g0   N_g1  ... ]        N_gg = sum_k J_g,k^T W J_g,k   (ns x ns)
    [ N_0g   N_00    0    ... ]        N_kg = J_c,k^T W J_g,k          (nc x ns)
    [ N_1g    0     N_11  ... ]        N_kk = J_c,k^T W J_c,k          (nc x nc)

:class:`ArrowNormal` accumulates these blocks group by group from the
per-row shared and azimuth Jacobians (the full ``N x n_free`` Jacobian is
never formed), eliminates the per-group terms (the reduced shared matrix
``S = N_gg - sum_k N_gk N_kk^-1 N_kg``, as the Hipparcos and Gaia attitude
reductions do), solves the shared step and back-substitutes the per-group
steps. Time and memory grow linearly with the number of groups; only the
covariance over every label (a reported output) is quadratic.

Everything is done on the column-equilibrated matrix ``D^-1 N D^-1``
(``D``: column norms of the weighted Jacobian, so unit diagonal), as the
SVD of the equilibrated Jacobian did before:

* ``s_max``: the largest singular value of the whole equilibrated Jacobian
  (square root of the largest eigenvalue of the arrow matrix, Lanczos on
  its product with a vector);
* rank: a per-group block's eigen-directions with singular value
  ``sqrt(e) <= rcond * s_max`` are declared undetermined, then those of the
  reduced shared matrix (built with the per-group pseudo-inverses); every
  other direction is kept. A null direction of a per-group block is one of
  the whole matrix (its columns have no other rows); a null direction ``u``
  of the reduced matrix is the whole matrix's ``(u, -N_kk^+ N_kg u, ...)``;
* step: ``-(N + mu I)^+ g`` over the kept subspace (``mu = lam s_max^2``,
  the Levenberg-Marquardt damping of the equilibrated problem);
* covariance: ``S^+`` for the shared terms (the inverse of the reduced
  matrix), ``N_kk^+ + G_k S^+ G_k^T`` per group and ``-S^+ G_k^T``,
  ``G_k S^+ G_j^T`` between them (``G_k = N_kk^+ N_kg``);
* condition number ``s_max / s_min`` of the whole equilibrated Jacobian
  (``s_min`` by Lanczos on the inverse, itself a Schur solve) and its
  weakest direction.
"""
from __future__ import annotations

import numpy as np


def _largest_eigen(matvec, n: int):
    """``(largest eigenvalue, unit eigenvector)`` of the symmetric positive semi-definite operator
    ``matvec`` of size ``n`` (Lanczos, deterministic start; the operator's matrix from ``n`` products
    when ``n <= 2``, below ARPACK's smallest size)."""
    if n == 0:
        return 0.0, np.zeros(0)
    if n <= 2:
        M = np.column_stack([matvec(np.eye(n)[:, j]) for j in range(n)])
        e, V = np.linalg.eigh(0.5 * (M + M.T))
        return float(e[-1]), V[:, -1]
    from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigsh

    op = LinearOperator((n, n), matvec=matvec, dtype=float)
    try:
        e, V = eigsh(op, k=1, which="LA", v0=np.ones(n) / np.sqrt(n), tol=1e-12, maxiter=max(1000, 20 * n))
    except ArpackNoConvergence as exc:   # a near-double top eigenvalue: the Ritz pair reached, else 20 powers
        if len(exc.eigenvalues):
            return float(exc.eigenvalues[0]), exc.eigenvectors[:, 0]
        v = np.ones(n) / np.sqrt(n)
        for _ in range(20):
            y = matvec(v)
            v = y / np.linalg.norm(y) if np.linalg.norm(y) > 0 else v
        return float(v @ matvec(v)), v
    return float(e[0]), V[:, 0]


class ArrowNormal:
    """The normal equations at one point: blocks, equilibration, rank, steps and covariance.

    ``r`` (n,) residuals, ``Js`` (n, ns) and ``Jc`` (n, nc) the Jacobian over the shared and over the
    row's own group's azimuth terms, ``group`` (n,) the group of each row (0 .. n_groups-1), ``w`` (n,)
    the weights (inverse sigma; zero drops a row)."""

    def __init__(self, r, Js, Jc, group, w, n_groups: int, rcond: float):
        r, w = np.asarray(r, float), np.asarray(w, float)
        Js, Jc = np.asarray(Js, float).reshape(len(r), -1), np.asarray(Jc, float).reshape(len(r), -1)
        self.ns, self.nc, self.K = Js.shape[1], Jc.shape[1], int(n_groups)
        ns, nc, K = self.ns, self.nc, self.K
        self.n_free = ns + K * nc
        self.rcond = float(rcond)
        b = w * r
        self.cost = 0.5 * float(b @ b)
        # the blocks are accumulated and factored when first needed (_factor): a trial step the
        # solver rejects needs only its cost
        self._inputs = (b, w[:, None] * Js, w[:, None] * Jc, np.asarray(group, dtype=np.int64))

    def _factor(self) -> None:
        """Accumulate the blocks, equilibrate, and find the kept directions (once)."""
        if self._inputs is None:
            return
        b, As, Ac, group = self._inputs
        self._inputs = None
        ns, nc, K = self.ns, self.nc, self.K
        # ---- accumulate group by group (rows sorted by group, contiguous slices)
        order = np.argsort(group, kind="stable")
        bounds = np.searchsorted(group[order], np.arange(K + 1))
        Ngg = As.T @ As
        gg = As.T @ b
        Ncc = np.zeros((K, nc, nc))
        Ncg = np.zeros((K, nc, ns))
        gc = np.zeros((K, nc))
        if nc:
            As_o, Ac_o, b_o = As[order], Ac[order], b[order]
            for k in range(K):
                lo, hi = bounds[k], bounds[k + 1]
                a = Ac_o[lo:hi]
                Ncc[k] = a.T @ a
                Ncg[k] = a.T @ As_o[lo:hi]
                gc[k] = a.T @ b_o[lo:hi]
        # ---- equilibration: unit diagonal (zero columns keep a scale of 1 and a zero row/column)
        Dg = np.sqrt(np.diag(Ngg)) if ns else np.zeros(0)
        Dc = np.sqrt(np.einsum("kii->ki", Ncc)) if nc else np.zeros((K, 0))
        self.Dg = np.where(Dg > 0, Dg, 1.0)
        self.Dc = np.where(Dc > 0, Dc, 1.0)
        self.Ngg = Ngg / np.outer(self.Dg, self.Dg)
        self.Ncc = Ncc / (self.Dc[:, :, None] * self.Dc[:, None, :])
        self.Ncg = Ncg / (self.Dc[:, :, None] * self.Dg[None, None, :])
        self.gg = gg / self.Dg
        self.gc = gc / self.Dc
        # ---- largest singular value of the whole equilibrated Jacobian
        lam_max, _ = _largest_eigen(self._matvec, self.n_free)
        self._s_max = float(np.sqrt(max(lam_max, 0.0)))
        thr2 = (self.rcond * self._s_max) ** 2
        # ---- per-group blocks: eigen-decomposition and kept directions
        if nc:
            self.ec, self.Vc = np.linalg.eigh(self.Ncc)
        else:
            self.ec, self.Vc = np.zeros((K, 0)), np.zeros((K, 0, 0))
        self.keep_c = self.ec > thr2 if self._s_max > 0 else np.zeros_like(self.ec, dtype=bool)
        P0 = self._group_pinv(0.0)
        self.G = np.einsum("kij,kja->kia", P0, self.Ncg)          # N_kk^+ N_kg
        self.P0 = P0
        # ---- the reduced shared matrix and its kept directions
        S0 = self.Ngg - np.einsum("kia,kib->ab", self.Ncg, self.G) if ns else np.zeros((0, 0))
        S0 = 0.5 * (S0 + S0.T)
        self.eg, self.Vg = np.linalg.eigh(S0) if ns else (np.zeros(0), np.zeros((0, 0)))
        self.keep_g = self.eg > thr2 if self._s_max > 0 else np.zeros(ns, dtype=bool)
        self._rank = int(self.keep_g.sum() + self.keep_c.sum())

    @property
    def s_max(self) -> float:
        """The largest singular value of the equilibrated weighted Jacobian."""
        self._factor()
        return self._s_max

    @property
    def rank(self) -> int:
        """The number of kept directions (``rcond`` x :attr:`s_max`)."""
        self._factor()
        return self._rank

    @property
    def deficient(self) -> bool:
        return self.rank < self.n_free

    # ---------------------------------------------------------------- operators
    def _matvec(self, v):
        """The equilibrated arrow matrix times ``v`` (n_free,)."""
        ns, nc, K = self.ns, self.nc, self.K
        vg, vc = v[:ns], v[ns:].reshape(K, nc)
        out_g = self.Ngg @ vg + np.einsum("kia,ki->a", self.Ncg, vc)
        out_c = np.einsum("kij,kj->ki", self.Ncc, vc) + self.Ncg @ vg
        return np.concatenate([out_g, out_c.ravel()])

    def _group_pinv(self, mu: float):
        """Per group ``(N_kk + mu I)^+`` over its kept directions, (K, nc, nc)."""
        filt = np.where(self.keep_c, 1.0 / np.where(self.keep_c, self.ec + mu, 1.0), 0.0)
        return np.einsum("kij,kj,klj->kil", self.Vc, filt, self.Vc)

    def _solve(self, rhs, mu: float = 0.0):
        """``(N + mu I)^+ rhs`` over the kept subspace (equilibrated), by Schur complement."""
        ns, nc, K = self.ns, self.nc, self.K
        rg, rc = rhs[:ns], rhs[ns:].reshape(K, nc)
        P = self.P0 if mu == 0.0 else self._group_pinv(mu)
        Prc = np.einsum("kij,kj->ki", P, rc)
        xg = np.zeros(ns)
        if ns:
            Vk = self.Vg[:, self.keep_g]
            red = rg - np.einsum("kia,ki->a", self.Ncg, Prc)
            if mu == 0.0:
                xg = Vk @ ((Vk.T @ red) / self.eg[self.keep_g])
            else:
                G = self.G if mu == 0.0 else np.einsum("kij,kja->kia", P, self.Ncg)
                S = self.Ngg + mu * np.eye(ns) - np.einsum("kia,kib->ab", self.Ncg, G)
                Sk = Vk.T @ S @ Vk
                xg = Vk @ np.linalg.solve(0.5 * (Sk + Sk.T), Vk.T @ red) if Vk.shape[1] else np.zeros(ns)
        xc = Prc - np.einsum("kij,kja,a->ki", P, self.Ncg, xg)
        return np.concatenate([xg, xc.ravel()])

    # ---------------------------------------------------------------- what the solver uses
    def step(self, lam: float = 0.0):
        """``(delta, predicted)``: the (damped) Gauss-Newton step in the parameters' own units and the
        decrease of the linearised cost it predicts."""
        self._factor()
        g = np.concatenate([self.gg, self.gc.ravel()])
        d_scaled = -self._solve(g, lam * self.s_max ** 2)
        predicted = -float(g @ d_scaled + 0.5 * d_scaled @ self._matvec(d_scaled))
        return self.unscale(d_scaled), predicted

    def unscale(self, v_scaled):
        self._factor()
        return v_scaled / np.concatenate([self.Dg, self.Dc.ravel()])

    def _shared_cov(self):
        """``S^+`` over the kept shared directions (equilibrated)."""
        Vk = self.Vg[:, self.keep_g]
        return (Vk / self.eg[self.keep_g]) @ Vk.T

    def sigma(self):
        """Formal 1-sigma of every free parameter (unit weights: ``sqrt(diag((J^T W J)^+))``)."""
        self._factor()
        Cgg = self._shared_cov()
        dg = np.diag(Cgg)
        dc = np.einsum("kii->ki", self.P0) + np.einsum("kia,ab,kib->ki", self.G, Cgg, self.G)
        return np.sqrt(np.clip(np.concatenate([dg, dc.ravel()]), 0, None)) / np.concatenate([self.Dg, self.Dc.ravel()])

    def covariance(self, group_transform=None):
        """``(J^T W J)^+`` over every free parameter, optionally through the block-diagonal transform
        ``blockdiag(I, T_0, T_1, ...)`` (``group_transform`` (K, nc, nc)): ``T C T^T``."""
        self._factor()
        ns, nc, K = self.ns, self.nc, self.K
        Cgg = self._shared_cov()
        Hc = -self.G / self.Dc[:, :, None]                         # d(chain)/d(shared, scaled), unscaled rows
        Pu = self.P0 / (self.Dc[:, :, None] * self.Dc[:, None, :])
        if group_transform is not None and nc:
            Hc = np.einsum("kij,kja->kia", group_transform, Hc)
            Pu = np.einsum("kij,kjl,kml->kim", group_transform, Pu, group_transform)
        H = np.vstack([np.diag(1.0 / self.Dg), Hc.reshape(K * nc, ns)])
        cov = H @ Cgg @ H.T
        if nc:
            idx = ns + np.arange(K)[:, None] * nc + np.arange(nc)[None, :]
            cov[idx[:, :, None], idx[:, None, :]] += Pu
        return cov

    def spectrum(self):
        """The singular values of the reduced shared matrix and of every per-group block (square roots
        of their eigenvalues; the rank decisions), largest first, and the unit null directions of the
        whole equilibrated matrix, largest singular value first: ``(values, [(value, vector)])``."""
        self._factor()
        ns, nc, K = self.ns, self.nc, self.K
        sv_g = np.sqrt(np.clip(self.eg, 0, None))
        sv_c = np.sqrt(np.clip(self.ec, 0, None))
        null = []
        for j in np.flatnonzero(~self.keep_g):
            u = self.Vg[:, j]
            v = np.concatenate([u, -(self.G @ u).ravel()])
            null.append((float(sv_g[j]), v / np.linalg.norm(v)))
        for k, j in zip(*np.nonzero(~self.keep_c)):
            v = np.zeros(self.n_free)
            v[ns + k * nc: ns + (k + 1) * nc] = self.Vc[k][:, j]
            null.append((float(sv_c[k, j]), v))
        null.sort(key=lambda e: -e[0])
        values = np.sort(np.concatenate([sv_g, sv_c.ravel()]))[::-1]
        return values, null

    def condition(self):
        """``(condition number, weakest unit direction)`` of the whole equilibrated Jacobian: ``s_max /
        s_min`` with ``s_min`` from Lanczos on the inverse (a Schur solve) when of full rank, else over the
        reduced and per-group singular values (infinite when one is zero)."""
        self._factor()
        if self.n_free == 0:
            return float("inf"), np.zeros(0)
        if self.deficient:
            values, null = self.spectrum()
            smin = float(values[-1])
            return (float(self.s_max / smin) if smin > 0 else float("inf")), null[-1][1]
        lam_inv, v = _largest_eigen(lambda y: self._solve(y), self.n_free)
        if lam_inv <= 0:
            return float("inf"), v
        return float(self.s_max * np.sqrt(lam_inv)), v
