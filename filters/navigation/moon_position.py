"""The Moon's position from Moon-egress transits with the spacecraft's positions known (seed 001, Ch. 4 II.B.4).

The report's "interchange": "the program will be formulated so that the
position of the spacecraft is given, and the position of the moon is to be
determined" (II.B.4).  It obtained *one solution from the data of the whole
28-day interval* (Figure 4-23: differences from Goddard's Moon ephemeris
between -50 and +40 km on three days at the start, middle and end), and
found the convergence "excellent, in that initial guesses, several 1000 km
from the solution led to the right solution".

Formulation here: a correction ``delta(tau)`` (GCRS km) to the geometric
geocentric DE421 Moon of :func:`spintrack.models.orbit.measurements.moon_tables`,
linear in a small parameter vector ``p``, ``delta(tau) = B(tau) p``.
Three models (``model=``):

- ``"orbit"`` (default, the report's single solution): ``p`` is a
  correction ``(dr0 km, dv0 km/s)`` to the Moon's geocentric state at a
  reference epoch, carried along by the transition matrix of the Moon's
  variational equations about the DE421 path,
  ``delta(tau) = [Phi_rr Phi_rv](tau, tau_ref) p`` -- a differential
  correction of the Moon's orbit, exactly as :mod:`spintrack.filters.navigation.differential_correction`
  corrects the spacecraft's (6 unknowns over any interval);
- ``"per-day"``: a constant offset (3 unknowns) per day label of the
  observations: each night's sightings span < 1 h, over which a
  correction to a good ephemeris is constant (3 unknowns per epoch);
- ``"constant"``: one offset over all the data.

The variational equations (:func:`moon_transition`) use the Earth-Moon
point mass ``mu = GM_E + GM_M`` and the Sun's tidal gradient along the DE421
Moon and Sun, ``d(delta a)/d(delta r) = mu (3 r r^T / r^5 - I / r^3) + GM_S
(3 d d^T / d^5 - I / d^3)`` (``d`` Moon minus Sun), integrated by RK4 in
1-hour steps (the solar term is 0.6 % of the Earth's; planets, the Earth's
oblateness and the lunar figure act on the correction below 1e-5 relative).

Measurement: the egress constraint of
:func:`spintrack.models.orbit.measurements.moon_egress_constraint` with the offset
added to the Moon's geometric position before light time and aberration,
``h(t) = n_j(t) . m(t; delta) + sin(phi(delta) + zeta) = 0``, solved by
Newton from the measured time along the *known* spacecraft trajectory
(the simulation truth or an orbit solution).  Partials
``dt_c/d delta = -(dh/d delta)/(dh/dt)`` by jax, times ``B(tau)``.

Solution: Gauss-Newton (re-linearised every iteration; the constraint is
non-linear in ``delta`` through the Moon's direction and radius), step
halving if the cost does not fall, converged when every parameter moves
by < 1e-3 of its sigma.  Covariance ``(J^T W J)^-1`` with the a-priori
timing sigma, and scaled by chi^2/dof; the Moon's position covariance at
any time is ``B P B^T`` (:meth:`MoonSolution.position_covariance`).

Time corrections (Table 4-IX) are not estimated here: the report used
corrected transit times (Figure 4-23) or none (Figure 4-24, -50..480 km);
add them to ``obs.t`` beforehand.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "MODELS",
    "MoonTransition",
    "moon_transition",
    "MoonCorrection",
    "MoonSolution",
    "egress_times_with_offset",
    "make_correction",
    "solve_moon_position",
]

MODELS = ("orbit", "per-day", "constant")
XTOL_SIGMA = 1e-3
MAX_ITERATIONS = 30
RK4_STEP_S = 3600.0
CHUNK_ROWS = 128


def _mu():
    """GM of the Earth plus the Moon (km^3/s^2): the geocentric Moon's central term."""
    from spintrack.models.orbit.forces import GM_EARTH_KM3_S2, GM_MOON_KM3_S2

    return GM_EARTH_KM3_S2 + GM_MOON_KM3_S2



# --------------------------------------------------------------------------
# The Moon's transition matrix about DE421


