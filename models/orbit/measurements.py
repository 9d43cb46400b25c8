"""Navigation measurements: Moon trailing-edge egress and probe transits (seed 001, Ch. 4 I.A).

**Moon** (Ch. 4 eqs. 3, 8; Ch. 2 E eq. 1; formats.md section 1).  Slit j
leaves the Moon's limb at the time t where

    h(t, x) = n_j(t) . m(t, x) + sin(phi + zeta) = 0,

``n_j(t) = B2j R(s(t)) H`` the slit normal (``spintrack.models.sensors.slit_scanner``),
``m`` the apparent unit vector to the Moon's centre seen from the spacecraft
at state ``x = (r, v)`` (GCRS km, km/s), ``phi = asin(R_moon / d)`` its
apparent radius at distance ``d`` and ``zeta`` the slit half-width.  ``m``
follows skyfield's ``observe().apparent()`` as used by
``spintrack.models.ephemeris.apparent_body``, but in jax so that it can be
differentiated with respect to ``x``:

- geometric geocentric Moon from DE421 as Chebyshev series
  (:func:`spintrack.models.orbit.forces.chebyshev_table`), and the Earth's
  barycentric velocity ``v_E`` likewise;
- light time: the Moon at ``t - lt`` seen from the observer at ``t``:
  ``p = M(t - lt) + E(t - lt) - E(t) - r = M(t - lt) - lt v_E - r`` (the
  neglected ``a_E lt^2 / 2`` is 5e-6 km), ``lt = |p| / c`` iterated three
  times (converged to 1e-12 s);
- aberration by the observer's barycentric velocity ``v_E + v`` with
  skyfield's relativistic formula (``skyfield.relativity.add_aberration``);
- the gravitational deflection of the Moon's light by the Sun is left out:
  the test measures its effect against ``apparent_body`` (below 1 mas).

``d`` is the light-time distance ``|p|`` (as ``apparent_body`` returns).

The predicted transit nearest a measured time is found by Newton on
``h(t, x(t))`` along a trajectory (dense output of
:mod:`spintrack.models.orbit.integrate`); its sensitivity to the initial state is

    d t_c / d x0 = -(dh/dx)(t_c) Phi(t_c, t0) / (dh/dt)(t_c)

(seed 001 eqs. 17-18; ``dh/dt`` the total derivative along the trajectory,
dominated by the spin), see :func:`moon_transit_and_partials`.

**Time corrections** (Ch. 2 E, Ch. 4 II.B.2, Table 4-IX): the measured
trailing-edge time of a saturated Moon pulse is early or late by a
per-slit, per-day amount ``c`` that is *added to the measured time* to give
the true egress: ``t_true = t_measured + c``; Table 4-IX lists -90..+150 us.
The estimator treats each (day, slit) ``c`` as an optional unknown.

**Probe** (Ch. 4 eqs. 2, 6, 16): a point source, ``n_j(t) . (R2 - R1) = 0``
with the probe ejected at ``t0`` with ``X2(t0) = X1(t0) + (0, dv u)``,
``u = (cos e cos a, cos e sin a, sin e)`` (right ascension ``a`` and
declination ``e`` of the ejection, GCRS), speed ``dv`` known.  The
unknowns are ``X1(t0)`` and ``(a, e)``: the eight-unknown form of eq. (16);
the partials use both transition matrices, ``dh/dX1(t0) = dh/dR1 K Phi1 +
dh/dR2 K Phi2`` and ``dh/d(a, e) = dh/dR2 K Phi2 (0, dv du/d(a, e))``.
Light time and aberration between two co-moving bodies 20 km apart cancel
to ``lt v_rel`` (< 1e-7 km) and are ignored.

All functions are pure jax; units km, s, rad.  Times: ``t_tape`` seconds
after the tape epoch for the attitude (the slit normal); ``tau_s`` TDB
seconds after the orbit epoch for the ephemeris and the trajectory.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from spintrack.models.attitude import FixedAxis
from spintrack.models.jaxconfig import jax, jnp
from spintrack.models.orbit.forces import ChebyshevTable, chebyshev_position, chebyshev_table
from spintrack.models.orbit.integrate import interpolate_state, interpolate_stm
from spintrack.models.sensors.base import pad_rows
from spintrack.models.sensors.slit_scanner import slit_normals_s4

__all__ = [
    "C_KM_S",
    "MOON_RADIUS_KM",
    "ATTITUDE_KEYS",
    "MoonTables",
    "moon_tables",
    "earth_velocity_table",
    "aberrate",
    "moon_apparent",
    "moon_apparent_jit",
    "slit_normal",
    "moon_egress_constraint",
    "moon_transit_and_partials",
    "probe_direction_unit",
    "probe_constraint",
    "probe_transit_and_partials",
    "apply_time_correction",
    "arc_steps",
]

C_KM_S = 299792.458
MOON_RADIUS_KM = 1737.4          # as spintrack.models.ephemeris (IAU mean radius)
ATTITUDE_KEYS = FixedAxis.parameters + ("gamma_deg", "sigma_deg", "epsilon_deg")
CHUNK_ROWS = 128                 # rows per kernel call: one compile whatever the number of transits
NEWTON_STEPS = 3                 # from the measured time: 1 step leaves ~1e-9 s at 100 us offsets


class MoonTables(NamedTuple):
    """Chebyshev series over an arc: geocentric Moon (km) and the Earth's barycentric velocity (km/s)."""

    moon: ChebyshevTable
    earth_velocity: ChebyshevTable


