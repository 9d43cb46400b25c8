"""Explorer XI's earth sensor (Moore 1960, seed 000, "The Orientation Data").

A 10 deg circular field (radius alpha = 5 deg) along the telescope axis
o = i4, "saturated while observing the illuminated disk of the earth": the
pulse is on while any part of the field covers sunlit Earth, so its edges
(``earth_in``, ``earth_out``) are where the field's edge touches the boundary
of the sunlit part of the visible disk: a horizon (limb) or the terminator.

Apparent radius of the Earth. The line of sight to the limb is tangent to
the sphere, so in the right triangle (Earth centre, spacecraft, tangent
point; the right angle at the tangent point) ``sin rho = r0 / r`` and
therefore ``cos rho = (1 - (r0/r)^2)^(1/2)``, Moore's Appendix IV formula
(r0 = 6378 km). rho = 75.163 deg at 220 km, 59.294 deg at 1040 km.

Constraints, ``g(params, t, d, channel)`` with d the spacecraft -> Earth
centre vector in Earth radii (so |d| = r/r0 carries rho and d/|d| = e):

* channel 0, horizon: ``o . e - cos(rho + alpha) = 0``. With alpha = 0 it is
  Moore's ``o . e = cos rho`` (Appendix IV, "Time of horizon crossing"):
  the field centre on the limb. ``earth_field_radius_deg`` (params, default
  5) is the effective radius of the threshold and can be estimated.
* channel 1, terminator: ``max over the field's edge circle of X(u) . S = 0``,
  X(u) the point of the Earth (unit sphere) seen along u and S the Sun (the
  context key ``sun_unit`` in params, constant over a call: it moves
  0.04 deg/hour). X . S is the cosine of the Sun's zenith angle there, so
  the field touches the terminator from the dark side. Directions that miss
  the Earth count as dark (a value continuous at the limb, falling outside). The maximum is taken over 64 points of the circle
  refined by a parabola (error << 1e-6 in X . S).

Which edge (horizon or terminator) a pulse edge is, is geometric: at the
instant the field touches the limb, the touching point of the limb is lit
(horizon) or dark (then the pulse, if any, starts or ends on the terminator);
:meth:`EarthSensor.classify_edges` decides for measured edges by the smaller
time residual among the geometrically valid channels.

The Earth direction moves ~0.07 deg/s (one orbit in 97 min) while the field
sweeps 60 deg/s, so the event times are solved with d fixed at the current
guess, then d is re-evaluated at the solution and the solve repeated (a
contraction by ~1e-3 per pass; 3 passes reach < 1 ns).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from spintrack.models.attitude_explorer import ExplorerSpin
from spintrack.models.explorer_orbit import EARTH_RADIUS_KM
from spintrack.models.jaxconfig import jax, jnp
from spintrack.models.sensors.base import bucket_size, pad_rows, solve_events

HORIZON = 0
TERMINATOR = 1
N_CIRCLE = 64
MISS_SLOPE = 10.0
EARTH_DEFAULTS = {"earth_field_radius_deg": 5.0}


def apparent_radius_deg(r_km, radius_km: float = EARTH_RADIUS_KM):
    """rho from sin rho = r0/r, i.e. cos rho = (1 - (r0/r)^2)^(1/2) (Appendix IV)."""
    return np.degrees(np.arcsin(radius_km / np.asarray(r_km, dtype=float)))


def _sunlit_cos(u, d, sun):
    """X(u) . S for the Earth point seen along unit u from the spacecraft (Earth
    radii; d = spacecraft -> centre). A direction that misses the Earth gets
    the value at its closest approach plus MISS_SLOPE times the (negative)
    discriminant: continuous at the limb and falling off outside it (dark)."""
    D2 = d @ d
    pu = -(d @ u)                      # P . u with P = -d
    disc = pu * pu - D2 + 1.0
    front = pu < 0.0                   # the sphere is ahead, not behind
    hit = (disc > 0.0) & front
    root = jnp.where(hit, jnp.sqrt(jnp.where(hit, disc, 1.0)), 0.0)   # no NaN gradient at the limb
    X = -d + (-pu - root) * u
    value = X @ sun
    return jnp.where(hit, value, jnp.where(front, value + MISS_SLOPE * disc, -2.0))


def _field_circle(M, alpha, n=N_CIRCLE):
    """(n, 3): unit directions on the field's edge circle (radius alpha about i4)."""
    beta = jnp.arange(n) * (2.0 * jnp.pi / n)
    return (jnp.cos(alpha) * M[0][None, :]
            + jnp.sin(alpha) * (jnp.cos(beta)[:, None] * M[1][None, :] + jnp.sin(beta)[:, None] * M[2][None, :]))


def _max_on_circle(values):
    """Maximum of periodic samples with a parabolic refinement around the best one."""
    n = values.shape[0]
    i = jnp.argmax(values)
    y0, ym, yp = values[i], values[(i - 1) % n], values[(i + 1) % n]
    den = ym - 2.0 * y0 + yp
    safe = jnp.where(den < -1e-15, den, -1e-15)
    return y0 - (ym - yp) ** 2 / (8.0 * safe)


