"""The star-scanner filter's state and records: what the tracking engine updates (docs/sequential.md).

:class:`Filter` holds one segment of tracking: the estimate and its covariance with the azimuth terms about a
reference time (a linear change of coordinates: the Taylor transition is then the identity, and the random
walks add on the diagonal), the detection prior per (source, slit), the learned pulse-width models, the clutter
count, the accepted measurements (:class:`Update`, each with its acceptance region) and the raw history of
priors and posteriors, converted to terms about each update time when read (:attr:`Filter.history`). The
engine that associates and updates is :mod:`~spintrack.filters.scanner.scan_engine`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from spintrack.filters.scanner.state import FilterSettings, Layout, State, taylor_shift, transition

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
    """One segment of EKF or UKF tracking over a :class:`Layout` (the module docstring): internally the azimuth
    terms are about :attr:`t_ref`; :attr:`state` and :attr:`history` convert back to terms about each time."""

    WIDTH_MIN_N = 8          # associations of a (source, slit) before its width model is used
    WIDTH_SD_FLOOR = 0.02    # floor of the log-width sd (2 %)

    def __init__(self, layout: Layout, state: State, settings: FilterSettings, sky_names: Sequence[str]):
        from scipy.stats import chi2

        self.layout = layout
        self.settings = settings
        self.names = list(sky_names)
        self.R = (settings.sigma_us * 1e-6) ** 2
        self.gate = float(chi2.ppf(settings.gate_probability, 1))
        self.updates: list[Update] = []
        self.n_refresh = 0
        self.log_prior = np.zeros((len(self.names), 3))    # log detection prior per (source, slit)
        self._n_clutter = 0                # pulses that associated with nothing (the clutter rate, measured)
        self._t_first = None
        self._log_2pi = 0.5 * math.log(2.0 * math.pi)
        self.detections_per_scan = None    # expected associations per spin period (from detection counts)
        # pulse-width model (log width): Welford (n, mean, M2) per (source, slit) and for clutter
        self._wstat = np.zeros((len(self.names), 3, 3))
        self._wnoise = np.zeros(3)
        self._qdiag = settings.process.q_diag(layout)     # random walks per second (state.ProcessNoise)
        # internal state: time, reference time, x and P with the chain about t_ref, the fixed chain tail
        self.fixed = state.fixed
        self.t = self.t_ref = state.t
        self.xr = state.x.copy()
        self.Pr = state.P.copy()
        self.tail = state.chain[layout.nc:].copy()
        self._raw = {"t": [state.t], "t_ref": [state.t], "x_prior": [self.xr], "P_prior": [self.Pr],
                     "x_post": [self.xr], "P_post": [self.Pr], "tail": [self.tail]}
        self._hist = None
        if settings.kind == "ukf":
            from filterpy.kalman import MerweScaledSigmaPoints

            n = layout.n
            kappa = 3.0 - n if settings.ukf_kappa is None else settings.ukf_kappa
            self.points = MerweScaledSigmaPoints(n, alpha=settings.ukf_alpha, beta=settings.ukf_beta, kappa=kappa)
            self._lambda_n = settings.ukf_alpha ** 2 * (n + kappa)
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
        that keeps its own arrays, the tracking engine, leaves ``_history_builder`` to convert them when the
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

    def clutter_rate_hz(self, t: float) -> float:
        """Pulses per second that did not associate so far (noise and untracked sources), at least
        one per elapsed second (floor 1 s)."""
        return (self._n_clutter + 1.0) / max(t - (self._t_first if self._t_first is not None else t), 1.0)