@dataclass
class MoonTransition:
    """Phi(tau, tau_ref) (6x6) of the Moon's geocentric variational equations at RK4 nodes."""

    tau_ref_s: float
    tau_nodes_s: np.ndarray      # (K,) increasing, spacing RK4_STEP_S, contains tau_ref_s
    phi: np.ndarray              # (K, 6, 6)
    phi_rate: np.ndarray         # (K, 6, 6) dPhi/dtau = A Phi

    def __call__(self, tau_s):
        """Phi at ``tau_s`` (N,) -> (N, 6, 6), cubic Hermite between nodes (error ~ (w h)^4 / 384 ~ 1e-12)."""
        tau = np.atleast_1d(np.asarray(tau_s, dtype=float))
        h = self.tau_nodes_s[1] - self.tau_nodes_s[0]
        if np.any(tau < self.tau_nodes_s[0] - 1e-6) or np.any(tau > self.tau_nodes_s[-1] + 1e-6):
            raise ValueError("MoonTransition: time outside the integrated arc")
        u = (tau - self.tau_nodes_s[0]) / h
        k = np.clip(np.floor(u).astype(int), 0, len(self.tau_nodes_s) - 2)
        s = (u - k)[:, None, None]
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        return (h00 * self.phi[k] + h * h10 * self.phi_rate[k] + h01 * self.phi[k + 1]
                + h * h11 * self.phi_rate[k + 1])


def _de421_geocentric(epoch, tau_s, body):
    from spintrack.models.ephemeris import BODY_NAMES, ephemeris
    from spintrack.models.timescales import timescale

    eph = ephemeris()
    times = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + np.asarray(tau_s, dtype=float) / 86400.0)
    return np.asarray((eph[BODY_NAMES[body]] - eph["earth"]).at(times).position.km, dtype=np.float64).T


def _gravity_gradient(r_moon, r_sun, mu, gm_sun):
    """(N, 3, 3) d a / d r of the geocentric Moon: Earth-Moon point mass + the Sun's tidal term."""
    eye = np.eye(3)

    def grad(r, gm):
        n = np.linalg.norm(r, axis=1)[:, None, None]
        return gm * (3.0 * r[:, :, None] * r[:, None, :] / n**5 - eye / n**3)

    return grad(r_moon, mu) + grad(r_moon - r_sun, gm_sun)


def moon_transition(epoch, tau_ref_s, tau_start_s, tau_end_s, step_s=RK4_STEP_S) -> MoonTransition:
    """Integrate dPhi/dtau = [[0, I], [G(tau), 0]] Phi, Phi(tau_ref) = I, over [tau_start, tau_end] (s TDB
    after the skyfield ``epoch``), forwards and backwards from ``tau_ref_s`` by RK4 (``step_s``)."""
    from spintrack.models.orbit.forces import GM_SUN_KM3_S2

    mu = _mu()
    lo = tau_ref_s - step_s * np.ceil(max(tau_ref_s - tau_start_s, 0.0) / step_s)
    hi = tau_ref_s + step_s * np.ceil(max(tau_end_s - tau_ref_s, 0.0) / step_s)
    n_back = int(round((tau_ref_s - lo) / step_s))
    n_fwd = int(round((hi - tau_ref_s) / step_s))
    half = tau_ref_s + 0.5 * step_s * np.arange(-2 * n_back, 2 * n_fwd + 1)
    G = _gravity_gradient(_de421_geocentric(epoch, half, "moon"), _de421_geocentric(epoch, half, "sun"),
                          mu, GM_SUN_KM3_S2)

    def A(i):
        a = np.zeros((6, 6))
        a[:3, 3:] = np.eye(3)
        a[3:, :3] = G[i]
        return a

    i_ref = 2 * n_back
    phis = {i_ref: np.eye(6)}
    for direction, n in ((1, n_fwd), (-1, n_back)):
        phi = np.eye(6)
        h = direction * step_s
        for j in range(n):
            i0 = i_ref + direction * 2 * j
            k1 = A(i0) @ phi
            k2 = A(i0 + direction) @ (phi + 0.5 * h * k1)
            k3 = A(i0 + direction) @ (phi + 0.5 * h * k2)
            k4 = A(i0 + 2 * direction) @ (phi + h * k3)
            phi = phi + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            phis[i0 + 2 * direction] = phi
    idx = sorted(phis)
    phi = np.stack([phis[i] for i in idx])
    rate = np.stack([A(i) @ phis[i] for i in idx])
    return MoonTransition(float(tau_ref_s), half[idx], phi, rate)