@lru_cache(maxsize=None)
def earth_constraint(model=ExplorerSpin):
    """``g(params, t, d, channel)``: channel 0 horizon, 1 terminator (module docstring)."""

    def g(params, t, d, channel):
        M = model.matrix(params, t)
        D = jnp.sqrt(d @ d)
        e = d / D
        rho = jnp.arcsin(1.0 / D)
        alpha = jnp.radians(params["earth_field_radius_deg"])
        horizon = M[0] @ e - jnp.cos(rho + alpha)
        circle = _field_circle(M, alpha)
        lit = jax.vmap(lambda u: _sunlit_cos(u, d, params["sun_unit"]))(circle)
        terminator = _max_on_circle(lit)
        return jnp.where(channel == HORIZON, horizon, terminator)

    g.__name__ = f"earth_constraint_{model.name}"
    return g


@lru_cache(maxsize=None)
def _values(model):
    g = earth_constraint(model)
    return jax.jit(jax.vmap(g, in_axes=(None, 0, 0, 0)))


@lru_cache(maxsize=None)
def _value_and_rate(model):
    g = earth_constraint(model)

    def one(params, t, d, channel):
        return jax.value_and_grad(g, argnums=1)(params, t, d, channel)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))


def _jparams(params):
    return {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()}


def limb_contact_sunlit(o, d, sun, alpha_deg):
    """Whether the limb point the field touches first is lit (numpy, rows).

    The field edge point nearest the Earth's centre, u = cos(alpha) o +
    sin(alpha) w (w the unit vector from o toward e), is on the limb when the
    field touches it; it sees the tangent point X = -d + lambda u with
    lambda = D (u . e) (the tangent length), lit when X . S > 0.
    """
    o = np.atleast_2d(o)
    d = np.atleast_2d(d)
    D = np.linalg.norm(d, axis=-1, keepdims=True)
    e = d / D
    w = e - np.sum(e * o, axis=-1, keepdims=True) * o
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    a = np.radians(alpha_deg)
    u = np.cos(a) * o + np.sin(a) * w
    lam = D * np.sum(u * e, axis=-1, keepdims=True)
    X = -d + lam * u
    return X @ np.asarray(sun, dtype=float) > 0.0