def earth_velocity_table(epoch, t_start_s, t_end_s, segment_s=86400.0, degree=12):
    """Barycentric velocity of the Earth (DE421, km/s) as piecewise Chebyshev series."""
    from spintrack.models.ephemeris import ephemeris
    from spintrack.models.timescales import timescale

    n_seg = max(1, int(np.ceil((t_end_s - t_start_s) / segment_s - 1e-9)))
    x = np.cos(np.pi * (np.arange(degree + 1) + 0.5) / (degree + 1))
    starts = t_start_s + segment_s * np.arange(n_seg)
    t_nodes = (starts[:, None] + 0.5 * segment_s * (x[None, :] + 1.0)).ravel()
    times = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + t_nodes / 86400.0)
    vel = np.asarray(ephemeris()["earth"].at(times).velocity.km_per_s, dtype=np.float64).T
    vel = vel.reshape(n_seg, degree + 1, 3)
    coef = np.stack([np.polynomial.chebyshev.chebfit(x, vel[k], degree) for k in range(n_seg)])
    return ChebyshevTable(float(t_start_s), float(segment_s), coef)


def moon_tables(epoch, t_start_s, t_end_s):
    """:class:`MoonTables` over [t_start_s, t_end_s] TDB seconds after the skyfield ``epoch``."""
    return MoonTables(chebyshev_table("moon", epoch, t_start_s, t_end_s),
                      earth_velocity_table(epoch, t_start_s, t_end_s))


def aberrate(position_km, observer_velocity_km_s, light_time_s):
    """Relativistic aberration of ``position_km`` by the observer's velocity (skyfield's formula)."""
    p1mag = light_time_s * C_KM_S
    vemag = jnp.sqrt(jnp.sum(observer_velocity_km_s**2))
    beta = vemag / C_KM_S
    cosd = jnp.dot(position_km, observer_velocity_km_s) / (p1mag * vemag)
    gammai = jnp.sqrt(1.0 - beta * beta)
    p = beta * cosd
    q = (1.0 + p / (1.0 + gammai)) * light_time_s
    return (gammai * position_km + q * observer_velocity_km_s) / (1.0 + p)


def moon_apparent(tables, tau_s, r_km, v_km_s):
    """Apparent unit vector (3,) of the Moon from the spacecraft and its light-time distance (km)."""
    v_earth = chebyshev_position(tables.earth_velocity, tau_s)
    p = chebyshev_position(tables.moon, tau_s) - r_km
    lt = jnp.sqrt(jnp.sum(p * p)) / C_KM_S
    for _ in range(3):
        p = chebyshev_position(tables.moon, tau_s - lt) - lt * v_earth - r_km
        lt = jnp.sqrt(jnp.sum(p * p)) / C_KM_S
    d = lt * C_KM_S
    a = aberrate(p, v_earth + v_km_s, lt)
    return a / jnp.sqrt(jnp.sum(a * a)), d


