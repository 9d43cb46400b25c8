"""Sequential EKF / UKF over Explorer XI's sun-sensor and earth-sensor rows (issue 7; seed 000).

The Kalman machinery is the slit filter's (:mod:`spintrack.filters.scanner.filter`): the
scalar Joseph update :func:`spintrack.filters.estimation.kalman.joseph_update`, filterpy's
:class:`filterpy.kalman.MerweScaledSigmaPoints` and :func:`filterpy.kalman.unscented_transform` for the UKF,
a Rauch-Tung-Striebel smoother of the same form as
:func:`spintrack.filters.scanner.results.rts_smooth` (that one hard-codes the slit layout's
transition, so the same recursion is written here over this layout's
``F``), consistency statistics from :mod:`spintrack.filters.estimation.consistency`. What is
pluggable is the measurement model and the state.

The rows, the state layout, its transition and process noise and the jax measurement model
are in :mod:`spintrack.filters.explorer.sun_earth_model`. :class:`SunEarthFilter` is the EKF
(the residual's Jacobian by ``jax.jacfwd``, one call per row) or the UKF (the residual at
filterpy's sigma points, ``jax.vmap``, one call per row); an undecided earth edge is classified
(horizon or terminator) at each prior. A row whose NIS is beyond the chi-square gate
(``gate_probability``) is rejected and counted, not used.

:func:`track_rows` runs a filter over the rows from epoch parameters and reports the final
estimate referred back to the tape epoch (formats.md section 4): ``xi(0) = xi(t) - xidot t``,
``s0 = s(t) - sdot t`` (mod 360), with the covariance carried through that linear map;
:func:`rts_smooth` smooths the pass, :func:`consistency` gives the solution's consistency block.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from spintrack.filters.estimation.consistency import mean_bounds95, nees_summary, nis_summary, whiteness
from spintrack.filters.estimation.kalman import joseph_update, wrap180
from spintrack.filters.explorer.sun_earth_model import (ALL_PARAMS, KIND_AMPLITUDE, KIND_EARTH, KIND_NAMES,
                                                        SunEarthLayout, SunEarthProcessNoise, SunEarthRows,
                                                        epoch_estimate, full_vector, kernel_key, measurement_model,
                                                        params_from_vector, row_kernels, state_at)
from spintrack.models.attitude_explorer import ExplorerSpin
from spintrack.models.sensors.earth_sensor import EARTH_DEFAULTS, HORIZON, TERMINATOR, limb_contact_sunlit
from spintrack.models.sensors.sun_sensor import CALIBRATION_DEFAULTS


# ------------------------------------------------------------------ settings
@dataclass(frozen=True)
class SunEarthSettings:
    kind: str = "ekf"                          # "ekf" or "ukf"
    sun_sigma_s: float = 2e-3                  # config [sensor] sun_sigma_ms / 1000
    earth_sigma_s: float = 5e-3                # config [sensor] earth_sigma_ms / 1000
    amplitude_sigma: float = 0.03              # config [sensor] amplitude_sigma (relative: sigma in cosine = this x cos)
    terminator_sigma_s: float | None = None    # terminator edges (default earth_sigma_s)
    gate_probability: float = 0.9999           # chi-square gate on the NIS (1 dof): 15.1
    process: SunEarthProcessNoise = field(default_factory=SunEarthProcessNoise)
    ukf_alpha: float = 1e-3
    ukf_beta: float = 2.0
    ukf_kappa: float | None = None             # default 3 - n

    @classmethod
    def from_config(cls, config, **kw) -> "SunEarthSettings":
        s = config.sensor
        kw.setdefault("terminator_sigma_s", s.terminator_sigma_ms * 1e-3)
        return cls(sun_sigma_s=s.sun_sigma_ms * 1e-3, earth_sigma_s=s.earth_sigma_ms * 1e-3,
                   amplitude_sigma=s.amplitude_sigma, **kw)

    def terminator_sigma(self) -> float:
        return self.earth_sigma_s if self.terminator_sigma_s is None else self.terminator_sigma_s

    def sigma_of(self, kind: int, channel: int = HORIZON, cos_angle: float | None = None) -> float:
        """Measurement sigma of a row: s for times; for an amplitude, in cosine units, the relative
        ``amplitude_sigma`` times the cosine the amplitude reads (floored at 0.05), since the
        amplitude's error is a fraction of it ("a few percent", seed 000)."""
        if int(kind) == KIND_EARTH and int(channel) == TERMINATOR:
            return self.terminator_sigma()
        if int(kind) == KIND_AMPLITUDE and cos_angle is not None:
            return self.amplitude_sigma * max(float(cos_angle), 0.05)
        return (self.sun_sigma_s, self.amplitude_sigma, self.earth_sigma_s)[int(kind)]