# --------------------------------------------------------------------------
# Parameterisation delta(tau) = B(tau) p


@dataclass
class MoonCorrection:
    """The linear map from parameters to the Moon's position correction, ``delta(tau) = B(tau) p``."""

    model: str
    names: list
    days: list = field(default_factory=list)           # "per-day": the day labels, in parameter order
    transition: MoonTransition | None = None           # "orbit"

    def basis(self, tau_s, day=None) -> np.ndarray:
        """(N, 3, P) at ``tau_s`` (N,); ``day`` (N,) labels for ``per-day``."""
        tau = np.atleast_1d(np.asarray(tau_s, dtype=float))
        n = tau.size
        if self.model == "constant":
            return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        if self.model == "orbit":
            return self.transition(tau)[:, :3, :]
        B = np.zeros((n, 3, 3 * len(self.days)))
        index = {d: i for i, d in enumerate(self.days)}
        for i, d in enumerate(np.asarray(day).astype(str).reshape(-1)):
            if d not in index:
                raise ValueError(f"MoonCorrection: no parameters for day {d!r}")
            B[i, :, 3 * index[d]:3 * index[d] + 3] = np.eye(3)
        return B

    def offset_km(self, p, tau_s, day=None) -> np.ndarray:
        """(N, 3) correction delta(tau) (GCRS km)."""
        return np.einsum("nij,j->ni", self.basis(tau_s, day), np.asarray(p, dtype=float))