moon_apparent_jit = jax.jit(moon_apparent)


def _attitude_dict(att):
    """Attitude row (9,) in ATTITUDE_KEYS order -> parameter dict (jax-friendly)."""
    return {k: att[i] for i, k in enumerate(ATTITUDE_KEYS)}


def slit_normal(att, t_tape, slit_index, model=FixedAxis):
    """n_j(t) = B2j R(s(t)) H (3,) in S1; ``att`` (9,) in ATTITUDE_KEYS order, slit_index 0..2."""
    p = _attitude_dict(att)
    normals = slit_normals_s4(p["gamma_deg"], p["sigma_deg"], p["epsilon_deg"])
    return normals[slit_index] @ model.matrix(p, t_tape)


def moon_egress_constraint(att, t_tape, slit_index, tau_s, state, tables, zeta_rad):
    """h = n_j(t) . m + sin(phi + zeta): zero when slit j's trailing edge leaves the limb."""
    m, d = moon_apparent(tables, tau_s, state[:3], state[3:])
    phi = jnp.arcsin(MOON_RADIUS_KM / d)
    return slit_normal(att, t_tape, slit_index) @ m + jnp.sin(phi + zeta_rad)


def _along(traj, h_of, t_obs, tau_obs):
    """Newton from the measured time on h(t, x(t)) along ``traj``; returns (dt, h, hdot, x)."""
    def H(dt):
        return h_of(t_obs + dt, tau_obs + dt, interpolate_state(traj, tau_obs + dt))

    dt = jnp.zeros_like(t_obs)
    for _ in range(NEWTON_STEPS):
        h, hdot = jax.value_and_grad(H)(dt)
        dt = dt - h / hdot
    h, hdot = jax.value_and_grad(H)(dt)
    return dt, h, hdot


def _moon_row(traj, tables, att, t_obs, tau_obs, slit_index, zeta_rad):
    def h_of(t, tau, x):
        return moon_egress_constraint(att, t, slit_index, tau, x, tables, zeta_rad)

    dt, h, hdot = _along(traj, h_of, t_obs, tau_obs)
    tau_c = tau_obs + dt
    x = interpolate_state(traj, tau_c)
    dh_dx = jax.grad(lambda xx: h_of(t_obs + dt, tau_c, xx))(x)
    dtc_dx0 = -(dh_dx @ interpolate_stm(traj, tau_c)) / hdot
    return t_obs + dt, dtc_dx0, hdot


_moon_rows = jax.jit(jax.vmap(_moon_row, in_axes=(None, None, 0, 0, 0, 0, 0)))


def moon_transit_and_partials(traj, tables, att, t_obs, tau_obs, slit_index, zeta_rad):
    """Predicted egress times nearest ``t_obs`` and their partials, vectorised over rows.

    ``traj``: a :class:`spintrack.models.orbit.integrate.Trajectory` with the STM,
    ``att`` (N, 9) attitude rows (ATTITUDE_KEYS), ``t_obs`` (N,) tape
    seconds, ``tau_obs`` (N,) orbit TDB seconds of the same instants,
    ``slit_index`` (N,) 0..2, ``zeta_rad`` (N,).  Returns ``(t_c (N,),
    dtc_dx0 (N, 6), dh_dt (N,))``: seed 001 eq. (18),
    ``dt_c/dx0 = -(dh/dx) Phi / (dh/dt)``.
    """
    arrays = (np.asarray(att, dtype=np.float64), np.asarray(t_obs, dtype=np.float64),
              np.asarray(tau_obs, dtype=np.float64), np.asarray(slit_index, dtype=np.int64),
              np.asarray(zeta_rad, dtype=np.float64))
    return _chunked(lambda *rows: _moon_rows(traj, tables, *rows), arrays)


def _chunked(fn, arrays):
    """Apply a row-vmapped kernel in fixed chunks of CHUNK_ROWS (one compile for any N)."""
    n = arrays[0].shape[0]
    outs = []
    for start in range(0, max(n, 1), CHUNK_ROWS):
        part = [pad_rows(a[start:start + CHUNK_ROWS], CHUNK_ROWS) for a in arrays]
        outs.append([np.asarray(o) for o in fn(*part)])
    return tuple(np.concatenate([o[k] for o in outs])[:n] for k in range(len(outs[0])))


