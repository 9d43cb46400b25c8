"""The sun-earth filter's rows, state and measurement model (issue 7; seed 000).

What the sequential filter (:mod:`spintrack.filters.explorer.sun_earth_filter`) runs over and
linearises: the rows (:class:`SunEarthRows`), the state and its transition
(:class:`SunEarthLayout`, :class:`SunEarthProcessNoise`) and the residual of a row as one jitted
jax function (:func:`row_residual`, :func:`row_kernels`).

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
  channel ``-1`` is decided at the prior
  (:meth:`spintrack.filters.explorer.sun_earth_filter.SunEarthFilter.decide_channel`) as
  :meth:`EarthSensor.classify_edges <spintrack.models.sensors.earth_sensor.EarthSensor.classify_edges>` does
  ("the method is capable of deciding which and using the datum appropriately").

The residual of every kind is one jitted jax function of the full parameter
vector (:data:`ALL_PARAMS`, epoch-referred inside so that roll, nutation
and the calibration drift see absolute time), with ``jax.jacfwd`` for the
EKF's Jacobian (one call per row) and ``jax.vmap`` over the sigma points for
the UKF (one call per row): :func:`row_kernels`.

The state at time ``t`` of epoch parameters (:func:`state_at`) and back (:func:`epoch_estimate`,
formats.md section 4): ``xi(0) = xi(t) - xidot t``, ``s0 = s(t) - sdot t`` (mod 360), with the
covariance carried through that linear map.

>>> layout = SunEarthLayout(("xi1_deg", "xi2_deg", "xi1dot_deg_day", "xi2dot_deg_day", "s0_deg", "sdot_deg_s"))
>>> F = layout.transition(3600.0)
>>> float(F[0, 2]), float(F[4, 5])          # one hour: 1/24 day of precession, 3600 s of spin
(0.041666666666666664, 3600.0)
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping, Sequence

import numpy as np

from spintrack.models.attitude_explorer import (DAY_S, NUTATION_ROLL, ExplorerSpin, FlatExplorerSpin,  # noqa: F401
                                               flat_if_possible)
from spintrack.models.sensors.earth_sensor import HORIZON, TERMINATOR


def measurement_model(fixed: Mapping):
    """:class:`FlatExplorerSpin` when nutation and roll are zero, else :class:`ExplorerSpin`."""
    return flat_if_possible(ExplorerSpin, fixed)


KIND_SUN = 0
KIND_AMPLITUDE = 1
KIND_EARTH = 2
KIND_NAMES = ("sun", "amplitude", "earth")
ALL_PARAMS = tuple(ExplorerSpin.parameters) + ("sun_gain", "sun_gain_drift_per_day", "sun_cal_exponent",
                                               "earth_field_radius_deg")
STATE_ORDER = ("xi1_deg", "xi2_deg", "xi1dot_deg_day", "xi2dot_deg_day", "s0_deg", "sdot_deg_s",
               "sun_gain", "sun_gain_drift_per_day", "earth_field_radius_deg")
REQUIRED = ("xi1_deg", "xi2_deg", "s0_deg")
DEFAULT_FREE = ("xi1_deg", "xi2_deg", "xi1dot_deg_day", "xi2dot_deg_day", "s0_deg", "sdot_deg_s")
ARCSEC_DEG = 1.0 / 3600.0


# ------------------------------------------------------------------ process noise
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
def params_from_vector(q, t_state):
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

    p = params_from_vector(q, t_state)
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
def row_kernels(kind: int, channel: int, free: tuple, model=ExplorerSpin):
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


# ------------------------------------------------------------------ the state at a time, referred to the epoch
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

