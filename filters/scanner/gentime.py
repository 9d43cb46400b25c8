"""GENTIME tables: the predicted transits of every tracked source over a window, linearised (per-pulse engine).

A :class:`Gentime` table holds, for a window of the pass, the transit times of every tracked source and slit
predicted at a linearisation state ``x_lin`` and the Jacobian ``J = dr/dp`` of the batch residual
(:func:`~spintrack.filters.scanner.measurement.residual_jacobian`, one jitted call per table). A pulse's predicted
time under the current state is then ``t_pred - J (x - x_lin)``; the per-pulse filter re-linearises the table when
its estimate moves from ``x_lin`` by more than :data:`~spintrack.filters.scanner.state.RELINEARISE`. The first window
of a pass is predicted by :meth:`SlitScanner.predict_transits`, later ones by extending the last spin period
(:func:`_periodic_rows`); docs/sequential.md, "Measurement and GENTIME".
"""
from __future__ import annotations

import numpy as np

from spintrack.filters.estimation.kalman import wrap180
from spintrack.filters.scanner.measurement import residual_jacobian
from spintrack.filters.scanner.state import Layout, State, taylor_shift


class Gentime:
    """Predicted transits of every source over ``[t_a, t_b]`` at the linearisation
    state ``lin``, with the batch residual's Jacobian over the free parameters
    (azimuth terms about ``lin.t``).

    Built by :meth:`SlitScanner.predict_transits` (a new window), or, with
    ``base`` (a table with the same reference time), re-linearised from it:
    the first-order times ``t_pred - J dx`` refined by one Newton step of the
    batch residual, in the same jitted, batched call that gives the new ``J``
    (the remaining error is second order in a step already below 1e-8 s) --
    what SCAT's GENTIME does when the estimate moves."""

    def __init__(self, layout: Layout, lin: State, directions: np.ndarray, t_a: float, t_b: float,
                 sensor, set_id: int, base: "Gentime | None" = None, periodic: "np.ndarray | None" = None):
        self.layout = layout
        self.t_ref = lin.t
        self.x_lin = lin.x.copy()
        self.chain_lin = lin.chain.copy()
        self.t_a, self.t_b = float(t_a), float(t_b)
        self.set_id = int(set_id)
        self.directions = directions
        p = lin.params(layout)
        used = None
        if base is not None:
            # same reference time: the first-order prediction, then one Newton step of the batch residual
            keep = base.t_pred >= t_a
            dx = lin.x - base.x_lin
            if layout.i_s is not None:
                dx[layout.i_s] = wrap180(dx[layout.i_s])
            tt = base.t_pred[keep] - base.J[keep] @ dx - lin.t
            self.source, self.slit, used = base.source[keep], base.slit[keep], base.used[keep]
        elif periodic is not None:
            tt, self.source, self.slit = _periodic_rows(lin, periodic, t_a, t_b)
        else:
            tr = sensor.predict_transits(p, directions, t_a - lin.t, t_b - lin.t)
            tt = tr["t"]
            self.source = tr["source"].astype(np.int64)
            self.slit = tr["slit"].astype(np.int64)
        n = tt.shape[0]
        dirs = directions[self.source] if n else np.zeros((0, 3))
        r, J = residual_jacobian(layout, p, lin.chain, tt, dirs, self.slit - 1)
        self.t_pred = tt + lin.t - (0.0 if base is None and periodic is None else r)
        order = np.argsort(self.t_pred, kind="stable")
        if np.any(order != np.arange(n)):
            self.t_pred, self.source, self.slit, J = self.t_pred[order], self.source[order], self.slit[order], J[order]
            used = None if used is None else used[order]
        self.J = J
        self.used = np.zeros(n, dtype=bool) if used is None else used.copy()
        self.t_list = self.t_pred.tolist()

    def rows_last_period(self, dx: np.ndarray) -> np.ndarray | None:
        """``(k, 3)`` rows ``(t, source, slit)`` of the last spin period of the window with the times
        under ``x_lin + dx`` (first order), one per visible source and slit; None if empty."""
        if self.t_pred.size == 0:
            return None
        chain = self.chain_lin
        tau = self.t_b - self.t_ref
        rate = chain[1] + chain[2] * tau + chain[3] * tau * tau / 2.0
        if rate <= 0 or self.t_b - self.t_a < 1.5 * 360.0 / rate:
            return None
        tp = self.t_pred - self.J @ dx
        sel = np.flatnonzero(tp >= self.t_b - 360.0 / rate)
        code = self.source[sel] * 4 + self.slit[sel]
        _, last = np.unique(code[::-1], return_index=True)      # the latest of each source/slit
        sel = sel[::-1][last]
        return np.column_stack([tp[sel], self.source[sel], self.slit[sel]])

    def covers(self, t: float) -> bool:
        return self.t_a <= t <= self.t_b

    def offset(self, st: State) -> tuple[np.ndarray, np.ndarray]:
        """``(dx, T)``: the state minus x_lin in the table's parametrisation, and d(that)/dx."""
        L = self.layout
        T = np.eye(L.n)
        dx = st.x - self.x_lin
        if L.nc:
            M = taylor_shift(4, self.t_ref - st.t)
            chain_ref = M @ np.concatenate([st.x[L.i_chain], st.chain[L.nc:]])
            dx[L.i_chain] = chain_ref[:L.nc] - self.chain_lin[:L.nc]
            if L.i_s is not None:
                dx[L.i_s] = wrap180(dx[L.i_s])
            T[np.ix_(L.i_chain, L.i_chain)] = M[:L.nc, :L.nc]
        return dx, T

    def stale(self, dx: np.ndarray) -> bool:
        return bool(np.any(np.abs(dx) > self.layout.tol))


def _periodic_rows(lin: State, rows: np.ndarray, t_a: float, t_b: float):
    """Transit times in ``[t_a, t_b]`` (relative to ``lin.t``) of the source/slit pairs ``rows``
    (``(t, source, slit)`` of one earlier transit each, :meth:`Gentime.rows_last_period`).

    Fixed axis and fixed directions within a data set: the slit constraint depends on time only
    through the azimuth, so a pair transits at the same azimuth every revolution, ``s_i + 360 k``
    (the set of visible pairs does not change); the times follow by inverting the cubic azimuth of
    ``lin`` (Newton), and the caller's Newton step of the batch residual absorbs the remaining
    second-order difference."""
    c = lin.chain
    poly = lambda tau: c[0] + c[1] * tau + c[2] * tau * tau / 2.0 + c[3] * tau ** 3 / 6.0  # noqa: E731
    rate = lambda tau: c[1] + c[2] * tau + c[3] * tau * tau / 2.0  # noqa: E731
    ta, tb = t_a - lin.t, t_b - lin.t
    s_i = poly(rows[:, 0] - lin.t)
    k_lo = np.ceil((poly(ta) - s_i) / 360.0)
    k_hi = np.floor((poly(tb) - s_i) / 360.0)
    counts = np.maximum(k_hi - k_lo + 1, 0).astype(int)
    rep = np.repeat(np.arange(rows.shape[0]), counts)
    k = k_lo[rep] + (np.arange(rep.size) - np.repeat(np.cumsum(counts) - counts, counts))
    target = s_i[rep] + 360.0 * k
    tt = ta + (target - poly(ta)) / rate(0.5 * (ta + tb))
    for _ in range(4):
        tt = tt - (poly(tt) - target) / rate(tt)
    return tt, rows[rep, 1].astype(np.int64), rows[rep, 2].astype(np.int64)
