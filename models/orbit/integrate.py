"""Fixed-step 8th-order Runge-Kutta with dense output and the state transition matrix.

The report integrated the nominal trajectories (its eq. 10) and the
transition matrix of its eq. (12), ``dPhi/dt = grad F(X0, t) Phi``,
``Phi(t0, t0) = I`` (seed 001, Ch. 4 I.A.3 "Method of Solution"), with a
Simpson's-rule rectification of one-hour Kepler arcs.  Here both are
integrated together by one explicit Runge-Kutta scheme in jax:

- **scheme**: the 12-stage, 8th-order method of Dormand & Prince as tuned
  by Hairer (DOP853; Hairer, Norsett & Wanner, *Solving ODEs I*, 2nd ed.,
  Sec. II.10; Prince & Dormand, J. Comput. Appl. Math. 7 (1981) 67-75).
  The coefficients are the project's transcription of Hairer's published
  ``dop853.f`` (:mod:`spintrack.models.orbit.dop853_tableau`); the step is
  fixed (no error control), so the result is a smooth function of the
  initial state and jax can differentiate it.
- **step**: 300 s for GEO (``GEO_STEP_S``).  Measured over one sidereal
  day: two-body (e = 0.1, a = 42164 km) position error 6e-10 km at 300 s
  and 4e-10 km at 600 s (rounding level); with the full force model
  through an equinox eclipse the shadow's kinks cost order: 300 s vs 75 s
  steps differ by 1.6e-5 km (1.6 cm), 600 s by 2.9e-4 km, 1200 s by 2.8 m.
- **state transition matrix**: the variational equations
  ``dPhi/dt = A(t, x) Phi`` with ``A = [[0, I], [da/dr, da/dv]]`` from
  ``jax.jacfwd`` of the acceleration, integrated alongside the state by the
  same scheme.  For an explicit RK method this equals the exact Jacobian of
  the discrete step map (linearisation commutes with the scheme), so it
  agrees with ``jax.jacfwd`` through :func:`propagate_orbit` to rounding.
- **dense output**: quintic Hermite interpolation of the position from
  (r, v, a) at both ends of a step, its derivative for the velocity, and
  cubic Hermite interpolation of Phi from (Phi, dPhi/dt).  Measured at
  GEO with 300 s steps: position 1e-9 km, velocity 1e-11 km/s (two-body),
  Phi 2e-8 relative at mid-step (full model).

State vectors are ``x = (r_km, v_km_s)`` (6,) in the GCRS; ``accel`` is any
``accel(t_s, r_km, v_km_s) -> (3,)`` jax function, e.g. a
:class:`spintrack.models.orbit.forces.ForceModel`.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

from spintrack.models.jaxconfig import jax, jnp
from spintrack.models.orbit import dop853_tableau

__all__ = [
    "GEO_STEP_S",
    "rk8_step",
    "integrate_fixed",
    "Trajectory",
    "propagate_orbit",
    "interpolate_state",
    "interpolate_stm",
    "final_state",
    "sample_with_stm",
]

GEO_STEP_S = 300.0


_A, _B, _C = dop853_tableau.A, dop853_tableau.B, dop853_tableau.C


def _rk8_stages(f, t, y, h):
    """DOP853 step: (y(t + h), f(t, y)).  Stages in a ``lax.fori_loop`` so ``f`` is traced once."""
    a = jnp.asarray(_A)
    c = jnp.asarray(_C)
    k0 = jnp.zeros((_A.shape[0],) + y.shape, dtype=y.dtype)

    def stage(s, k):
        ys = y + h * jnp.tensordot(a[s], k, axes=1)
        return k.at[s].set(f(t + c[s] * h, ys))

    k = jax.lax.fori_loop(0, _A.shape[0], stage, k0)
    return y + h * jnp.tensordot(jnp.asarray(_B), k, axes=1), k[0]


def rk8_step(f, t, y, h):
    """One DOP853 step of ``dy/dt = f(t, y)``: y(t) -> y(t + h)."""
    return _rk8_stages(f, t, y, h)[0]


@partial(jax.jit, static_argnums=(0, 4))
def integrate_fixed(f, t0, y0, h, n_steps):
    """``n_steps`` fixed steps from ``(t0, y0)``: times (n+1,), states (n+1, dim), f at the states.

    The scan runs one step more than asked and drops its result, so that
    f at the last node comes from the stage already traced (no second copy
    of ``f`` in the compiled program).
    """
    def body(carry, _):
        t, y = carry
        y1, dy = _rk8_stages(f, t, y, h)
        return (t + h, y1), (y, dy)

    _, (ys, dys) = jax.lax.scan(body, (t0, y0), None, length=n_steps + 1)
    ts = t0 + h * jnp.arange(n_steps + 1)
    return ts, ys, dys


class Trajectory(NamedTuple):
    """Nodes of a fixed-step propagation (arrays; ``stm`` may be None)."""

    t_s: jnp.ndarray          # (N+1,)
    state: jnp.ndarray        # (N+1, 6)  r km, v km/s
    accel: jnp.ndarray        # (N+1, 3)  km/s^2
    stm: jnp.ndarray | None = None       # (N+1, 6, 6)  Phi(t, t0)
    stm_rate: jnp.ndarray | None = None  # (N+1, 6, 6)  dPhi/dt


def _orbit_rhs(accel):
    def f(t, x):
        return jnp.concatenate([x[3:6], accel(t, x[0:3], x[3:6])])
    return f


def _jacobian(accel, t, x):
    """A(t, x) = d(v, a)/d(r, v), (6, 6)."""
    return jax.jacfwd(_orbit_rhs(accel), argnums=1)(t, x)


@partial(jax.jit, static_argnums=(0, 4, 5))
def propagate_orbit(accel, t0_s, x0, step_s, n_steps, with_stm=False):
    """Propagate ``x0`` at ``t0_s`` by ``n_steps`` steps of ``step_s`` (negative: backwards).

    Returns a :class:`Trajectory` with the accelerations at the nodes (for
    dense output) and, with ``with_stm=True``, Phi(t_k, t0) from the
    variational equations (seed 001 eq. 12).
    """
    t0_s = jnp.asarray(t0_s, dtype=jnp.float64)
    x0 = jnp.asarray(x0, dtype=jnp.float64)
    h = jnp.asarray(step_s, dtype=jnp.float64)
    if with_stm:
        def f(t, y):
            x = y[:6]
            phi = y[6:].reshape(6, 6)
            return jnp.concatenate([_orbit_rhs(accel)(t, x), (_jacobian(accel, t, x) @ phi).ravel()])
        y0 = jnp.concatenate([x0, jnp.eye(6).ravel()])
    else:
        f = _orbit_rhs(accel)
        y0 = x0
    ts, ys, dys = integrate_fixed(f, t0_s, y0, h, n_steps)
    states, acc = ys[:, :6], dys[:, 3:6]
    if not with_stm:
        return Trajectory(ts, states, acc)
    return Trajectory(ts, states, acc, ys[:, 6:].reshape(-1, 6, 6), dys[:, 6:].reshape(-1, 6, 6))


def final_state(accel, t0_s, x0, step_s, n_steps):
    """State after ``n_steps`` (6,): a differentiable map x0 -> x(t), for jax.jacfwd."""
    return propagate_orbit(accel, t0_s, x0, step_s, n_steps).state[-1]


def _segment(traj, t_s):
    h = traj.t_s[1] - traj.t_s[0]
    n = traj.t_s.shape[0] - 1
    u = (t_s - traj.t_s[0]) / h
    k = jnp.clip(jnp.floor(u), 0, n - 1).astype(jnp.int32)
    return k, u - k, h


@jax.jit
def interpolate_state(traj, t_s):
    """State (6,) at ``t_s`` inside the trajectory: quintic Hermite in r, its derivative for v."""
    k, s, h = _segment(traj, t_s)
    r0, v0, a0 = traj.state[k, :3], traj.state[k, 3:], traj.accel[k]
    r1, v1, a1 = traj.state[k + 1, :3], traj.state[k + 1, 3:], traj.accel[k + 1]
    s2, s3, s4, s5 = s * s, s**3, s**4, s**5
    # Quintic Hermite basis on [0, 1] (values, first, second derivatives).
    h00 = 1 - 10 * s3 + 15 * s4 - 6 * s5
    h10 = s - 6 * s3 + 8 * s4 - 3 * s5
    h20 = 0.5 * (s2 - 3 * s3 + 3 * s4 - s5)
    h01 = 10 * s3 - 15 * s4 + 6 * s5
    h11 = -4 * s3 + 7 * s4 - 3 * s5
    h21 = 0.5 * (s3 - 2 * s4 + s5)
    d00 = -30 * s2 + 60 * s3 - 30 * s4
    d10 = 1 - 18 * s2 + 32 * s3 - 15 * s4
    d20 = 0.5 * (2 * s - 9 * s2 + 12 * s3 - 5 * s4)
    d01 = -d00
    d11 = -12 * s2 + 28 * s3 - 15 * s4
    d21 = 0.5 * (3 * s2 - 8 * s3 + 5 * s4)
    r = h00 * r0 + h * h10 * v0 + h * h * h20 * a0 + h01 * r1 + h * h11 * v1 + h * h * h21 * a1
    v = (d00 * r0 + h * d10 * v0 + h * h * d20 * a0 + d01 * r1 + h * d11 * v1 + h * h * d21 * a1) / h
    return jnp.concatenate([r, v])


@jax.jit
def interpolate_stm(traj, t_s):
    """Phi(t_s, t0) (6, 6) by cubic Hermite interpolation of (Phi, dPhi/dt) at the nodes."""
    k, s, h = _segment(traj, t_s)
    p0, p1 = traj.stm[k], traj.stm[k + 1]
    d0, d1 = traj.stm_rate[k], traj.stm_rate[k + 1]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * p0 + h * h10 * d0 + h01 * p1 + h * h11 * d1


def sample_with_stm(accel, x0, start_s, step_s, n_samples, max_step_s=GEO_STEP_S):
    """States ``(n, 6)`` and transition matrices ``Phi(t_k, 0)`` ``(n, 6, 6)`` at ``t_k = start_s + k step_s``.

    ``x0`` is the state at t = 0.  Every sample is an integrator node (no dense output): the
    integrator step is ``step_s / m`` with the smallest m that keeps it <= ``max_step_s``, and an
    arc that starts away from t = 0 is first reached in steps of at most ``max_step_s`` (backwards
    for a negative start); then ``Phi(t_k, 0) = Phi(t_k, start) Phi(start, 0)``.
    """
    import math

    import numpy as np

    if not step_s > 0 or n_samples < 1:
        raise ValueError("sample_with_stm: step must be > 0 and at least one sample")
    x = jnp.asarray(x0, dtype=jnp.float64)
    phi0 = np.eye(6)
    if start_s != 0.0:
        n1 = max(1, math.ceil(abs(start_s) / max_step_s))
        leg = propagate_orbit(accel, 0.0, x, start_s / n1, n1, with_stm=True)
        x, phi0 = leg.state[-1], np.asarray(leg.stm[-1])
    if n_samples == 1:
        return np.asarray(x)[None, :], phi0[None]
    m = max(1, math.ceil(step_s / max_step_s - 1e-12))
    traj = propagate_orbit(accel, float(start_s), x, step_s / m, (n_samples - 1) * m, with_stm=True)
    states = np.asarray(traj.state)[::m]
    stm = np.einsum("nij,jk->nik", np.asarray(traj.stm)[::m], phi0)
    return states, stm
