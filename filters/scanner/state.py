"""The star-scanner filter's state: which parameters it holds, how they propagate, process noise, settings.

The state (seed 001, Chapter 3 I.A, fixed-axis model) is the free parameters of
:func:`spintrack.filters.estimation.parameters.model_parameters` in that order (:class:`Layout`): the axis
angles ``xi1_deg``, ``xi2_deg``, the azimuth Taylor terms of :data:`CHAIN` *about the state's time* (the free
ones a prefix of the chain; the fixed tail keeps its value and is carried along exactly) and the slit angles.
Over ``dt`` the azimuth terms follow the Taylor shift (:func:`taylor_shift`, exact for the cubic azimuth), the
axis and slit angles are random walks (:class:`ProcessNoise`; the axis default is the report's drift, 14 arcmin
in 28 days). Used by the tracking engine, :mod:`~spintrack.filters.scanner.scan_engine`; docs/sequential.md has the
model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from spintrack.filters.estimation import parameters
from spintrack.models.attitude import FixedAxis


CHAIN = ("s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3")
ARCSEC_DEG = 1.0 / 3600.0
DRIFT_ARCSEC_PER_SQRT_H = 14.0 * 60.0 / math.sqrt(28.0 * 24.0)   # Chapter 3 II.B: < 14 arcmin in 28 days
# the spin acceleration's random walk: Table 3-VI's jerk (2.2e-9 deg/s^3) changes sddot by 8e-6 deg/s^2 an hour
ACCEL_DEG_S2_PER_SQRT_H = 1e-5
# relinearisation tolerances (deg, deg/s, ...): second-order term of the transit time below ~1e-8 s
RELINEARISE = {"xi1_deg": 1e-2, "xi2_deg": 1e-2, "s0_deg": 1e-2, "sdot_deg_s": 5e-3, "sddot_deg_s2": 5e-4,
               "sdddot_deg_s3": 5e-5, "gamma_deg": 1e-2, "sigma_deg": 1e-2, "epsilon_deg": 1e-2}


def taylor_shift(n: int, tau: float) -> np.ndarray:
    """(n, n) Taylor shift: terms about t -> terms about t + tau,
    ``M[m, k] = tau^(k-m) / (k-m)!`` (:func:`spintrack.filters.estimation.parameters._shift_matrix`)."""
    t2 = tau * tau / 2.0
    M = np.array([[1.0, tau, t2, t2 * tau / 3.0], [0.0, 1.0, tau, t2], [0.0, 0.0, 1.0, tau], [0.0, 0.0, 0.0, 1.0]])
    return M[:n, :n]


# ------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class ProcessNoise:
    """Random-walk process noise in physical units.

    ``axis_arcsec_per_sqrt_h``: xi1, xi2 (default: the report's drift, 32.4 arcsec/sqrt(h));
    ``slit_arcsec_per_sqrt_h``: Gamma, sigma, epsilon; ``rate_deg_s_per_sqrt_h``: the spin rate ``sdot_deg_s``
    (deg/s per sqrt(h)); ``accel_deg_s2_per_sqrt_h``: the spin acceleration ``sddot_deg_s2`` (deg/s^2 per
    sqrt(h); default :data:`ACCEL_DEG_S2_PER_SQRT_H`: an eclipse spin-up whose acceleration changes, Table 3-VI's
    jerk, is followed over hours; over one data set the walk moves the transit times by ~0.1 us). Each applies
    only when its parameter is in the state. The azimuth-rate walks add on the diagonal of the terms about the
    engine's reference time (the first pulse of each data set; docs/sequential.md section 1)."""

    axis_arcsec_per_sqrt_h: float = DRIFT_ARCSEC_PER_SQRT_H
    slit_arcsec_per_sqrt_h: float = 0.0
    rate_deg_s_per_sqrt_h: float = 0.0
    accel_deg_s2_per_sqrt_h: float = ACCEL_DEG_S2_PER_SQRT_H

    @classmethod
    def none(cls) -> "ProcessNoise":
        return cls(0.0, 0.0, 0.0, 0.0)

    @classmethod
    def configured(cls, track=None, **given) -> "ProcessNoise":
        """Each walk from ``given`` (a field name -> value; None: not given), else from the configuration's
        ``[track]`` (``track``: :class:`spintrack.filters.io.config.TrackConfig`, its ranges checked on
        read), else the default: how ``spintrack track`` and a campaign's track stage choose it."""
        keys = {"axis_arcsec_per_sqrt_h": "axis_noise_arcsec_per_sqrt_h",
                "slit_arcsec_per_sqrt_h": "slit_noise_arcsec_per_sqrt_h",
                "rate_deg_s_per_sqrt_h": "rate_noise_deg_s_per_sqrt_h",
                "accel_deg_s2_per_sqrt_h": "accel_noise_deg_s2_per_sqrt_h"}
        values = {}
        for field_name, config_key in keys.items():
            value = given.get(field_name)
            if value is None and track is not None:
                value = getattr(track, config_key)
            if value is not None:
                values[field_name] = float(value)
        return cls(**values)

    def q_diag(self, layout: "Layout") -> np.ndarray:
        """The random walks' variance per second over the state (``layout.free``), deg^2/s (axis, slits),
        (deg/s)^2/s (``sdot_deg_s``), (deg/s^2)^2/s (``sddot_deg_s2``)."""
        q = np.zeros(layout.n)
        q[layout.axis_idx] = (self.axis_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
        q[layout.slit_idx] = (self.slit_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
        q[layout.rate_idx] = self.rate_deg_s_per_sqrt_h ** 2 / 3600.0
        q[layout.accel_idx] = self.accel_deg_s2_per_sqrt_h ** 2 / 3600.0
        return q


@dataclass(frozen=True)
class FilterSettings:
    kind: str = "ekf"                      # "ekf" or "ukf"
    sigma_us: float = 30.0                 # timing noise of a transit (config [sensor] transit_sigma_us)
    gate_probability: float = 0.999        # chi-square gate on the NIS (1 dof)
    window_min_s: float = 300e-6           # smallest association half-window
    process: ProcessNoise = field(default_factory=ProcessNoise)
    divergence_window: int = 50            # updates in the windowed NIS test
    divergence_probability: float = 1e-6   # two-sided tail of the windowed NIS bound that declares divergence
    starve_scans: float = 3.0              # no association over this many spin periods while transits passed
    clutter_test: bool = True              # the best candidate must beat the measured clutter density
    width_test: bool = True                # pulse width joins the likelihood (learned per source/slit and for clutter)
    blend_test: bool = True                # a pulse at a predicted blend (two sources, one slit) is not used
    min_source_posterior: float = 0.95     # a (source, slit) is used only while a pulse in its gate is its own
                                           # with at least this probability (its P_D against the clutter rate)
    ukf_alpha: float = 1e-3
    ukf_beta: float = 2.0
    ukf_kappa: float | None = None         # default 3 - n


class Layout:
    """Which parameters are in the state, in :func:`spintrack.filters.estimation.parameters.model_parameters` order."""

    def __init__(self, free: Sequence[str], model=FixedAxis):
        if model is not FixedAxis:
            raise ValueError("the sequential filters support the fixed-axis model only")
        names = parameters.model_parameters(model)
        unknown = [k for k in free if k not in names]
        if unknown:
            raise KeyError(f"unknown free parameter(s) {', '.join(unknown)}; known: {', '.join(names)}")
        self.names = names
        self.free = tuple(k for k in names if k in free)
        self.chain_free = tuple(k for k in CHAIN if k in self.free)
        if self.chain_free != CHAIN[:len(self.chain_free)]:
            raise ValueError(f"the free azimuth terms must be a prefix of {', '.join(CHAIN)} (got "
                             f"{', '.join(self.chain_free)})")
        self.n = len(self.free)
        self.index = {k: i for i, k in enumerate(self.free)}
        self.i_chain = np.array([self.index[k] for k in self.chain_free], dtype=int)
        self.nc = len(self.chain_free)
        self.i_s = self.index.get("s0_deg")
        self.axis_idx = [self.index[k] for k in ("xi1_deg", "xi2_deg") if k in self.index]
        self.slit_idx = [self.index[k] for k in ("gamma_deg", "sigma_deg", "epsilon_deg") if k in self.index]
        self.rate_idx = [self.index[k] for k in ("sdot_deg_s",) if k in self.index]
        self.accel_idx = [self.index[k] for k in ("sddot_deg_s2",) if k in self.index]
        self.tol = np.array([RELINEARISE[k] for k in self.free])


# ------------------------------------------------------------------ filter state
@dataclass
class State:
    """Estimate at time ``t``: ``x`` over ``layout.free`` (azimuth terms about ``t``),
    covariance ``P``, and every parameter (``chain`` all four terms about ``t``)."""

    t: float
    x: np.ndarray
    P: np.ndarray
    fixed: dict                 # non-chain parameters not in the state
    chain: np.ndarray           # (4,) azimuth terms about t

    def params(self, layout: Layout) -> dict:
        """Every parameter with the azimuth terms about ``self.t``."""
        p = dict(self.fixed)
        for i, k in enumerate(layout.free):
            p[k] = float(self.x[i])
        for j, k in enumerate(CHAIN):
            p[k] = float(self.chain[j])
        return p


def state_from_epoch(layout: Layout, params: Mapping, cov: np.ndarray, t: float) -> State:
    """A state at time ``t`` from epoch-referred parameters and their covariance (over ``layout.free``)."""
    chain0 = np.array([float(params.get(k, 0.0)) for k in CHAIN])
    M = taylor_shift(4, t)
    chain = M @ chain0
    chain[0] %= 360.0
    T = np.eye(layout.n)
    if layout.nc:
        T[np.ix_(layout.i_chain, layout.i_chain)] = M[:layout.nc, :layout.nc]
    x = np.array([float(params[k]) for k in layout.free])
    x[layout.i_chain] = chain[:layout.nc]
    fixed = {k: float(params.get(k, FixedAxis.defaults.get(k, 0.0))) for k in layout.names
             if k not in layout.free and k not in CHAIN}
    P = T @ np.asarray(cov, dtype=float) @ T.T
    return State(t=float(t), x=x, P=0.5 * (P + P.T), fixed=fixed, chain=chain)


def epoch_estimate(layout: Layout, st: State) -> tuple[dict, np.ndarray]:
    """Parameters and covariance referred back to t = 0 (s0 in [0, 360))."""
    M = taylor_shift(4, -st.t)
    chain0 = M @ st.chain
    T = np.eye(layout.n)
    if layout.nc:
        T[np.ix_(layout.i_chain, layout.i_chain)] = M[:layout.nc, :layout.nc]
    p = st.params(layout)
    for j, k in enumerate(CHAIN):
        p[k] = float(chain0[j])
    p["s0_deg"] %= 360.0
    P = T @ st.P @ T.T
    return p, 0.5 * (P + P.T)


def transition(layout: Layout, dt: float) -> np.ndarray:
    """F over the state for a step ``dt`` (the chain block of the Taylor shift)."""
    F = np.eye(layout.n)
    if layout.nc:
        F[np.ix_(layout.i_chain, layout.i_chain)] = taylor_shift(4, dt)[:layout.nc, :layout.nc]
    return F


def process_covariance(layout: Layout, noise: ProcessNoise, dt: float) -> np.ndarray:
    """Q over ``dt``: the random walks of :meth:`ProcessNoise.q_diag` on the diagonal."""
    return np.diag(noise.q_diag(layout) * abs(dt))