# ------------------------------------------------------------------ the filter
@dataclass
class SunEarthUpdate:
    """One processed row (``used`` False: rejected by the gate)."""
    t: float
    row: int
    kind: int
    channel: int
    innovation: float           # s (times) or cosine (amplitudes)
    S: float                    # innovation variance, same units squared
    nis: float
    used: bool
    k: int                      # index into the history (-1 if not used)

    # compatibility with spintrack.filters.estimation.consistency's field names
    @property
    def source(self) -> str:
        return KIND_NAMES[self.kind]

    @property
    def slit(self) -> int:
        return self.channel


class SunEarthFilter:
    """EKF or UKF over a :class:`SunEarthLayout`; :meth:`step` processes one row.

    ``fixed``: every parameter of :data:`ALL_PARAMS` not in the state (epoch
    values; fixed rates drive their angles). ``x0, P0``: the state at time
    ``t0`` (angles at ``t0``). ``model``: default :func:`measurement_model` of ``fixed``."""

    def __init__(self, layout: SunEarthLayout, t0: float, x0, P0, settings: SunEarthSettings,
                 fixed: Mapping | None = None, model=None):
        from scipy.stats import chi2

        self.layout = layout
        self.settings = settings
        self.fixed = {**CALIBRATION_DEFAULTS, **EARTH_DEFAULTS, **ExplorerSpin.defaults, **dict(fixed or {})}
        self.model = measurement_model(self.fixed) if model is None else model
        self.t = float(t0)
        self.x = np.asarray(x0, dtype=float).copy()
        self.x[layout.i_s] %= 360.0
        P0 = np.asarray(P0, dtype=float)
        self.P = 0.5 * (P0 + P0.T)
        self.gate = float(chi2.ppf(settings.gate_probability, 1))
        self.updates: list[SunEarthUpdate] = []
        self.n_rejected = 0
        self.update_seconds = 0.0
        self.I = np.eye(layout.n)
        self.history = {"t": [self.t], "x_prior": [self.x.copy()], "P_prior": [self.P.copy()],
                        "x_post": [self.x.copy()], "P_post": [self.P.copy()]}
        if settings.kind == "ukf":
            from filterpy.kalman import MerweScaledSigmaPoints

            n = layout.n
            kappa = 3.0 - n if settings.ukf_kappa is None else settings.ukf_kappa
            self.points = MerweScaledSigmaPoints(n, alpha=settings.ukf_alpha, beta=settings.ukf_beta, kappa=kappa)
        elif settings.kind != "ekf":
            raise ValueError(f"filter kind must be 'ekf' or 'ukf', got {settings.kind!r}")

    # ------------------------------------------------------------ propagation
    def predict(self, t: float) -> None:
        """Prior at ``t``: the transition of the angles by their rates, Q in physical units."""
        dt = float(t) - self.t
        if dt == 0.0:
            return
        L = self.layout
        F = L.transition(dt)
        self.x = F @ self.x + L.drift(dt, self.fixed)
        self.x[L.i_s] %= 360.0
        P = F @ self.P @ F.T + L.process_covariance(self.settings.process, dt)
        self.P = 0.5 * (P + P.T)
        self.t = float(t)

    def epoch_estimate(self) -> tuple[dict, np.ndarray]:
        """Every parameter referred back to t = 0 (s0 in [0, 360)) and the state covariance there."""
        return epoch_estimate(self.layout, self.t, self.x, self.P, self.fixed)

    # ------------------------------------------------------------ measurement
    def _row_args(self, rows: SunEarthRows, i: int):
        amp = float(rows.amplitude[i])
        return (self.t, float(rows.t[i]), rows.sun_unit[i], rows.earth_vector_er[i], amp if np.isfinite(amp) else 0.0)

    def decide_channel(self, rows: SunEarthRows, i: int) -> int:
        """Horizon or terminator for an undecided earth edge at the prior (as
        :meth:`EarthSensor.classify_edges <spintrack.models.sensors.earth_sensor.EarthSensor.classify_edges>`):
        a horizon only if the limb point the field touches is lit; the channel with the smaller |time residual| wins."""
        q = full_vector(self.layout, self.x, self.fixed)
        args = self._row_args(rows, i)
        r = np.array([float(row_kernels(KIND_EARTH, ch, self.layout.free, self.model)[0](self.x, q, *args)[0])
                      for ch in (HORIZON, TERMINATOR)])
        p = params_from_vector(q, self.t)
        M = np.asarray(self.model.matrix({k: float(v) for k, v in p.items()}, float(rows.t[i])))
        ok = bool(limb_contact_sunlit(M[0], rows.earth_vector_er[i], rows.sun_unit[i],
                                      float(p["earth_field_radius_deg"]))[0])
        cost = np.abs(r)
        if not ok:
            cost[HORIZON] = np.inf
        return int(np.argmin(cost))

    def step(self, rows: SunEarthRows, i: int) -> SunEarthUpdate:
        """Propagate to row ``i`` and update with it (EKF Joseph form or UKF); gate on the NIS."""
        clock = time.perf_counter()
        self.predict(rows.t[i])
        kind = int(rows.kind[i])
        channel = int(rows.channel[i]) if kind == KIND_EARTH else 0
        if kind == KIND_EARTH and channel < 0:
            channel = self.decide_channel(rows, i)
        L = self.layout
        q = full_vector(L, self.x, self.fixed)
        cos_read = None
        if kind == KIND_AMPLITUDE:
            gain = q[ALL_PARAMS.index("sun_gain")] * (1.0 + q[ALL_PARAMS.index("sun_gain_drift_per_day")]
                                                       * float(rows.t[i]) / 86400.0)
            cos_read = float(rows.amplitude[i]) / gain
        R = self.settings.sigma_of(kind, channel, cos_read) ** 2
        args = self._row_args(rows, i)
        jac_kernel, sigma_kernel = row_kernels(*kernel_key(kind, channel), L.free, self.model)
        x_prior, P_prior = self.x, self.P
        if self.settings.kind == "ekf":
            r, jac = jac_kernel(self.x, q, *args)
            H = -np.asarray(jac)                         # h = z - r: dh/dx = -dr/dx
            y = float(r)
            S = float(H @ P_prior @ H + R)
        else:
            y, S, K = self._ukf_innovation(sigma_kernel, q, args, R)
        nis = y * y / S
        used = bool(np.isfinite(nis) and nis <= self.gate)
        k = -1
        if used:
            if self.settings.kind == "ekf":
                x, P = joseph_update(x_prior, P_prior, H, y, S, R, self.I)
            else:
                x = x_prior + K * y
                P = P_prior - S * np.outer(K, K)
                P = 0.5 * (P + P.T)
            x[L.i_s] %= 360.0
            h = self.history
            h["t"].append(self.t)
            h["x_prior"].append(x_prior)
            h["P_prior"].append(P_prior)
            h["x_post"].append(x)
            h["P_post"].append(P)
            k = len(h["t"]) - 1
            self.x, self.P = x, P
        else:
            self.n_rejected += 1
        up = SunEarthUpdate(t=self.t, row=int(rows.row[i]), kind=kind, channel=channel, innovation=y, S=S,
                            nis=float(nis), used=used, k=k)
        self.updates.append(up)
        self.update_seconds += time.perf_counter() - clock
        return up

    def _ukf_innovation(self, kernel, q, args, R):
        """Unscented innovation of one row: the full nonlinear residual at each of filterpy's
        Merwe scaled sigma points (one vmapped jax call), filterpy's unscented_transform."""
        from filterpy.kalman import unscented_transform

        L = self.layout
        sig = self.points.sigma_points(self.x, self.P)
        zs = -np.asarray(kernel(sig, q, *args))[:, None]        # predicted minus observed, per point
        Wm, Wc = self.points.Wm, self.points.Wc
        zp, S = unscented_transform(zs, Wm, Wc, np.array([[R]]))
        dx = sig - self.x
        dx[:, L.i_s] = wrap180(dx[:, L.i_s])
        Pxz = (Wc[:, None] * dx).T @ (zs - zp)
        S = float(S[0, 0])
        return float(-zp[0]), S, Pxz[:, 0] / S

    def run(self, rows: SunEarthRows, on_update: Callable | None = None) -> "SunEarthFilter":
        for i in range(len(rows)):
            up = self.step(rows, i)
            if on_update is not None:
                on_update(up, self)
        return self