def probe_direction_unit(ra_rad, dec_rad):
    """u = (cos e cos a, cos e sin a, sin e): the ejection direction (seed 001, before eq. 16)."""
    return jnp.stack([jnp.cos(dec_rad) * jnp.cos(ra_rad), jnp.cos(dec_rad) * jnp.sin(ra_rad), jnp.sin(dec_rad)])


def probe_constraint(att, t_tape, slit_index, r_sc_km, r_probe_km):
    """n_j(t) . (R2 - R1) / |R2 - R1|: zero when the probe is in slit j's plane (eqs. 2, 6)."""
    d = r_probe_km - r_sc_km
    return slit_normal(att, t_tape, slit_index) @ d / jnp.sqrt(jnp.sum(d * d))


def _probe_row(traj_sc, traj_probe, att, t_obs, tau_obs, slit_index, dv_km_s, ra_rad, dec_rad):
    def h2(t, r1, r2):
        return probe_constraint(att, t, slit_index, r1, r2)

    def H(dt):
        x1 = interpolate_state(traj_sc, tau_obs + dt)
        x2 = interpolate_state(traj_probe, tau_obs + dt)
        return h2(t_obs + dt, x1[:3], x2[:3])

    dt = jnp.zeros_like(t_obs)
    for _ in range(NEWTON_STEPS):
        h, hdot = jax.value_and_grad(H)(dt)
        dt = dt - h / hdot
    hdot = jax.grad(H)(dt)
    tau_c = tau_obs + dt
    r1 = interpolate_state(traj_sc, tau_c)[:3]
    r2 = interpolate_state(traj_probe, tau_c)[:3]
    g1, g2 = jax.grad(h2, argnums=(1, 2))(t_obs + dt, r1, r2)
    phi1 = interpolate_stm(traj_sc, tau_c)
    phi2 = interpolate_stm(traj_probe, tau_c)
    dh_dx0 = g1 @ phi1[:3] + g2 @ phi2[:3]
    du = jax.jacfwd(probe_direction_unit, argnums=(0, 1))(ra_rad, dec_rad)
    dh_dae = dv_km_s * (g2 @ phi2[:3, 3:]) @ jnp.stack(du, axis=1)
    return t_obs + dt, -jnp.concatenate([dh_dx0, dh_dae]) / hdot, hdot


_probe_rows = jax.jit(jax.vmap(_probe_row, in_axes=(None, None, 0, 0, 0, 0, None, None, None)))


def probe_transit_and_partials(traj_sc, traj_probe, att, t_obs, tau_obs, slit_index, dv_km_s, ra_rad, dec_rad):
    """Predicted probe transits nearest ``t_obs`` and partials (N, 8) wrt (X1(t0), a, e): eq. (16)."""
    arrays = (np.asarray(att, dtype=np.float64), np.asarray(t_obs, dtype=np.float64),
              np.asarray(tau_obs, dtype=np.float64), np.asarray(slit_index, dtype=np.int64))
    extra = (jnp.asarray(dv_km_s, dtype=jnp.float64), jnp.asarray(ra_rad, dtype=jnp.float64),
             jnp.asarray(dec_rad, dtype=jnp.float64))
    return _chunked(lambda *rows: _probe_rows(traj_sc, traj_probe, *rows, *extra), arrays)


def arc_steps(end_s, step_s, quantum=48):
    """Integration steps covering [0, end_s] plus 600 s, rounded up to a multiple of ``quantum``
    (4 h at 300 s), so that arcs of nearly equal length share one compiled propagation."""
    n = int(np.ceil((float(end_s) + 600.0) / float(step_s)))
    return int(quantum * np.ceil(n / quantum))


def apply_time_correction(t_measured_s, correction_s):
    """True egress time from a measured trailing edge: t + c (Table 4-IX convention)."""
    return np.asarray(t_measured_s, dtype=np.float64) + np.asarray(correction_s, dtype=np.float64)