@dataclass(frozen=True)
class EarthSensor:
    """The earth sensor's fixed geometry and its event search.

    ``earth_vectors`` arguments are callables ``t (N,) -> (N, 3)`` giving the
    spacecraft -> Earth-centre vector in Earth radii (e.g.
    ``lambda t: spintrack.models.explorer_orbit.earth_vector_er(orbit, t)``), because
    the Earth moves during the window; ``sun_unit`` (3,) is the Sun in S1.
    """

    field_radius_deg: float = 5.0
    edge_sigma_s: float = 0.003            # "edge times a few ms" (issue 7)
    grid_step_deg: float = 1.0             # spin angle between samples of the search
    kinds = ("earth_in", "earth_out")
    kind = "earth"

    def with_defaults(self, params, sun_unit):
        p = {**ExplorerSpin.defaults, "earth_field_radius_deg": self.field_radius_deg, **dict(params)}
        p["sun_unit"] = np.asarray(sun_unit, dtype=float)
        return p

    # -------------------------------------------------------------- state on a grid
    def constraint_values(self, params, t, earth_vectors, sun_unit, model=ExplorerSpin):
        """(N, 2): the horizon and terminator constraints at times t."""
        p = _jparams(self.with_defaults(params, sun_unit))
        t = np.atleast_1d(np.asarray(t, dtype=float))
        n = t.size
        size = bucket_size(n)                     # compile once per power-of-two size
        tp, dp = pad_rows(t, size), pad_rows(earth_vectors(t), size)
        return np.stack([np.asarray(_values(model)(p, tp, dp, np.full(size, ch, dtype=np.int64)))[:n]
                         for ch in (HORIZON, TERMINATOR)], axis=-1)

    def pulse_on(self, params, t, earth_vectors, sun_unit, model=ExplorerSpin):
        """Whether the field sees sunlit Earth at each time: it overlaps the disk
        (horizon constraint > 0) and a point of its edge circle is lit
        (terminator constraint > 0)."""
        g = self.constraint_values(params, t, earth_vectors, sun_unit, model)
        return (g[:, HORIZON] > 0.0) & (g[:, TERMINATOR] > 0.0)

    def horizon_value(self, params, t, earth_vectors, model=ExplorerSpin):
        """o . e - cos(rho + alpha) (positive: the field overlaps the disk)."""
        p = {**ExplorerSpin.defaults, "earth_field_radius_deg": self.field_radius_deg, **dict(params)}
        t = np.atleast_1d(np.asarray(t, dtype=float))
        o = np.asarray(model.matrix(_jparams(p), t))[:, 0, :]
        d = earth_vectors(t)
        D = np.linalg.norm(d, axis=-1)
        rho = np.arcsin(1.0 / D)
        return np.sum(o * d, axis=-1) / D - np.cos(rho + np.radians(float(p["earth_field_radius_deg"])))

    # -------------------------------------------------------------- events
    def solve(self, params, t_guess, channels, earth_vectors, sun_unit, model=ExplorerSpin, passes=3):
        """Edge times near ``t_guess`` for the given channels, d re-evaluated per pass.

        Returns ``(t, last_step_s)``.
        """
        p = self.with_defaults(params, sun_unit)
        t = np.atleast_1d(np.asarray(t_guess, dtype=float))
        channels = np.broadcast_to(np.asarray(channels, dtype=np.int64), t.shape)
        step = np.zeros_like(t)
        for _ in range(passes):
            t_new, step = solve_events(earth_constraint(model), p, t, earth_vectors(t), channels)
            t = t_new
        return t, step

    def transit_times_near(self, params, earth_vectors, channels, t_guess, model=ExplorerSpin, sun_unit=None):
        """Protocol form of :meth:`solve` (``earth_vectors`` in place of directions)."""
        if sun_unit is None:
            raise ValueError("EarthSensor.transit_times_near needs sun_unit")
        return self.solve(params, t_guess, channels, earth_vectors, sun_unit, model)

    def predict_transits(self, params, earth_vectors, t_start: float, t_end: float, model=ExplorerSpin,
                         sun_unit=None):
        """Every pulse edge in [t_start, t_end].

        The field's state (sees sunlit Earth or not) is sampled every
        ``grid_step_deg`` of spin; each change of state is an edge, a horizon
        edge if the field crossed the limb circle (rho + alpha) in that
        step, a terminator edge otherwise, then solved exactly. Returns a
        dict sorted by time: ``t``, ``kind`` ("earth_in"/"earth_out"),
        ``channel`` (0 horizon, 1 terminator), ``newton_step_s``.
        """
        if sun_unit is None:
            raise ValueError("EarthSensor.predict_transits needs sun_unit")
        rate = abs(float(model.spin_rate_deg_s(params, 0.5 * (t_start + t_end))))
        h = self.grid_step_deg / rate
        n = int(np.ceil((t_end - t_start) / h)) + 1
        grid = np.linspace(t_start, t_end, n)
        gv = self.constraint_values(params, grid, earth_vectors, sun_unit, model)
        hv = gv[:, HORIZON]
        on = (hv > 0.0) & (gv[:, TERMINATOR] > 0.0)
        change = np.flatnonzero(on[1:] != on[:-1])
        if change.size == 0:
            return {"t": np.zeros(0), "kind": np.array([], dtype=object), "channel": np.zeros(0, dtype=np.int64),
                    "newton_step_s": np.zeros(0)}
        crossed = np.sign(hv[change]) != np.sign(hv[change + 1])
        channel = np.where(crossed, HORIZON, TERMINATOR).astype(np.int64)
        guess = 0.5 * (grid[change] + grid[change + 1])
        t, step = self.solve(params, guess, channel, earth_vectors, sun_unit, model)
        ok = np.isfinite(t) & (np.abs(t - guess) <= 2 * h)
        kind = np.where(on[change + 1], "earth_in", "earth_out").astype(object)
        keep = ok & (t >= t_start) & (t <= t_end)
        order = np.argsort(t[keep], kind="stable")
        return {"t": t[keep][order], "kind": kind[keep][order], "channel": channel[keep][order],
                "newton_step_s": step[keep][order], "unresolved": int((~ok).sum())}

    def residuals_s(self, params, t, earth_vectors, sun_unit, model=ExplorerSpin):
        """(N, 2) time residuals g/(dg/dt) of each channel at the observed times."""
        p = _jparams(self.with_defaults(params, sun_unit))
        t = np.atleast_1d(np.asarray(t, dtype=float))
        n = t.size
        size = bucket_size(n)
        tp, dp = pad_rows(t, size), pad_rows(earth_vectors(t), size)
        out = np.zeros((n, 2))
        for ch in (HORIZON, TERMINATOR):
            g, dg = _value_and_rate(model)(p, tp, dp, np.full(size, ch, dtype=np.int64))
            out[:, ch] = (np.asarray(g) / np.asarray(dg))[:n]
        return out

    def classify_edges(self, params, t, earth_vectors, sun_unit, model=ExplorerSpin):
        """Horizon (0) or terminator (1) for measured edge times (Appendix IV's question).

        A horizon reading is valid only if the limb point the field touches is
        lit; a terminator reading only if the field overlaps the disk. Among
        the valid channels the one with the smaller time residual wins.
        Returns ``(channel, residuals_s (N, 2))``.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        r = self.residuals_s(params, t, earth_vectors, sun_unit, model)
        p = {**ExplorerSpin.defaults, "earth_field_radius_deg": self.field_radius_deg, **dict(params)}
        o = np.asarray(model.matrix(_jparams(p), t))[:, 0, :]
        d = earth_vectors(t)
        horizon_ok = limb_contact_sunlit(o, d, sun_unit, float(p["earth_field_radius_deg"]))
        cost = np.abs(r).copy()
        cost[~horizon_ok, HORIZON] = np.inf
        return np.argmin(cost, axis=1).astype(np.int64), r