# ------------------------------------------------------------------ smoother
def rts_smooth(layout: SunEarthLayout, history: Mapping) -> dict:
    """Rauch-Tung-Striebel smoother over the stored prior/posterior pairs:
    :func:`spintrack.filters.estimation.kalman.rts_recursion` with this layout's F."""
    from spintrack.filters.estimation.kalman import rts_recursion

    t = np.asarray(history["t"])
    out = rts_recursion(lambda k: layout.transition(t[k + 1] - t[k]), history["x_prior"], history["P_prior"],
                        history["x_post"], history["P_post"], layout.i_s, reduce_angle=True)
    return {"t": t, **out}


# ------------------------------------------------------------------ results and consistency
@dataclass
class SunEarthResult:
    layout: SunEarthLayout
    kind: str
    parameters: dict                     # final estimate referred to the epoch
    covariance: np.ndarray               # over layout.free, at the epoch
    final_t: float
    final_x: np.ndarray                  # state at final_t
    final_P: np.ndarray
    updates: list
    history: dict
    n_rows: int
    n_rejected: int
    seconds_per_update: float
    fixed: dict
    smoothed_parameters: dict | None = None
    smoothed_covariance: np.ndarray | None = None
    smoothed: dict | None = None

    def sigma(self, smoothed: bool = False) -> dict:
        P = self.smoothed_covariance if smoothed else self.covariance
        return {k: float(math.sqrt(max(P[i, i], 0.0))) for i, k in enumerate(self.layout.free)}