def make_correction(model, obs, epoch, tau_ref_s=None, tau_span_s=None) -> MoonCorrection:
    """The :class:`MoonCorrection` of ``model`` for the observations (``tau_ref_s``: orbit model epoch,
    default the middle of the data; ``tau_span_s``: (start, end) of the transition table)."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if model == "constant":
        return MoonCorrection(model, ["dx_km", "dy_km", "dz_km"])
    if model == "per-day":
        days = sorted(set(obs.day.tolist()))
        return MoonCorrection(model, [f"{c}_{d}" for d in days for c in ("dx_km", "dy_km", "dz_km")], days)
    lo, hi = float(np.min(obs.tau_s)), float(np.max(obs.tau_s))
    ref = 0.5 * (lo + hi) if tau_ref_s is None else float(tau_ref_s)
    a, b = (min(lo, ref) - 86400.0, max(hi, ref) + 86400.0) if tau_span_s is None else tau_span_s
    return MoonCorrection(model, ["dx0_km", "dy0_km", "dz0_km", "dvx0_km_s", "dvy0_km_s", "dvz0_km_s"],
                          transition=moon_transition(epoch, ref, min(a, ref), max(b, ref)))


# --------------------------------------------------------------------------
# Egress with a displaced Moon (jax)


def _kernels():
    from spintrack.models.jaxconfig import jax, jnp
    from spintrack.models.orbit.forces import chebyshev_position
    from spintrack.models.orbit.integrate import interpolate_state
    from spintrack.models.orbit.measurements import C_KM_S, MOON_RADIUS_KM, aberrate, slit_normal

    def apparent(tables, tau, r, v, off):
        """As measurements.moon_apparent with ``off`` added to the geometric geocentric Moon."""
        v_earth = chebyshev_position(tables.earth_velocity, tau)

        def light_time(_, lt):
            p = chebyshev_position(tables.moon, tau - lt) + off - lt * v_earth - r
            return jnp.sqrt(jnp.sum(p * p)) / C_KM_S

        lt = jax.lax.fori_loop(0, 4, light_time, jnp.zeros_like(tau))
        p = chebyshev_position(tables.moon, tau - lt) + off - lt * v_earth - r
        a = aberrate(p, v_earth + v, lt)
        return a / jnp.sqrt(jnp.sum(a * a)), lt * C_KM_S

    def row(traj, tables, att, t_obs, tau_obs, slit_index, zeta, off):
        def h_of(t, tau, o):
            x = interpolate_state(traj, tau)
            m, d = apparent(tables, tau, x[:3], x[3:], o)
            return slit_normal(att, t, slit_index) @ m + jnp.sin(jnp.arcsin(MOON_RADIUS_KM / d) + zeta)

        def H(dt):
            return h_of(t_obs + dt, tau_obs + dt, off)

        def newton(_, dt):
            h, hdot = jax.jvp(H, (dt,), (jnp.ones_like(dt),))
            return dt - h / hdot

        dt = jax.lax.fori_loop(0, 4, newton, jnp.zeros_like(t_obs))
        _, hdot = jax.jvp(H, (dt,), (jnp.ones_like(dt),))
        g = jax.jacfwd(h_of, argnums=2)(t_obs + dt, tau_obs + dt, off)
        return t_obs + dt, -g / hdot

    return jax.jit(jax.vmap(row, in_axes=(None, None, 0, 0, 0, 0, 0, 0)))


_ROWS = None


def egress_times_with_offset(traj, tables, att, t_guess, tau_guess, slit_index, zeta_rad, offset_km):
    """Egress times nearest ``t_guess`` with the Moon displaced by ``offset_km`` (N, 3), and
    ``dt_c/d offset`` (N, 3) s/km.  Rows as :func:`spintrack.models.orbit.measurements.moon_transit_and_partials`
    (``traj`` the known spacecraft trajectory, ``tau_guess`` orbit TDB seconds of ``t_guess``)."""
    from spintrack.models.sensors.base import pad_rows

    global _ROWS
    if _ROWS is None:
        _ROWS = _kernels()
    arrays = (np.asarray(att, dtype=np.float64).reshape(-1, 9), np.asarray(t_guess, dtype=np.float64).reshape(-1),
              np.asarray(tau_guess, dtype=np.float64).reshape(-1), np.asarray(slit_index, dtype=np.int64).reshape(-1),
              np.asarray(zeta_rad, dtype=np.float64).reshape(-1), np.asarray(offset_km, dtype=np.float64).reshape(-1, 3))
    n = arrays[1].size
    t_out, g_out = [], []
    for start in range(0, max(n, 1), CHUNK_ROWS):
        part = [pad_rows(a[start:start + CHUNK_ROWS], CHUNK_ROWS) for a in arrays]
        t_c, g = _ROWS(traj, tables, *part)
        t_out.append(np.asarray(t_c))
        g_out.append(np.asarray(g))
    return np.concatenate(t_out)[:n], np.concatenate(g_out)[:n]


# --------------------------------------------------------------------------
# Solution


@dataclass
class MoonSolution:
    """Result of :func:`solve_moon_position` (km, km/s; residuals in us)."""

    correction: MoonCorrection
    values: np.ndarray
    covariance: np.ndarray            # a-priori (timing sigma)
    covariance_scaled: np.ndarray     # times the variance factor
    variance_factor: float
    rms_residual_us: float
    residuals_us: np.ndarray
    n_used: int
    iterations: int
    converged: bool
    reason: str
    history: list = field(default_factory=list)
    epoch: object = None
    elapsed_s: float = 0.0

    @property
    def names(self):
        return self.correction.names

    @property
    def sigma(self):
        return np.sqrt(np.diag(self.covariance))

    def offset_km(self, tau_s, day=None):
        """(N, 3) estimated correction to DE421 (GCRS km): Moon = DE421 + offset."""
        return self.correction.offset_km(self.values, tau_s, day)

    def position_covariance(self, tau_s, day=None, scaled=False):
        """(N, 3, 3) covariance (km^2) of the Moon's position at ``tau_s``: B P B^T."""
        B = self.correction.basis(tau_s, day)
        P = self.covariance_scaled if scaled else self.covariance
        return np.einsum("nip,pq,njq->nij", B, P, B)

    def moon_position_km(self, tau_s, day=None):
        """(N, 3) geometric geocentric Moon: DE421 at ``tau_s`` plus the estimated correction."""
        return _de421_geocentric(self.epoch, tau_s, "moon") + self.offset_km(tau_s, day)


