"""The filter over one data set's pulses, batched over the pulses (the tracking engine).

A :class:`SetPass` holds one set's pulses with their candidate transits (:mod:`~spintrack.filters.scanner.candidates`),
linearised (:func:`~spintrack.filters.scanner.measurement.linearise`), and the two halves of the one-pulse-at-a-time filter's
fixed point: given the priors, every pulse's association (:meth:`SetPass.decide`: window, gate, score with the
detection prior and the width models, clutter and rare-source tests; :meth:`SetPass.associate` with the
held-association rule; :meth:`SetPass.winners`: one pulse per transit); given the associations, the priors and
posteriors (:meth:`SetPass.filter`: the Kalman recursion of :func:`~spintrack.filters.scanner.kalman_kernel.kalman_over`
with the EKF's rows or the UKF's statistical linearisation). The rounds that iterate the two are
:class:`~spintrack.filters.scanner.scan_engine.ScanTracker`'s (docs/sequential.md, "The tracking engine", step 4).
"""
from __future__ import annotations

import numpy as np

from spintrack.filters.scanner.filter import Filter
from spintrack.filters.scanner.kalman_kernel import PriorCov, cholesky_lower, kalman_over, outer_flat, priors_of
from spintrack.filters.scanner.measurement import transit_residual


class SetPass:
    """The filter over one data set's pulses, batched over the pulses (numpy), iterated to the fixed
    point of the one-pulse-at-a-time rules: each pulse's association (gate, window, score, clutter test, best
    pulse of a transit's gate) is decided with the prior of the recursion at its time, and each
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

    def relinearise_moved(self, xp):
        """Re-linearise the pulses (with a candidate) whose prior ``xp`` moved from their linearisation point by
        more than the filter's tolerances (:data:`~spintrack.filters.scanner.state.RELINEARISE`) at
        it; returns those pulses."""
        move = np.abs(xp - self.lin_x) > self.f.layout.tol[None, :]
        stale = np.flatnonzero(np.any(move, axis=1) & self.has_pair)
        if stale.size:
            self.lin_x[stale] = xp[stale]
            self.relinearise(stale)
        return stale

    # ------------------------------------------------------------------
    def decide(self, xp, Pp, ncl_before, first_win, limit, wl, start=0, prev=None):
        """The best gated candidate of every pulse under the priors ``(xp, Pp)`` (per pulse): window, gate,
        score (with the width log-likelihood ratio ``wl``, per valid pair), transits used before
        (``first_win[cid] < limit``; ``first_win=None``: none), the clutter likelihood-ratio test with the
        clutter counts ``ncl_before`` and the rarely-detected-source posterior test (docs/sequential.md,
        section 3). Returns ``(valid, kb, cid, score, y, S, nis_limit)``. With ``prev`` (an earlier call's return) only the pulses from ``start``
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
        """``log f_source(w) - log f_clutter(w)`` (the width test, docs/sequential.md section 3) of every
        pulse's candidates (per valid pair), with the source models from the associations before pulse ``limit`` and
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
        nmin = Filter.WIDTH_MIN_N
        floor = Filter.WIDTH_SD_FLOOR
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
        ``res`` and gate deadlines): the one-pulse-at-a-time rules -- a pulse inside the gate of the last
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
        """The filter's prior at every pulse: the posterior of the last associated pulse before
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
        zs = -transit_residual(np, q, (self.t[idx] - self.t_ref)[:, None], d, sl)   # (A, 2n+1)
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