def track_rows(rows: SunEarthRows, free: Sequence[str], initial_params: Mapping, initial_cov, settings: SunEarthSettings,
               t0: float | None = None, smooth: bool = False, on_update: Callable | None = None,
               model=None) -> SunEarthResult:
    """Run a filter over ``rows`` from epoch parameters ``initial_params`` (constant rates; the
    state starts at ``t0``, default the first row) with covariance ``initial_cov`` over the layout's
    state at ``t0``."""
    layout = SunEarthLayout(free)
    t0 = float(rows.t[0]) if t0 is None else float(t0)
    fixed = {**CALIBRATION_DEFAULTS, **EARTH_DEFAULTS, **ExplorerSpin.defaults,
             **{k: float(v) for k, v in initial_params.items() if k in ALL_PARAMS}}
    f = SunEarthFilter(layout, t0, state_at(layout, fixed, t0), initial_cov, settings, fixed, model)
    f.run(rows, on_update)
    params, cov = f.epoch_estimate()
    n_used = sum(1 for u in f.updates if u.used)
    res = SunEarthResult(layout=layout, kind=settings.kind, parameters=params, covariance=cov, final_t=f.t,
                         final_x=f.x.copy(), final_P=f.P.copy(), updates=f.updates, history=f.history,
                         n_rows=len(rows), n_rejected=f.n_rejected,
                         seconds_per_update=f.update_seconds / max(len(f.updates), 1), fixed=f.fixed)
    if smooth and n_used > 0:
        sm = rts_smooth(layout, f.history)
        k = 1                                      # the first update (index 0: the initial prior)
        res.smoothed = sm
        res.smoothed_parameters, res.smoothed_covariance = epoch_estimate(layout, sm["t"][k], sm["x"][k], sm["P"][k],
                                                                          f.fixed)
    return res


