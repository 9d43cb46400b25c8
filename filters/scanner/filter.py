"""The per-pulse EKF/UKF: one pulse at a time, with data association (the per-pulse engine).

:class:`Filter` associates each pulse with the most likely predicted transit of its GENTIME table
(:mod:`~spintrack.filters.scanner.gentime`) inside the chi-square gate: the score weighs the detection prior and
the pulse width (log-normal models learned online), the best candidate must beat the measured clutter density,
rarely detected sources are left out in clutter, and an association is held until its gate closes (the best
pulse of a gate wins). An associated pulse updates the state (EKF in Joseph form, or the UKF with filterpy's
sigma points through the full residual) and is recorded as an :class:`Update` with its acceptance region.
Inside a table the azimuth terms are kept about the table's reference time, so a pulse costs a bisection, a
few dot products and one scalar update in numpy: no jax per pulse. docs/sequential.md, "Association" and
"Update".
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from spintrack.filters.estimation.kalman import wrap180
from spintrack.filters.scanner.gentime import Gentime
from spintrack.filters.scanner.measurement import PARAM_ORDER, transit_residual
from spintrack.filters.scanner.state import (ARCSEC_DEG, CHAIN, FilterSettings, Layout, ProcessNoise, State,
                                             process_covariance, taylor_shift, transition)

GENTIME_WINDOW_S = 8.0     # a new GENTIME table covers this much of the pass
NEXT_SET_GAP_S = 60.0      # a new data set within this of the last table: extend the table periodically


@dataclass
class Update:
    """One accepted measurement."""
    t: float
    row: int
    set_id: int
    source: str
    slit: int
    innovation_s: float
    S_s2: float
    nis: float
    k: int                      # index into the stored history
    nis_limit: float = float("inf")   # the acceptance region of this update: NIS <= nis_limit (gate, clutter test)


class Filter:
    """EKF or UKF over a :class:`Layout`. Drive it with :meth:`step` (one pulse).

    Internally the azimuth terms are kept about the GENTIME table's reference
    time ``t_ref`` (a linear change of coordinates: the Taylor transition is
    then the identity, the process noise of the random walks is added on the
    diagonal, and the measurement row is the table's ``-J`` directly), so a
    pulse costs a bisection, a few dot products and one scalar Joseph update
    in numpy; :attr:`state` and :attr:`history` convert back to terms about
    each update time. Nothing in the per-pulse path calls jax."""

    def __init__(self, layout: Layout, state: State, settings: FilterSettings, sky_names: Sequence[str]):
        from scipy.stats import chi2

        self.layout = layout
        self.settings = settings
        self.names = list(sky_names)
        self.R = (settings.sigma_us * 1e-6) ** 2
        self.gate = float(chi2.ppf(settings.gate_probability, 1))
        self.table: Gentime | None = None
        self.sensor = None
        self._used_t: list = []           # times (predicted at use) and source * 4 + slit of used transits
        self._used_code: list = []
        self.updates: list[Update] = []
        self.n_refresh = 0
        self.I = np.eye(layout.n)
        self.log_prior = np.zeros((len(self.names), 3))    # log detection prior per (source, slit)
        self._diag = np.arange(layout.n) * (layout.n + 1)
        self._n_seen = 0                   # pulses offered / not associated (the clutter rate, measured)
        self._n_clutter = 0
        self._t_first = None
        self._log_2pi = 0.5 * math.log(2.0 * math.pi)
        self._pending = None               # association held until its gate closes
        self.detections_per_scan = None    # expected associations per spin period (from detection counts)
        self._ready = None                 # update committed outside step (table change), returned by step
        # pulse-width model (log width): Welford (n, mean, M2) per (source, slit) and for clutter
        self._wstat = np.zeros((len(self.names), 3, 3))
        self._wnoise = np.zeros(3)
        self._width = float("nan")
        noise = settings.process
        qa = (noise.axis_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
        qs = (noise.slit_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
        self._qdiag = np.zeros(layout.n)
        self._qdiag[layout.axis_idx] = qa
        self._qdiag[layout.slit_idx] = qs
        self._Qrate = np.diag(self._qdiag)
        self._spin_noise = noise.spin_accel_per_sqrt_s > 0 and layout.nc > 0
        # internal state: time, reference time, x and P with the chain about t_ref, the fixed chain tail
        self.fixed = state.fixed
        self.t = self.t_ref = state.t
        self.xr = state.x.copy()
        self.Pr = state.P.copy()
        self.tail = state.chain[layout.nc:].copy()
        self._dx = None
        self._raw = {"t": [state.t], "t_ref": [state.t], "x_prior": [self.xr], "P_prior": [self.Pr],
                     "x_post": [self.xr], "P_post": [self.Pr], "tail": [self.tail]}
        self._hist = None
        if settings.kind == "ukf":
            from filterpy.kalman import MerweScaledSigmaPoints

            n = layout.n
            kappa = 3.0 - n if settings.ukf_kappa is None else settings.ukf_kappa
            self.points = MerweScaledSigmaPoints(n, alpha=settings.ukf_alpha, beta=settings.ukf_beta, kappa=kappa)
            self._lambda_n = settings.ukf_alpha ** 2 * (n + kappa)
            self._fixed_q = None
        elif settings.kind != "ekf":
            raise ValueError(f"filter kind must be 'ekf' or 'ukf', got {settings.kind!r}")

    # ------------------------------------------------------------ state views
    def _state_at(self, t: float, x: np.ndarray, P: np.ndarray, t_ref: float, tail: np.ndarray) -> State:
        L = self.layout
        tau = t - t_ref
        chain = taylor_shift(4, tau) @ np.concatenate([x[L.i_chain], tail])
        chain[0] %= 360.0
        x = x.copy()
        x[L.i_chain] = chain[:L.nc]
        T = transition(L, tau)
        P = T @ P @ T.T
        return State(t=float(t), x=x, P=0.5 * (P + P.T), fixed=self.fixed, chain=chain)

    @property
    def state(self) -> State:
        """The current estimate at its time (azimuth terms about :attr:`t`)."""
        return self._state_at(self.t, self.xr, self.Pr, self.t_ref, self.tail)

    @property
    def spin_rate_deg_s(self) -> float:
        L = self.layout
        chain = np.concatenate([self.xr[L.i_chain], self.tail])
        tau = self.t - self.t_ref
        return float(chain[1] + chain[2] * tau + chain[3] * tau * tau / 2.0)

    @property
    def history(self) -> dict:
        """Per update (index 0: the initial state): ``t``, priors, posteriors and ``chain``, with the
        azimuth terms about each update time (converted from the internal reference, vectorised; an engine
        that keeps its own arrays, the batched engine, leaves ``_history_builder`` to convert them when the
        history is first read: :func:`spintrack.filters.scanner.records.history_from_parts`)."""
        builder = self.__dict__.pop("_history_builder", None)
        if builder is not None:
            builder(self)
        raw = self._raw
        K = len(raw["t"])
        if self._hist is not None and len(self._hist["t"]) == K:
            return self._hist
        L = self.layout
        t = np.asarray(raw["t"])
        tau = t - np.asarray(raw["t_ref"])
        T = np.broadcast_to(np.eye(L.n), (K, L.n, L.n)).copy()
        M = np.zeros((K, 4, 4))
        t2 = tau * tau / 2.0
        for m in range(4):
            M[:, m, m] = 1.0
        M[:, 0, 1] = M[:, 1, 2] = M[:, 2, 3] = tau
        M[:, 0, 2] = M[:, 1, 3] = t2
        M[:, 0, 3] = t2 * tau / 3.0
        ic = L.i_chain
        if L.nc:
            T[:, ic[0]:ic[-1] + 1, ic[0]:ic[-1] + 1] = M[:, :L.nc, :L.nc]
        out = {"t": t.tolist()}
        tails = np.asarray(raw["tail"]).reshape(K, 4 - L.nc)
        for key in ("prior", "post"):
            x = np.asarray(raw["x_" + key])
            P = np.asarray(raw["P_" + key])
            xs = np.einsum("kij,kj->ki", T, x)
            Ps = T @ P @ np.transpose(T, (0, 2, 1))
            Ps = 0.5 * (Ps + np.transpose(Ps, (0, 2, 1)))
            if key == "post":
                chain = np.einsum("kij,kj->ki", M, np.concatenate([x[:, ic], tails], axis=1))
                chain[:, 0] %= 360.0
                out["chain"] = list(chain)
            if L.i_s is not None:
                xs[:, L.i_s] %= 360.0
            out["x_" + key] = list(xs)
            out["P_" + key] = list(Ps)
        self._hist = out
        return out

    # ------------------------------------------------------------ tables
    def _rereference(self, t: float) -> None:
        """Chain terms about ``t`` (coordinates change only: the estimate's time stays :attr:`t`)."""
        L = self.layout
        tau = t - self.t_ref
        if tau == 0.0 or not L.nc:
            self.t_ref = t
            return
        chain = taylor_shift(4, tau) @ np.concatenate([self.xr[L.i_chain], self.tail])
        chain[0] %= 360.0
        x = self.xr.copy()
        x[L.i_chain] = chain[:L.nc]
        T = transition(L, tau)
        P = T @ self.Pr @ T.T
        self.xr, self.Pr, self.tail, self.t_ref = x, 0.5 * (P + P.T), chain[L.nc:].copy(), float(t)

    def _lin_state(self) -> State:
        """The current estimate with its chain about t_ref (the linearisation point of a table)."""
        L = self.layout
        chain = np.concatenate([self.xr[L.i_chain], self.tail])
        return State(t=self.t_ref, x=self.xr.copy(), P=self.Pr, fixed=self.fixed, chain=chain)

    def _install(self, tab: Gentime, marks: bool = True) -> None:
        # transits already used (same source and slit within 2 ms) keep their mark
        k0 = bisect.bisect_left(self._used_t, tab.t_a - 0.003)
        if marks and k0 < len(self._used_t) and tab.t_pred.size:
            code = tab.source * 4 + tab.slit
            for tu, cu in zip(self._used_t[k0:], self._used_code[k0:]):
                a = bisect.bisect_left(tab.t_list, tu - 2e-3)
                b = bisect.bisect_right(tab.t_list, tu + 2e-3)
                for i in range(a, b):
                    if code[i] == cu:
                        tab.used[i] = True
        self.table = tab
        self.n_refresh += 1
        self._offsets()

    def _offsets(self) -> None:
        """dx = x - x_lin in the table's coordinates (s0 wrapped)."""
        L = self.layout
        dx = self.xr - self.table.x_lin
        if L.i_s is not None:
            dx[L.i_s] = (dx[L.i_s] + 180.0) % 360.0 - 180.0
        self._dx = dx

    def table_ok(self, t: float, set_id: int) -> bool:
        tab = self.table
        return tab is not None and tab.set_id == set_id and tab.t_a <= t <= tab.t_b

    def ensure_table(self, t: float, set_id: int, directions: np.ndarray, sensor) -> Gentime:
        """A GENTIME table covering ``t`` for data set ``set_id``, linearised at the current estimate:
        within a data set or into the next one of a contiguous pass, extended from the last spin
        period of the previous table (:func:`_periodic_rows`, one jitted call); otherwise
        :meth:`SlitScanner.predict_transits`."""
        self.sensor = sensor
        old = self.table
        if self.table_ok(t, set_id) and not old.stale(self._dx):
            return old
        if self._pending is not None:
            self._ready = self._commit_pending() or self._ready
            old = self.table
        # the next data set of a contiguous pass: the same visible pairs, directions changed by far less
        # than an arcsec (aberration over seconds), absorbed by the Newton step
        contiguous = old is not None and (old.set_id == set_id or t - old.t_b < NEXT_SET_GAP_S)
        rows = old.rows_last_period(self._dx) if contiguous else None
        self._rereference(t)
        lin = self._lin_state()
        self._install(Gentime(self.layout, lin, directions, t - 0.01, t + GENTIME_WINDOW_S, sensor, set_id,
                              periodic=rows))
        return self.table

    def relinearise(self) -> None:
        """Re-linearise the current table at the current estimate (same reference time and window):
        a Newton step from the first-order predicted times; a new prediction if the estimate moved
        by more than 0.5 deg (or 0.5 deg/s ...) in any term."""
        old = self.table
        lin = self._lin_state()
        d = self.xr - old.x_lin
        if self.layout.i_s is not None:
            d[self.layout.i_s] = wrap180(d[self.layout.i_s])
        # the pulses come in time order: earlier transits are done (keep two spin periods for the extension)
        t_a = max(old.t_a, min(self.t - 0.01, old.t_b - 720.0 / self.spin_rate_deg_s))
        base = None if np.any(np.abs(d) > 0.5) else old
        self._install(Gentime(self.layout, lin, old.directions, t_a, old.t_b, self.sensor, old.set_id, base=base),
                      marks=base is None)

    # ------------------------------------------------------------ one pulse
    def step(self, t: float, row: int = -1, set_id: int = 1, width: float = float("nan")) -> Update | None:
        """Process a pulse at ``t``; returns the :class:`Update` committed by this call or None.

        With ``lookahead`` (default) the association of a pulse is held until its candidate
        transit's gate has closed (a later pulse in the same gate with a higher likelihood
        replaces it; a pulse for another transit, or past the gate, commits it), so a noise pulse
        arriving just before the true one cannot take its transit; the update then returned
        belongs to an earlier pulse (``Update.row``), :meth:`flush` commits the last one.
        The GENTIME table must cover ``t`` (:meth:`ensure_table`)."""
        if self._t_first is None:
            self._t_first = t
        self._n_seen += 1
        self._width = width
        done = self._ready
        self._ready = None
        pend = self._pending
        if pend is not None and t > pend["deadline"]:
            done = self._commit_pending()
            pend = None
        cand = self._associate(t, row, set_id)
        if cand is None:
            self._learn_clutter_width(width)
        if not self.settings.lookahead:
            if cand is None:
                self._n_clutter += 1
                return None
            return self._commit(cand)
        if cand is None:
            self._n_clutter += 1
        elif pend is None:
            self._pending = cand
        elif cand["c"] == pend["c"]:
            self._n_clutter += 1          # one of the two pulses of the gate is noise
            if cand["score"] > pend["score"]:
                self._pending = cand
        else:
            done = self._commit_pending()
            cand = self._associate(t, row, set_id)
            self._pending = cand
            if cand is None:
                self._n_clutter += 1
        return done

    def flush(self) -> Update | None:
        """Commit a held association (end of data, or before the table changes)."""
        done = self._ready
        self._ready = None
        if self._pending is not None:
            done = self._commit_pending() or done
        return done

    def _commit_pending(self) -> Update | None:
        cand, self._pending = self._pending, None
        up = self._commit(cand)
        if up is None:
            self._n_clutter += 1
        return up

    # ------------------------------------------------------------ pulse widths
    WIDTH_MIN_N = 8          # associations of a (source, slit) before its width model is used
    WIDTH_SD_FLOOR = 0.02    # floor of the log-width sd (2 %)

    @staticmethod
    def _welford(stat, x):
        stat[0] += 1.0
        d = x - stat[1]
        stat[1] += d / stat[0]
        stat[2] += d * (x - stat[1])

    def _learn_clutter_width(self, width: float) -> None:
        if self.settings.width_test and width > 0:
            self._welford(self._wnoise, math.log(width))

    def width_log_ratio(self, source_index: int, slit: int, width: float) -> float:
        """``log f_source(w) - log f_clutter(w)`` of a pulse width (log-normal models learned from the
        associated pulses of this (source, slit) and from the pulses that associated with nothing);
        0 until both models have :data:`WIDTH_MIN_N` pulses, or without a width."""
        if not (self.settings.width_test and width > 0):
            return 0.0
        a = self._wstat[source_index, slit - 1]
        b = self._wnoise
        if a[0] < self.WIDTH_MIN_N or b[0] < self.WIDTH_MIN_N:
            return 0.0
        lw = math.log(width)
        sa = max(math.sqrt(a[2] / (a[0] - 1.0)), self.WIDTH_SD_FLOOR)
        sb = max(math.sqrt(b[2] / (b[0] - 1.0)), self.WIDTH_SD_FLOOR)
        za, zb = (lw - a[1]) / sa, (lw - b[1]) / sb
        return -0.5 * za * za - math.log(sa) + 0.5 * zb * zb + math.log(sb)

    def clutter_rate_hz(self, t: float) -> float:
        """Pulses per second that did not associate so far (noise and untracked sources), at least
        one per elapsed second (floor 1 s)."""
        return (self._n_clutter + 1.0) / max(t - (self._t_first if self._t_first is not None else t), 1.0)

    def _associate(self, t: float, row: int, set_id: int) -> dict | None:
        """The best gated candidate transit of a pulse at ``t`` under the current estimate, or None."""
        bisect_left = bisect.bisect_left
        tab = self.table
        tp = tab.t_list
        n = len(tp)
        if n == 0:
            return None
        # candidates: predicted times (at the linearisation state) near t; window from the nearest one
        i0 = bisect_left(tp, t)
        j = i0 if i0 < n and (i0 == 0 or tp[i0] - t < t - tp[i0 - 1]) else i0 - 1
        if abs(tp[j] - t) > 0.05:     # nothing within 50 ms: noise without propagating
            return None
        # prior: identity transition in the reference coordinates, random-walk noise on the diagonal
        dt = t - self.t
        P = self.Pr + self._Qrate * abs(dt)
        if dt != 0.0:
            if self._spin_noise:
                P += self._spin_q(t, dt)
        J = tab.J
        R = self.R
        PJ = P @ J[j]
        S0 = float(J[j] @ PJ) + R
        w = max(self.settings.window_min_s, 6.0 * math.sqrt(S0))
        a = bisect_left(tp, t - w)
        b = bisect_left(tp, t + w)
        best = None
        used = tab.used
        src, sl = tab.source, tab.slit
        dx = self._dx
        for c in range(a, b):
            if used[c]:
                continue
            y = t - (tp[c] - float(J[c] @ dx))
            if c == j:
                S, PH = S0, PJ
            else:
                PH = P @ J[c]
                S = float(J[c] @ PH) + R
            nis = y * y / S
            if nis > self.gate:
                continue
            wl = self.width_log_ratio(int(src[c]), int(sl[c]), self._width)
            score = -0.5 * nis - 0.5 * math.log(S) + self.log_prior[src[c], sl[c] - 1] + wl
            if best is None or score > best[0]:
                best = (score, c, PH, y, S, nis)
        if best is None:
            return None
        # likelihood ratio against clutter: P_D N(y; 0, S) f_source(w) must exceed the clutter density
        # (per second) times f_clutter(w) (only once the predicted time is known to better than sqrt(3)
        # timing sigmas: with a diffuse prior the test would reject the true pulses of large innovation
        # and bias the estimate). Its acceptance region in NIS is recorded with the update.
        limit = self.gate
        score, c, PH, y, S, nis = best
        if self.settings.clutter_test and S < 4.0 * R:
            rate = self.clutter_rate_hz(t)
            rest = score + 0.5 * nis - self._log_2pi - math.log(rate)
            if rest - 0.5 * nis <= 0.0:
                return None
            limit = min(limit, 2.0 * rest)
            # a rarely detected (source, slit) (P_D from the initialisation's counts): at each transit it
            # misses, a clutter pulse falls in its gate with probability q = rate x gate width, so a pulse
            # in its gate is its own with probability P_D / (P_D + (1 - P_D) q); below the setting, the
            # source is not used (at 50 noise/s and P_D 0.1, 7 % of its associations would be noise)
            p_d = math.exp(self.log_prior[src[c], sl[c] - 1])
            if p_d < 1.0:
                q = rate * 2.0 * math.sqrt(limit * S)
                if p_d < self.settings.min_source_posterior * (p_d + (1.0 - p_d) * q):
                    return None
        deadline = (tp[c] - float(J[c] @ dx)) + math.sqrt(self.gate * S)     # the candidate's gate closes
        return {"score": score, "c": c, "PH": PH, "y": y, "S": S, "nis": nis, "P": P, "t": t, "row": row,
                "set_id": set_id, "deadline": deadline, "table": tab, "limit": limit, "width": self._width}

    def _commit(self, cand: dict) -> Update | None:
        """The Kalman update (EKF Joseph form, or UKF) of an associated pulse."""
        c, PH, y, S, nis, P, t = cand["c"], cand["PH"], cand["y"], cand["S"], cand["nis"], cand["P"], cand["t"]
        tab = cand["table"]
        J, R = tab.J, self.R
        tp, used, src, sl = tab.t_list, tab.used, tab.source, tab.slit
        row, set_id = cand["row"], cand["set_id"]
        if self.settings.kind == "ekf":
            # Joseph form with H = -J[c]: K = P H^T / S = -PH / S
            K = PH * (-1.0 / S)
            A = self.I + K[:, None] * J[c]
            Pn = A @ P @ A.T
            Pn += (R * K)[:, None] * K
            x = self.xr + K * y
        else:
            x, Pn, y, S = self._ukf_update(self.xr, P, t, tab, c)
            nis = y * y / S
            if nis > self.gate:
                return None
        Pn = 0.5 * (Pn + Pn.T)
        raw = self._raw
        raw["t"].append(t)
        raw["t_ref"].append(self.t_ref)
        raw["x_prior"].append(self.xr)
        raw["P_prior"].append(P)
        raw["x_post"].append(x)
        raw["P_post"].append(Pn)
        raw["tail"].append(self.tail)
        self.xr, self.Pr, self.t = x, Pn, t
        used[c] = True
        self._used_t.append(tp[c])
        self._used_code.append(int(src[c]) * 4 + int(sl[c]))
        up = Update(t=float(t), row=int(row), set_id=int(set_id), source=self.names[int(src[c])],
                    slit=int(sl[c]), innovation_s=float(y), S_s2=float(S), nis=float(nis), k=len(raw["t"]) - 1,
                    nis_limit=float(cand.get("limit", self.gate)))
        w = cand.get("width", float("nan"))
        if self.settings.width_test and w > 0:
            self._welford(self._wstat[int(src[c]), int(sl[c]) - 1], math.log(w))
        self.updates.append(up)
        self._offsets()
        if np.greater(np.abs(self._dx), self.layout.tol).any() and self.sensor is not None:
            self.relinearise()
        return up

    def _spin_q(self, t: float, dt: float) -> np.ndarray:
        """Spin-acceleration process noise over ``dt`` ending at ``t``, in the reference coordinates."""
        L = self.layout
        Q = process_covariance(L, ProcessNoise(0.0, 0.0, self.settings.process.spin_accel_per_sqrt_s), dt)
        T = transition(L, self.t_ref - t)
        return T @ Q @ T.T

    def _ukf_update(self, xr: np.ndarray, P: np.ndarray, t: float, tab: Gentime, c: int):
        """Unscented update with the full nonlinear batch residual  at each
        sigma point (:func:`transit_residual` in numpy). Sigma points and weights are filterpy's :class:`MerweScaledSigmaPoints` (the points
        ``x +- rows of chol((n + lambda) P)^T``, computed here in one vectorised step), the transform is
        filterpy's :func:`unscented_transform`."""
        from filterpy.kalman import unscented_transform

        L = self.layout
        U = np.linalg.cholesky(self._lambda_n * P).T
        sig = np.concatenate([xr[None, :], xr + U, xr - U], axis=0)
        if self._fixed_q is None:
            p = self._lin_state().params(L)
            self._fixed_q = [p[k] for k in PARAM_ORDER]
        q = [sig[:, L.index[k]] if k in L.index else (self.tail[CHAIN.index(k) - L.nc] if k in CHAIN else
             self._fixed_q[i]) for i, k in enumerate(PARAM_ORDER)]
        r = transit_residual(np, q, t - self.t_ref, tab.directions[tab.source[c]], int(tab.slit[c]) - 1)
        zs = (-r)[:, None]     # predicted transit time minus t at each sigma point
        Wm, Wc = self.points.Wm, self.points.Wc
        zp, S = unscented_transform(zs, Wm, Wc, np.array([[self.R]]))
        dxs = sig - xr
        Pxz = (Wc[:, None] * dxs).T @ (zs - zp)
        S = float(S[0, 0])
        K = Pxz[:, 0] / S
        y = float(-zp[0])                      # observed (t - t) minus predicted offset
        x = xr + K * y
        Pn = P - S * np.outer(K, K)
        return x, Pn, y, S
