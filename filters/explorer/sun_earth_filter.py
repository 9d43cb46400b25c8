"""Sequential EKF / UKF over Explorer XI's sun-sensor and earth-sensor rows (issue 7; seed 000).

The Kalman machinery is the slit filter's (:mod:`spintrack.filters.scanner.filter`): the
scalar Joseph update :func:`spintrack.filters.estimation.kalman.joseph_update`, filterpy's
:class:`MerweScaledSigmaPoints` and :func:`unscented_transform` for the UKF,
a Rauch-Tung-Striebel smoother of the same form as
:func:`spintrack.filters.scanner.results.rts_smooth` (that one hard-codes the slit layout's
transition, so the same recursion is written here over this layout's
``F``), consistency statistics from :mod:`spintrack.filters.estimation.consistency`. What is
pluggable is the measurement model and the state.

State (at the time of the last update, :class:`SunEarthLayout`), a subset of
:data:`STATE_ORDER`:

* ``xi1_deg, xi2_deg``: the angular momentum's angles *now*
  (:class:`spintrack.models.attitude_explorer.ExplorerSpin`, third row of H);
* ``xi1dot_deg_day, xi2dot_deg_day``: their rates, a constant-velocity
  model driven by a white "precession acceleration" (Moore: ~1 deg/day from
  drag and gravity-gradient torques, Explorer IV 10x that; "Determining the
  Orientation");
* ``s0_deg, sdot_deg_s``: the spin azimuth now and its rate (Moore's
  omega t; a Taylor chain, as the slit filter's azimuth terms);
* optional ``sun_gain, sun_gain_drift_per_day`` (the calibration, which
  "will undoubtedly change with time") and ``earth_field_radius_deg``.

``xi1, xi2, s0`` must be in the state; a rate that is not is carried at its
fixed value (an affine transition). Every other ExplorerSpin / calibration
parameter (nutation, roll, the calibration exponent) stays at its fixed
value.

Transition over ``dt`` seconds: ``xi += xidot dt / 86400``, ``s += sdot dt``
(``s`` reduced to [0, 360)), everything else constant. Process noise, in
physical units (:class:`SunEarthProcessNoise`): a random walk on the axis
angles (arcsec per sqrt(hour)), a random walk on the precession rates
((deg/day) per sqrt(day)) integrated into the angles (the continuous
white-acceleration model, ``q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``), a white
spin acceleration ((deg/s) per sqrt(s)) integrated into ``s``, and random
walks on the calibration gain (per sqrt(day)) and the field radius.

Measurements (Moore, Appendix IV "Examination"; each row one scalar):

* solar transit (``KIND_SUN``): ``g = j4 . S`` (the fan plane,
  :func:`spintrack.models.sensors.sun_sensor.sun_constraint`); the residual in time is
  the batch solver's ``r = g / (dg/dt)`` at the observed time (one Newton
  step, Moore's ``Delta t = -s . o / s . o-dot``);
* sun amplitude (``KIND_AMPLITUDE``): in cosine, ``r = k - i4 . S`` with
  ``k`` the amplitude through the calibration curve
  (:func:`spintrack.models.sensors.sun_sensor.cos_from_amplitude`, "Processing") and
  ``i4 . S`` at the spike time (stationary there, so the timing noise enters
  at second order only);
* earth edge (``KIND_EARTH``): ``r = g / (dg/dt)`` of
  :func:`spintrack.models.sensors.earth_sensor.earth_constraint` for the row's
  channel (0 horizon: Moore's ``Delta t = (cos rho - e . o) / e . o-dot``,
  here with the field radius, ``cos(rho + alpha)``; 1 terminator). A row with
  channel ``-1`` is decided at the prior as
  :meth:`EarthSensor.classify_edges` does ("the method is capable of
  deciding which and using the datum appropriately").

The residual of every kind is one jitted jax function of the full parameter
vector (:data:`ALL_PARAMS`, epoch-referred inside so that roll, nutation
and the calibration drift see absolute time), with ``jax.jacfwd`` for the
EKF's Jacobian (one call per row) and ``jax.vmap`` over the sigma points for
the UKF (one call per row). A row whose NIS is beyond the chi-square gate
(``gate_probability``) is rejected and counted, not used.

The final estimate is reported referred back to the tape epoch (formats.md
section 4): ``xi(0) = xi(t) - xidot t``, ``s0 = s(t) - sdot t`` (mod 360),
with the covariance carried through that linear map.

>>> layout = SunEarthLayout(("xi1_deg", "xi2_deg", "xi1dot_deg_day", "xi2dot_deg_day", "s0_deg", "sdot_deg_s"))
>>> F = layout.transition(3600.0)
>>> float(F[0, 2]), float(F[4, 5])          # one hour: 1/24 day of precession, 3600 s of spin
(0.041666666666666664, 3600.0)
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Mapping, Sequence

import numpy as np

from spintrack.filters.estimation.consistency import mean_bounds95, nees_summary, nis_summary, whiteness
from spintrack.filters.estimation.kalman import joseph_update, wrap180
from spintrack.models.attitude_explorer import DAY_S, ExplorerSpin
from spintrack.models.sensors.earth_sensor import EARTH_DEFAULTS, HORIZON, TERMINATOR, limb_contact_sunlit
from spintrack.models.sensors.sun_sensor import CALIBRATION_DEFAULTS

class FlatExplorerSpin(ExplorerSpin):
    """:class:`ExplorerSpin` without nutation and roll: ``M = R3(s) H(xi(t))`` (R1(0) = I and
    R3(s - phi) R3(phi) = R3(s)). The same matrix in a smaller jax graph (compiles and runs
    several times faster); the filter uses it when nutation and roll are fixed at zero."""

    name = "explorer-spin-flat"

    @classmethod
    def matrix(cls, p: Mapping, t):
        from spintrack.models.frames import H_matrix, R_matrix

        xi1, xi2 = cls.xi_deg(p, t)
        return R_matrix(cls.azimuth_deg(p, t)) @ H_matrix(xi1, xi2)


NUTATION_ROLL = ("nutation_deg", "roll_deg", "roll_amplitude_deg")


def measurement_model(fixed: Mapping):
    """:class:`FlatExplorerSpin` when nutation and roll are zero, else :class:`ExplorerSpin`."""
    return FlatExplorerSpin if all(float(fixed.get(k, 0.0)) == 0.0 for k in NUTATION_ROLL) else ExplorerSpin


KIND_SUN, KIND_AMPLITUDE, KIND_EARTH = 0, 1, 2
KIND_NAMES = ("sun", "amplitude", "earth")
ALL_PARAMS = tuple(ExplorerSpin.parameters) + ("sun_gain", "sun_gain_drift_per_day", "sun_cal_exponent",
                                               "earth_field_radius_deg")
STATE_ORDER = ("xi1_deg", "xi2_deg", "xi1dot_deg_day", "xi2dot_deg_day", "s0_deg", "sdot_deg_s",
               "sun_gain", "sun_gain_drift_per_day", "earth_field_radius_deg")
REQUIRED = ("xi1_deg", "xi2_deg", "s0_deg")
DEFAULT_FREE = ("xi1_deg", "xi2_deg", "xi1dot_deg_day", "xi2dot_deg_day", "s0_deg", "sdot_deg_s")
ARCSEC_DEG = 1.0 / 3600.0


# ------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class SunEarthProcessNoise:
    """Process noise in physical units (defaults and their reasons; docs/sun-earth-filter.md).

    * ``axis_arcsec_per_sqrt_h`` (30): random walk of xi1, xi2 on top of the
      constant-velocity precession. The gravity-gradient torque varies at
      twice the orbital frequency; at 1 deg/day that wobbles the axis by
      ~ rate x period / (4 pi) = 1 deg/day x 0.068 day / 12.6 = 20 arcsec,
      which a random walk covers in a quarter orbit (0.4 h) at
      20 / sqrt(0.4) = 30 arcsec/sqrt(h) (the slit filter's drift default,
      32.4, is of the same size);
    * ``rate_deg_day_per_sqrt_day`` (1.0): random walk of the precession
      rates: the rate may change by its own nominal size (1 deg/day) in a
      day (Moore: the torques and hence the rate are uncertain; use ~10 for
      an Explorer-IV-like 10 deg/day);
    * ``spin_accel_deg_s_per_sqrt_s`` (1e-6): white spin acceleration, the
      spin rate wanders by 3e-4 deg/s (5e-6 of 60 deg/s) in a day (Moore:
      the frequency "will remain constant");
    * ``gain_per_sqrt_day`` (0), ``field_radius_deg_per_sqrt_day`` (0):
      random walks of the calibration gain and of the earth field radius
      (constant by default; the gain drift term models the slow change).
    """

    axis_arcsec_per_sqrt_h: float = 30.0
    rate_deg_day_per_sqrt_day: float = 1.0
    spin_accel_deg_s_per_sqrt_s: float = 1e-6
    gain_per_sqrt_day: float = 0.0
    field_radius_deg_per_sqrt_day: float = 0.0

    @classmethod
    def none(cls) -> "SunEarthProcessNoise":
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)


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


# ------------------------------------------------------------------ rows
@dataclass
class SunEarthRows:
    """Scalar measurements in time order, one per row.

    ``t`` s after the tape epoch; ``kind`` :data:`KIND_SUN` (a solar-transit
    time), :data:`KIND_AMPLITUDE` (the spike's raw ``amplitude`` at ``t``) or
    :data:`KIND_EARTH` (a pulse edge, ``channel`` 0 horizon / 1 terminator /
    -1 decide); ``sun_unit`` (N, 3) the Sun in S1 at ``t``;
    ``earth_vector_er`` (N, 3) spacecraft -> Earth centre in Earth radii (any
    value for sun rows); ``row`` the tape line index (or -1).
    """

    t: np.ndarray
    kind: np.ndarray
    channel: np.ndarray
    sun_unit: np.ndarray
    earth_vector_er: np.ndarray
    amplitude: np.ndarray
    row: np.ndarray | None = None

    def __post_init__(self):
        self.t = np.asarray(self.t, dtype=float)
        n = self.t.size
        self.kind = np.asarray(self.kind, dtype=np.int64).reshape(n)
        self.channel = np.broadcast_to(np.asarray(self.channel, dtype=np.int64), (n,)).copy()
        self.sun_unit = np.broadcast_to(np.asarray(self.sun_unit, dtype=float), (n, 3)).copy()
        self.earth_vector_er = np.broadcast_to(np.asarray(self.earth_vector_er, dtype=float), (n, 3)).copy()
        self.amplitude = np.broadcast_to(np.asarray(self.amplitude, dtype=float), (n,)).copy()
        self.row = np.arange(n) if self.row is None else np.asarray(self.row, dtype=np.int64)
        if np.any(np.diff(self.t) < 0):
            order = np.argsort(self.t, kind="stable")
            for k in ("t", "kind", "channel", "sun_unit", "earth_vector_er", "amplitude", "row"):
                setattr(self, k, getattr(self, k)[order])

    def __len__(self) -> int:
        return int(self.t.size)

    def select(self, mask) -> "SunEarthRows":
        return SunEarthRows(self.t[mask], self.kind[mask], self.channel[mask], self.sun_unit[mask],
                            self.earth_vector_er[mask], self.amplitude[mask], self.row[mask])

    @classmethod
    def concatenate(cls, parts: Sequence["SunEarthRows"]) -> "SunEarthRows":
        return cls(*(np.concatenate([getattr(p, k) for p in parts]) for k in
                     ("t", "kind", "channel", "sun_unit", "earth_vector_er", "amplitude", "row")))


# ------------------------------------------------------------------ layout, transition, process noise
class SunEarthLayout:
    """Which parameters are in the state, in :data:`STATE_ORDER` order; the transition and Q."""

    def __init__(self, free: Sequence[str]):
        unknown = [k for k in free if k not in STATE_ORDER]
        if unknown:
            raise KeyError(f"unknown or non-trackable state parameter(s) {', '.join(unknown)}; "
                           f"known: {', '.join(STATE_ORDER)}")
        missing = [k for k in REQUIRED if k not in free]
        if missing:
            raise ValueError(f"the sun-earth filter needs {', '.join(missing)} in the state")
        self.free = tuple(k for k in STATE_ORDER if k in free)
        self.n = len(self.free)
        self.index = {k: i for i, k in enumerate(self.free)}
        self.i_s = self.index["s0_deg"]
        self.all_index = np.array([ALL_PARAMS.index(k) for k in self.free], dtype=int)
        # (angle, rate, factor seconds -> rate units): the Taylor pairs
        self.pairs = (("xi1_deg", "xi1dot_deg_day", 1.0 / DAY_S), ("xi2_deg", "xi2dot_deg_day", 1.0 / DAY_S),
                      ("s0_deg", "sdot_deg_s", 1.0))

    def transition(self, dt: float) -> np.ndarray:
        """F for a step of ``dt`` seconds (rates in the state couple into their angles)."""
        F = np.eye(self.n)
        for a, r, f in self.pairs:
            if r in self.index:
                F[self.index[a], self.index[r]] = dt * f
        return F

    def drift(self, dt: float, fixed: Mapping) -> np.ndarray:
        """The affine part: angle changes from rates that are fixed, not in the state."""
        b = np.zeros(self.n)
        for a, r, f in self.pairs:
            if r not in self.index:
                b[self.index[a]] = float(fixed.get(r, 0.0)) * dt * f
        return b

    def process_covariance(self, noise: SunEarthProcessNoise, dt: float) -> np.ndarray:
        """Q over ``dt`` seconds (continuous-time models, SunEarthProcessNoise)."""
        dt = abs(float(dt))
        Q = np.zeros((self.n, self.n))
        idx = self.index
        q_axis = (noise.axis_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0       # deg^2 / s
        q_rate = noise.rate_deg_day_per_sqrt_day ** 2 / DAY_S                     # (deg/day)^2 / s
        q_spin = noise.spin_accel_deg_s_per_sqrt_s ** 2                           # (deg/s)^2 / s
        for a, r, f in self.pairs[:2]:
            Q[idx[a], idx[a]] += q_axis * dt
            if r in idx:
                ia, ir = idx[a], idx[r]
                Q[ir, ir] += q_rate * dt
                Q[ia, ir] += q_rate * f * dt * dt / 2.0
                Q[ir, ia] = Q[ia, ir]
                Q[ia, ia] += q_rate * f * f * dt ** 3 / 3.0
        if "sdot_deg_s" in idx:
            ia, ir = idx["s0_deg"], idx["sdot_deg_s"]
            Q[ir, ir] += q_spin * dt
            Q[ia, ir] += q_spin * dt * dt / 2.0
            Q[ir, ia] = Q[ia, ir]
            Q[ia, ia] += q_spin * dt ** 3 / 3.0
        if "sun_gain" in idx:
            Q[idx["sun_gain"], idx["sun_gain"]] += noise.gain_per_sqrt_day ** 2 * dt / DAY_S
        if "earth_field_radius_deg" in idx:
            i = idx["earth_field_radius_deg"]
            Q[i, i] += noise.field_radius_deg_per_sqrt_day ** 2 * dt / DAY_S
        return Q

    def to_epoch(self, t: float) -> np.ndarray:
        """T such that the epoch-referred state is ``T x`` (plus the fixed-rate drift back): F(-t)."""
        return self.transition(-float(t))


# ------------------------------------------------------------------ the measurement model (jax)
def _params_from_vector(q, t_state):
    """Parameter dict (epoch-referred) from the full vector ``q`` over ALL_PARAMS with the angles
    xi1, xi2, s0 given at ``t_state``: ``xi(0) = xi - xidot t/day``, ``s0 = s - sdot t``."""
    p = {k: q[i] for i, k in enumerate(ALL_PARAMS)}
    i = ALL_PARAMS.index
    p["xi1_deg"] = q[i("xi1_deg")] - q[i("xi1dot_deg_day")] * t_state / DAY_S
    p["xi2_deg"] = q[i("xi2_deg")] - q[i("xi2dot_deg_day")] * t_state / DAY_S
    p["s0_deg"] = q[i("s0_deg")] - q[i("sdot_deg_s")] * t_state
    return p


def row_residual(q, t_state, t_obs, kind, channel, sun_unit, earth_vector_er, amplitude, model=ExplorerSpin):
    """Observed minus computed for one row (s for times, cosine for amplitudes), jax-traceable;
    ``kind`` and ``channel`` are Python ints (each combination compiles its own kernel).

    Sun time: ``g / (dg/dt)`` of ``g = j4 . S``; amplitude: ``k - i4 . S``;
    earth edge: ``g / (dg/dt)`` of the earth constraint of ``channel``
    (module docstring; Moore, Appendix IV "Examination"). The horizon is
    :func:`spintrack.models.sensors.earth_sensor.earth_constraint`'s channel 0 written out
    (``o . e - cos(rho + alpha)``, equal to it, tests/test_sun_earth_filter.py) so
    that its kernel does not carry the terminator's 64-point field circle."""
    from spintrack.models.jaxconfig import jax, jnp
    from spintrack.models.sensors.earth_sensor import earth_constraint
    from spintrack.models.sensors.sun_sensor import cos_from_amplitude, sun_constraint

    p = _params_from_vector(q, t_state)
    if kind == KIND_SUN:
        g = lambda t: sun_constraint(model)(p, t, sun_unit, 0)  # noqa: E731
    elif kind == KIND_AMPLITUDE:
        return cos_from_amplitude(p, t_obs, amplitude) - model.matrix(p, t_obs)[0] @ sun_unit
    elif channel == HORIZON:
        D = jnp.sqrt(earth_vector_er @ earth_vector_er)
        cos_limb = jnp.cos(jnp.arcsin(1.0 / D) + jnp.radians(p["earth_field_radius_deg"]))
        g = lambda t: model.matrix(p, t)[0] @ earth_vector_er / D - cos_limb  # noqa: E731
    else:
        pe = dict(p, sun_unit=sun_unit)
        g = lambda t: earth_constraint(model)(pe, t, earth_vector_er, TERMINATOR)  # noqa: E731
    value, rate = jax.value_and_grad(g)(t_obs)
    return value / rate


@lru_cache(maxsize=None)
def _kernels(kind: int, channel: int, free: tuple, model=ExplorerSpin):
    """Jitted ``(r, dr/dx)`` (jax.jacfwd over the state ``x`` of the layout ``free``, the other
    parameters in ``q``) and ``r`` over stacked states (sigma points, jax.vmap) for one measurement
    kind (and earth channel); compiled once each."""
    from spintrack.models.jaxconfig import jax

    idx = np.array([ALL_PARAMS.index(k) for k in free], dtype=int)

    def r(x, q, t_state, t_obs, sun, d, amp):
        return row_residual(q.at[idx].set(x), t_state, t_obs, kind, channel, sun, d, amp, model)

    def r_and_jac(x, q, t_state, t_obs, sun, d, amp):
        return r(x, q, t_state, t_obs, sun, d, amp), jax.jacfwd(r)(x, q, t_state, t_obs, sun, d, amp)

    return jax.jit(r_and_jac), jax.jit(jax.vmap(r, in_axes=(0, None, None, None, None, None, None)))


def kernel_key(kind: int, channel: int) -> tuple:
    return (int(kind), int(channel) if kind == KIND_EARTH else 0)


def full_vector(layout: SunEarthLayout, x: np.ndarray, fixed: Mapping) -> np.ndarray:
    """The ALL_PARAMS vector: fixed values, the state's entries over them."""
    q = np.array([float(fixed.get(k, 0.0)) for k in ALL_PARAMS])
    q[layout.all_index] = x
    return q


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
        :meth:`EarthSensor.classify_edges`): a horizon only if the limb point the
        field touches is lit; the channel with the smaller |time residual| wins."""
        q = full_vector(self.layout, self.x, self.fixed)
        args = self._row_args(rows, i)
        r = np.array([float(_kernels(KIND_EARTH, ch, self.layout.free, self.model)[0](self.x, q, *args)[0])
                      for ch in (HORIZON, TERMINATOR)])
        p = _params_from_vector(q, self.t)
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
        jac_kernel, sigma_kernel = _kernels(*kernel_key(kind, channel), L.free, self.model)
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


def epoch_estimate(layout: SunEarthLayout, t: float, x, P, fixed: Mapping) -> tuple[dict, np.ndarray]:
    """Parameters (ALL_PARAMS, epoch-referred; s0 in [0, 360)) and the covariance over the state at t = 0."""
    T = layout.to_epoch(t)
    x0 = T @ np.asarray(x) + layout.drift(-t, fixed)
    x0[layout.i_s] %= 360.0
    p = {k: float(fixed.get(k, 0.0)) for k in ALL_PARAMS}
    p.update({k: float(v) for k, v in zip(layout.free, x0)})
    P0 = T @ P @ T.T
    return p, 0.5 * (P0 + P0.T)


def state_at(layout: SunEarthLayout, params: Mapping, t: float) -> np.ndarray:
    """The state vector at time ``t`` of epoch parameters ``params`` (constant rates)."""
    x0 = np.array([float(params.get(k, 0.0)) for k in layout.free])
    x = layout.transition(t) @ x0 + layout.drift(t, params)
    x[layout.i_s] %= 360.0
    return x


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