def state_errors(result: SunEarthResult, truth_state: Callable, smoothed: bool = False):
    """(errors (K, n), covariances (K, n, n)) of the posterior (or smoothed) states at each used
    update against ``truth_state(t) -> state vector`` (:func:`truth_from_params` for a
    constant-rate truth); ``s`` compared modulo 360."""
    h = result.history
    xs = result.smoothed["x"] if smoothed else h["x_post"]
    Ps = result.smoothed["P"] if smoothed else h["P_post"]
    i_s = result.layout.i_s
    errs, covs = [], []
    for k in range(1, len(h["t"])):
        e = np.asarray(xs[k]) - np.asarray(truth_state(h["t"][k]))
        e[i_s] = wrap180(e[i_s])
        errs.append(e)
        covs.append(Ps[k])
    return np.array(errs).reshape(-1, result.layout.n), np.array(covs).reshape(-1, result.layout.n, result.layout.n)


def truth_from_params(layout: SunEarthLayout, params: Mapping) -> Callable:
    """``t -> state`` of a constant-rate truth (spintrack-truth/1 parameters)."""
    full = {**CALIBRATION_DEFAULTS, **EARTH_DEFAULTS, **ExplorerSpin.defaults, **{k: float(v) for k, v in params.items()
                                                                                  if isinstance(v, (int, float))}}
    return lambda t: state_at(layout, full, t)


def consistency(result: SunEarthResult, errors=None, covariances=None, window: int = 100, lags: int = 20) -> dict:
    """The solution's ``consistency`` block: NIS over the used rows (1 dof, formats.md section 4),
    per kind, whiteness of the normalised innovations, and NEES when errors are given."""
    used = [u for u in result.updates if u.used]
    nis = np.array([u.nis for u in used])
    out = nis_summary(nis, 1, window)
    z = np.array([u.innovation / math.sqrt(u.S) for u in used])
    out["whiteness"] = whiteness(z, lags) if z.size > 3 else {}
    per = []
    for kind, name in enumerate(KIND_NAMES):
        sel = [u for u in used if u.kind == kind]
        if not sel:
            continue
        zk = np.array([u.innovation / math.sqrt(u.S) for u in sel])
        entry = {"kind": name, "n": len(sel), "nis_mean": float(np.mean(zk ** 2)),
                 "nis_bounds95": mean_bounds95(len(sel), 1), "normalised_mean": float(zk.mean()),
                 "normalised_mean_standard_error": float(1.0 / math.sqrt(len(sel)))}
        if kind == KIND_EARTH:
            entry["terminator"] = int(sum(1 for u in sel if u.channel == TERMINATOR))
        per.append(entry)
    out["per_kind"] = per
    out["rejected"] = int(result.n_rejected)
    if errors is not None and len(errors):
        out.update(nees_summary(errors, covariances))
        out["nees_bounds95_indicative"] = mean_bounds95(len(errors), result.layout.n)
    return out