def solve_moon_position(obs, trajectory, epoch, *, tables=None, model="orbit", p0=None, tau_ref_s=None,
                        correction: MoonCorrection | None = None, max_iterations=MAX_ITERATIONS,
                        xtol=XTOL_SIGMA, reject_k=None) -> MoonSolution:
    """Estimate the Moon's position correction from egress transits (seed 001, Ch. 4 II.B.4).

    ``obs``: :class:`spintrack.filters.navigation.differential_correction.NavObservations` (per-set attitudes given); ``trajectory``:
    the spacecraft's known trajectory (:class:`spintrack.models.orbit.integrate.Trajectory`, tau = 0 at the
    skyfield ``epoch``), e.g. a simulation truth or ``OrbitSolution.trajectory``; ``tables``: the
    a-priori Moon (DE421, :func:`spintrack.models.orbit.measurements.moon_tables`; built if None); ``model``:
    ``"orbit"``, ``"per-day"`` or ``"constant"`` (module docstring); ``p0``: starting parameters
    (default zero, i.e. DE421); ``reject_k``: after convergence drop rows beyond k x RMS, re-solve.
    """
    import time as _time

    from spintrack.filters.navigation.differential_correction import _normal_solve
    from spintrack.models.orbit import measurements as M

    started = _time.perf_counter()
    if len(obs) == 0:
        raise ValueError("solve_moon_position: no observations")
    if tables is None:
        end = float(trajectory.t_s[-1])
        tables = M.moon_tables(epoch, -86400.0, end + 86400.0)
    corr = correction if correction is not None else make_correction(model, obs, epoch, tau_ref_s)
    B = corr.basis(obs.tau_s, obs.day)
    n_p = B.shape[2]
    if len(obs) <= n_p:
        raise ValueError(f"solve_moon_position: {len(obs)} transits for {n_p} parameters")
    p = np.zeros(n_p) if p0 is None else np.asarray(p0, dtype=float).copy()
    w_all = np.full(len(obs), 1.0 / (obs.sigma_us * 1e-6) ** 2)

    def evaluate(pp, mask):
        off = np.einsum("nij,j->ni", B[mask], pp)
        t_c, g = egress_times_with_offset(trajectory, tables, obs.attitude[mask], obs.t[mask], obs.tau_s[mask],
                                          obs.slit[mask] - 1, obs.zeta_rad[mask], off)
        r = obs.t[mask] - t_c
        J = -np.einsum("ni,nip->np", g, B[mask])
        return r, J

    history, total_it = [], 0
    used = np.ones(len(obs), dtype=bool)
    converged, reason = False, "not started"
    for k_reject in ([None] if reject_k is None else [None, reject_k]):
        if k_reject is not None:
            r, _ = evaluate(p, np.ones(len(obs), dtype=bool))
            used = np.abs(r) <= k_reject * np.sqrt(np.mean(r[used] ** 2))
        w = w_all[used]
        r, J = evaluate(p, used)
        cost = float(np.sum(w * r**2))
        converged, reason = False, "iteration limit"
        for _ in range(max_iterations):
            total_it += 1
            step, cov, _ = _normal_solve(J, r, w)
            sig = np.sqrt(np.maximum(np.diag(cov), 1e-300))
            lam = 1.0
            for _ in range(9):
                trial = p + lam * step
                r_new, J_new = evaluate(trial, used)
                new = float(np.sum(w * r_new**2))
                if np.isfinite(new) and new <= cost * (1.0 + 1e-12):
                    break
                lam *= 0.5
            else:
                converged = float(np.max(np.abs(step) / sig)) < 10 * xtol
                reason = "converged (cost at round-off)" if converged else "step halving failed to lower the cost"
                break
            moved = float(np.max(np.abs(lam * step) / sig))
            p, r, J, cost = trial, r_new, J_new, new
            history.append({"iteration": len(history) + 1, "n": int(used.sum()),
                            "rms_us": float(np.sqrt(np.mean(r**2)) * 1e6), "step_sigma": moved, "lambda": lam})
            if moved < xtol:
                converged, reason = True, "converged"
                break
    r_all, _ = evaluate(p, np.ones(len(obs), dtype=bool))
    r, J = evaluate(p, used)
    w = w_all[used]
    _, cov, _ = _normal_solve(J, r, w)
    dof = max(int(used.sum()) - n_p, 1)
    vf = float(np.sum(w * r**2)) / dof
    return MoonSolution(correction=corr, values=p, covariance=cov, covariance_scaled=cov * vf, variance_factor=vf,
                        rms_residual_us=float(np.sqrt(np.mean(r**2)) * 1e6), residuals_us=r_all * 1e6,
                        n_used=int(used.sum()), iterations=total_it, converged=converged, reason=reason,
                        history=history, epoch=epoch, elapsed_s=_time.perf_counter() - started)
