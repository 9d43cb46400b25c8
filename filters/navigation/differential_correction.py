"""Orbit from Moon-egress (or probe) transits: batch differential correction (seed 001, Ch. 4 I.A.3).

The unknowns are the spacecraft state at the orbit epoch ``x0 = (r, v)``
(GCRS km, km/s; 6), optionally the Moon time corrections of Chapter 2 E /
Table 4-IX: one per (day, slit) (``estimate_corrections``, Table 4-IX's
form) or the few coefficients of the phase law (``correction_model="phase"``:
``c = a_j + b_j (90 - i) / 90``, i the Moon's phase angle), and for a probe
the right ascension and declination of its ejection (8 unknowns with
``x0``: the form of eq. 16).  Each observation is a measured transit time
with the attitude of its data set *given* (from the attitude solver or a
simulation's truth).

Each iteration (the report's "better reference trajectories may be
obtained, and the entire process may be repeated"):

1. propagate the reference trajectory from the current ``x0`` with the
   full force model and its transition matrix
   (:func:`spintrack.models.orbit.integrate.propagate_orbit`): this *rectifies* the
   reference arc, so the linearisation is always about the current best
   orbit, never about the first guess;
2. predicted transit nearest each measured time and its partials
   ``dt_c/dx0 = -(dh/dx) Phi / (dh/dt)`` (eq. 18;
   :func:`spintrack.models.orbit.measurements.moon_transit_and_partials`);
3. residuals ``r = t + c - t_c`` (s), weights ``1/sigma^2``, a
   Gauss-Newton step from the SVD of the column-equilibrated weighted
   Jacobian; the step is halved (up to 8 times) if the re-propagated cost
   does not fall;
4. converged when every parameter moves by less than ``xtol`` (1e-3) of
   its 1-sigma.

Long gaps (the report could not converge across the 19-day gap between
6 and 25 September): ``arc_extension=True`` first solves the data of the
first day group, then adds the groups one at a time, re-linearising from
the previous solution each time, so the linearisation never has to bridge
more than one extension of the arc from a poor guess.

Covariance: ``(J^T W J)^-1`` with the a-priori timing sigma, and the same
scaled by the post-fit variance factor (chi^2 / dof).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "NavObservations",
    "OrbitSolution",
    "ProbeSetup",
    "observations_from_simulation",
    "solve_orbit",
    "position_errors",
    "rsw_basis",
]

XTOL_SIGMA = 1e-3
MAX_ITERATIONS = 30


@dataclass
class NavObservations:
    """Moon trailing-edge (or probe) transit times, one row per transit.

    ``t``: measured time (s after the day's tape epoch); ``tau_s``: TDB
    seconds after the orbit epoch at ``t``; ``slit`` 1..3; ``attitude``
    (N, 9) in :data:`spintrack.models.orbit.measurements.ATTITUDE_KEYS` order (ICRF);
    ``zeta_rad`` slit half-width; ``day`` label of the time-correction
    group; ``set_key`` data set.
    """

    t: np.ndarray
    tau_s: np.ndarray
    slit: np.ndarray
    attitude: np.ndarray
    zeta_rad: np.ndarray
    day: np.ndarray
    set_key: np.ndarray | None = None
    sigma_us: float = 5.0

    def __post_init__(self):
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        n = self.t.size
        self.tau_s = np.asarray(self.tau_s, dtype=np.float64).reshape(-1)
        self.slit = np.asarray(self.slit, dtype=np.int64).reshape(-1)
        self.attitude = np.asarray(self.attitude, dtype=np.float64).reshape(n, 9)
        self.zeta_rad = np.broadcast_to(np.asarray(self.zeta_rad, dtype=np.float64), (n,)).copy()
        self.day = np.asarray(self.day).astype(str).reshape(-1)
        self.set_key = np.zeros(n, dtype=np.int64) if self.set_key is None else np.asarray(self.set_key).reshape(-1)
        for name in ("tau_s", "slit", "day", "set_key"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"NavObservations.{name} has {getattr(self, name).shape[0]} rows, t has {n}")
        if n and not np.isin(self.slit, (1, 2, 3)).all():
            raise ValueError("NavObservations.slit must be 1, 2 or 3")

    def __len__(self):
        return self.t.size

    def select(self, mask) -> "NavObservations":
        m = np.asarray(mask)
        return NavObservations(self.t[m], self.tau_s[m], self.slit[m], self.attitude[m], self.zeta_rad[m],
                               self.day[m], self.set_key[m], self.sigma_us)


@dataclass(frozen=True)
class ProbeSetup:
    """Probe navigation: known speed, ejection direction (RA, Dec) unknown (starting values)."""

    dv_km_s: float
    ra_deg: float
    dec_deg: float


@dataclass
class OrbitSolution:
    """Result of :func:`solve_orbit` (units: km, km/s, s; corrections in us)."""

    state: np.ndarray                 # (6,) at the orbit epoch
    names: list                       # parameter names, in covariance order
    values: np.ndarray                # all parameters
    covariance: np.ndarray            # a-priori (timing sigma) covariance
    covariance_scaled: np.ndarray     # times the variance factor
    variance_factor: float
    rms_residual_us: float
    residuals_us: np.ndarray
    n_used: int
    iterations: int
    converged: bool
    reason: str
    corrections_us: dict = field(default_factory=dict)      # (day, slit) -> (value, sigma)
    probe_direction_deg: tuple | None = None                # (ra, dec) if probe
    history: list = field(default_factory=list)
    trajectory: object = None
    elapsed_s: float = 0.0
    correction_model: str = "none"                          # none | day-slit | phase
    phase_coefficients_us: dict = field(default_factory=dict)  # "a1".."a3", "b1".."b3" (or "b") -> (value, sigma)
    phase_deg: np.ndarray | None = None                     # Moon phase angle per row (phase model)
    nonlinearity: dict | None = None                        # see _nonlinearity (nonlinearity_check=True)
    used: np.ndarray | None = None                          # (N,) rows in the fit (False: rejected, reject_k)
    dof: int = 0                                            # n_used - unknowns
    rejection_threshold_us: float | None = None             # the last k x RMS that rejected rows (None: none)

    @property
    def n_rejected(self) -> int:
        return 0 if self.used is None else int((~self.used).sum())

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))

    def position_sigma_km(self) -> np.ndarray:
        return self.sigma[:3]


def observations_from_simulation(sim, attitude="given", sigma_us=None) -> NavObservations:
    """:class:`NavObservations` from a :class:`spintrack.models.orbit.simulate_nav.NavSimulation`."""
    from spintrack.models.orbit.measurements import ATTITUDE_KEYS

    source = sim.attitude_given if attitude == "given" else sim.attitude_true
    att = np.array([[source[int(k)][name] for name in ATTITUDE_KEYS] for k in sim.set_key]).reshape(-1, 9)
    return NavObservations(sim.t, sim.tau_s, sim.slit, att, sim.zeta_rad, sim.date, sim.set_key,
                           sigma_us if sigma_us is not None else 5.0)


def rsw_basis(state):
    """(3, 3) rows: radial, along-track, cross-track (orbit normal) unit vectors at ``state``."""
    r, v = np.asarray(state[:3]), np.asarray(state[3:])
    rh = r / np.linalg.norm(r)
    w = np.cross(r, v)
    wh = w / np.linalg.norm(w)
    return np.stack([rh, np.cross(wh, rh), wh])


def position_errors(traj_est, traj_true, tau_s):
    """(N, 3) GCRS position differences true - estimated and (N, 3) in radial/along/cross (km)."""
    from spintrack.models.orbit.integrate import interpolate_state

    out, rsw = [], []
    for tau in np.atleast_1d(tau_s):
        xt = np.asarray(interpolate_state(traj_true, float(tau)))
        xe = np.asarray(interpolate_state(traj_est, float(tau)))
        d = xt[:3] - xe[:3]
        out.append(d)
        rsw.append(rsw_basis(xt) @ d)
    return np.asarray(out), np.asarray(rsw)


class _Problem:
    """Residuals and Jacobian of the differential correction for one parameter vector."""

    def __init__(self, obs, epoch, force_model, tables, step_s, n_steps, estimate_corrections, probe,
                 correction_apriori_us):
        self.obs = obs
        self.fm = force_model
        self.tables = tables
        self.step_s = step_s
        self.n_steps = n_steps
        self.probe = probe
        self.names = ["x_km", "y_km", "z_km", "vx_km_s", "vy_km_s", "vz_km_s"]
        if probe is not None:
            self.names += ["ejection_ra_deg", "ejection_dec_deg"]
        self.groups = []
        self.n_state = 8 if probe is not None else 6
        self.phase_f = None
        if isinstance(estimate_corrections, tuple) and estimate_corrections[0] == "phase":
            # Ch. 2 E phase law: c = a_j + b_j f(i) (or a common b): a known design, few unknowns
            _, f, common = estimate_corrections
            self.phase_f = np.asarray(f, dtype=np.float64)
            slits = sorted({int(s) for s in obs.slit})
            cols = [("a", j) for j in slits] + ([("b", 0)] if common else [("b", j) for j in slits])
            self.groups = cols
            self.names += [f"phase_{k}_slit{j}_us" if j else "phase_b_us" for k, j in cols]
            self.C = np.zeros((len(obs), len(cols)))
            for c_i, (k, j) in enumerate(cols):
                on = (obs.slit == j) if j else np.ones(len(obs), dtype=bool)
                self.C[:, c_i] = np.where(on, 1.0 if k == "a" else self.phase_f, 0.0)
        else:
            if estimate_corrections:
                self.groups = sorted({(d, int(s)) for d, s in zip(obs.day, obs.slit)})
                self.names += [f"c_{d}_slit{s}_us" for d, s in self.groups]
            index = {g: i for i, g in enumerate(self.groups)}
            self.C = np.zeros((len(obs), len(self.groups)))
            for i, (d, s) in enumerate(zip(obs.day, obs.slit)):
                if self.groups:
                    self.C[i, index[(d, int(s))]] = 1.0
        self.correction_apriori_us = correction_apriori_us

    def evaluate(self, p, mask=None):
        """(residuals s (N,), Jacobian (N, n), trajectory) at parameters ``p``."""
        from spintrack.models.jaxconfig import jnp
        from spintrack.models.orbit import measurements as M
        from spintrack.models.orbit.integrate import propagate_orbit

        obs = self.obs if mask is None else self.obs.select(mask)
        C = self.C if mask is None else self.C[mask]
        x0 = jnp.asarray(p[:6])
        traj = propagate_orbit(self.fm, 0.0, x0, self.step_s, self.n_steps, True)
        if self.probe is None:
            t_c, dtc, _ = M.moon_transit_and_partials(traj, self.tables, obs.attitude, obs.t, obs.tau_s,
                                                      obs.slit - 1, obs.zeta_rad)
        else:
            ra, dec = np.radians(p[6]), np.radians(p[7])
            u = np.asarray(M.probe_direction_unit(ra, dec))
            x0p = x0 + jnp.concatenate([jnp.zeros(3), self.probe.dv_km_s * jnp.asarray(u)])
            traj_p = propagate_orbit(self.fm, 0.0, x0p, self.step_s, self.n_steps, True)
            t_c, dtc, _ = M.probe_transit_and_partials(traj, traj_p, obs.attitude, obs.t, obs.tau_s, obs.slit - 1,
                                                       self.probe.dv_km_s, ra, dec)
            dtc = np.asarray(dtc).copy()
            dtc[:, 6:8] *= np.pi / 180.0          # per degree
        c = p[self.n_state:] * 1e-6
        r = obs.t + C @ c - np.asarray(t_c)
        J = np.concatenate([-np.asarray(dtc), C * 1e-6], axis=1)
        return r, J, traj


def _normal_solve(J, r, w, rcond=1e-12, prior=None):
    """Gauss-Newton step and covariance from the SVD of the equilibrated weighted Jacobian."""
    A = J * np.sqrt(w)[:, None]
    b = r * np.sqrt(w)
    if prior is not None:     # (rows of the a-priori: value weights on some parameters, zero mean)
        Ap, bp = prior
        A = np.vstack([A, Ap])
        b = np.concatenate([b, bp])
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    U, s, Vt = np.linalg.svd(A / scale, full_matrices=False)
    keep = s > rcond * s[0]
    inv = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    step = -(Vt.T @ (inv * (U.T @ b))) / scale
    cov = (Vt.T * inv**2) @ Vt / np.outer(scale, scale)
    return step, cov, int(keep.sum())


def solve_orbit(obs: NavObservations, x0_guess, epoch, *, force_model=None, tables=None, step_s=None,
                estimate_corrections=False, correction_apriori_us=None, probe: ProbeSetup | None = None,
                max_iterations=MAX_ITERATIONS, xtol=XTOL_SIGMA, arc_extension=False, reject_k=None, reject_passes=3,
                tau_end_s=None, area_to_mass_m2_kg=0.01, correction_model=None, phase_common_slope=False,
                nonlinearity_check=False) -> OrbitSolution:
    """Batch differential correction of the state at ``epoch`` (a skyfield Time; tau = 0).

    ``force_model``/``tables``: as built by :func:`spintrack.models.orbit.forces.build_force_model`
    and :func:`spintrack.models.orbit.measurements.moon_tables` over the arc (built here if None);
    ``correction_model``: None (``"day-slit"`` if ``estimate_corrections`` else ``"none"``),
    ``"day-slit"`` (one free correction per (day, slit), Table 4-IX's form) or ``"phase"``
    (the Ch. 2 E phase law ``c = a_j + b_j (90 - i)/90``, i the Moon's phase angle seen from the
    spacecraft on the first-guess orbit: 6 unknowns, 4 with ``phase_common_slope``);
    ``correction_apriori_us``: a-priori sigma of the time corrections / phase-law coefficients
    (None: unconstrained);
    ``reject_k``: after convergence drop transits beyond k x RMS and re-solve, up to ``reject_passes``
    times (the attitude solver's loop, :func:`spintrack.filters.estimation.rejection.reject_pass`; the
    variance factor is then corrected for the truncation as there);
    ``nonlinearity_check``: measure the second-order term of the residuals over the 1-sigma
    ellipsoid (12 extra propagations; :attr:`OrbitSolution.nonlinearity`).
    """
    # Long because: the options (corrections, probe, arc extension, rejection, nonlinearity check) each add a
    # few lines around one Gauss-Newton loop whose state they share; split, each piece would take it all.
    import time as _time

    from spintrack.filters.estimation.rejection import reject_pass, variance_factor
    from spintrack.models.orbit import measurements as M
    from spintrack.models.orbit.forces import build_force_model
    from spintrack.models.orbit.integrate import GEO_STEP_S

    started = _time.perf_counter()
    if len(obs) == 0:
        raise ValueError("solve_orbit: no observations")
    if np.min(obs.tau_s) < 0:
        raise ValueError("solve_orbit: observations before the orbit epoch (choose an earlier epoch)")
    step_s = GEO_STEP_S if step_s is None else float(step_s)
    end = float(np.max(obs.tau_s)) if tau_end_s is None else float(tau_end_s)
    n_steps = M.arc_steps(end, step_s)
    if force_model is None:
        force_model = build_force_model(epoch, -2 * step_s, (n_steps + 2) * step_s, area_to_mass_m2_kg=area_to_mass_m2_kg)
    if tables is None and probe is None:
        tables = M.moon_tables(epoch, -86400.0, n_steps * step_s + 86400.0)
    if correction_model is None:
        correction_model = "day-slit" if estimate_corrections else "none"
    if correction_model not in ("none", "day-slit", "phase"):
        raise ValueError(f"solve_orbit: correction_model {correction_model!r} (want none, day-slit, phase)")
    design = correction_model == "day-slit"
    phase_deg = None
    if correction_model == "phase":
        if probe is not None:
            raise ValueError("solve_orbit: the phase law is for Moon transits")
        phase_deg = _phase_angles_deg(obs, epoch, force_model, x0_guess, step_s, n_steps)
        from spintrack.models.orbit.simulate_nav import phase_law_function
        design = ("phase", phase_law_function(phase_deg), bool(phase_common_slope))
    problem = _Problem(obs, epoch, force_model, tables, step_s, n_steps, design, probe,
                       correction_apriori_us)
    p = np.concatenate([np.asarray(x0_guess, dtype=float)[:6],
                        [] if probe is None else [probe.ra_deg, probe.dec_deg],
                        np.zeros(len(problem.groups))])
    w_all = np.full(len(obs), 1.0 / (obs.sigma_us * 1e-6) ** 2)
    prior = None
    if problem.groups and correction_apriori_us is not None:
        k = len(problem.groups)
        Ap = np.zeros((k, p.size))
        Ap[:, problem.n_state:] = np.eye(k) / correction_apriori_us
        prior = (Ap, None)

    history = []
    used = np.ones(len(obs), dtype=bool)
    if arc_extension:
        days = []
        for d in obs.day[np.argsort(obs.tau_s, kind="stable")]:
            if d not in days:
                days.append(d)
        stages = [np.isin(obs.day, days[: i + 1]) for i in range(len(days))]
    else:
        stages = [np.ones(len(obs), dtype=bool)]
    total_iter = 0
    converged, reason = False, "not started"
    threshold_w, n_pass = None, 0
    while True:
        for stage_mask in stages:
            mask = stage_mask & used
            p, it, converged, reason = _iterate(problem, p, mask, w_all, prior, max_iterations, xtol, history)
            total_iter += it
        if reject_k is None or n_pass >= reject_passes or not converged:
            break
        # the attitude solver's k-sigma loop (spintrack.filters.estimation.rejection.reject_pass): drop the
        # transits beyond reject_k x RMS of the kept ones, re-solve, until none goes or the passes run out
        r, _, _ = problem.evaluate(p)
        new_used, thr = reject_pass(r / (obs.sigma_us * 1e-6), used, reject_k)
        n_pass += 1
        if new_used.sum() == used.sum():
            break
        used, threshold_w = new_used, thr
        stages = [np.ones(len(obs), dtype=bool)]
    r, J, traj = problem.evaluate(p)
    mask = used
    w = w_all[mask]
    _, cov, rank = _normal_solve(J[mask], r[mask], w, prior=_prior_rows(prior, p))
    if rank < p.size:
        # a rank-deficient normal matrix (e.g. under 2 h of probe sightings) has no solution, whatever
        # the steps did: its truncated-SVD covariance would report sigmas of zero along the null space
        converged, reason = False, f"rank deficient: {rank} of {p.size} unknowns determined"
    dof = max(int(mask.sum()) - p.size, 1)
    # chi^2 / dof, corrected for the truncation of the kept residuals when transits were rejected
    vf = variance_factor(r[mask] * np.sqrt(w), dof, threshold_w)
    corr, phase_coef = {}, {}
    if problem.phase_f is None:
        for i, g in enumerate(problem.groups):
            j = problem.n_state + i
            corr[g] = (float(p[j]), float(np.sqrt(cov[j, j])))
    else:
        sl = slice(problem.n_state, p.size)
        for i, (k, j) in enumerate(problem.groups):
            phase_coef[f"{k}{j}" if j else k] = (float(p[problem.n_state + i]),
                                                  float(np.sqrt(cov[problem.n_state + i, problem.n_state + i])))
        # the law's correction per (day, slit) at the day's mean phase, with its sigma: Table 4-IX's form
        for d, s_ in sorted({(d, int(s_)) for d, s_ in zip(obs.day, obs.slit)}):
            rows = (obs.day == d) & (obs.slit == s_)
            g = problem.C[rows].mean(axis=0)
            corr[(d, s_)] = (float(g @ p[sl]), float(np.sqrt(g @ cov[sl, sl] @ g)))
    nonlin = _nonlinearity(problem, p, cov, w_all, mask) if nonlinearity_check else None
    return OrbitSolution(
        state=p[:6].copy(), names=problem.names, values=p.copy(), covariance=cov, covariance_scaled=cov * vf,
        variance_factor=vf, rms_residual_us=float(np.sqrt(np.mean(r[mask] ** 2)) * 1e6), residuals_us=r * 1e6,
        n_used=int(mask.sum()), iterations=total_iter, converged=converged, reason=reason, corrections_us=corr,
        probe_direction_deg=None if probe is None else (float(p[6]), float(p[7])), history=history,
        trajectory=traj, elapsed_s=_time.perf_counter() - started, correction_model=correction_model,
        phase_coefficients_us=phase_coef, phase_deg=phase_deg, nonlinearity=nonlin, used=used.copy(),
        dof=int(dof), rejection_threshold_us=None if threshold_w is None else float(threshold_w * obs.sigma_us))


def _phase_angles_deg(obs, epoch, force_model, x0_guess, step_s, n_steps):
    """Moon phase angle (deg) per row, seen from the first-guess orbit at each data set's mean time."""
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.orbit.integrate import interpolate_state, propagate_orbit
    from spintrack.models.orbit.simulate_nav import moon_phase_angle_deg

    traj = propagate_orbit(force_model, 0.0, jnp.asarray(np.asarray(x0_guess, dtype=float)[:6]), step_s, n_steps,
                           False)
    keys, inv = np.unique(np.stack([obs.day, obs.set_key.astype(str)], axis=1), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    tau = np.array([obs.tau_s[inv == k].mean() for k in range(len(keys))])
    r = np.array([np.asarray(interpolate_state(traj, float(t)))[:3] for t in tau])
    return moon_phase_angle_deg(epoch, tau, r)[inv]


def _nonlinearity(problem, p, cov, w_all, mask):
    """Second-order term of the residuals over the 1-sigma ellipsoid of the orbit state.

    For each principal axis u_k of the state covariance (scaled to 1 sigma),
    ``e2 = (r(p + u) + r(p - u)) / 2 - r(p)`` is the curvature of the
    model; ``sqrt(sum w e2^2)`` is its size in noise units (the Bates-Junkins
    kind of nonlinearity index).  Well above ~0.3 the linear covariance no
    longer describes the error: the least-squares minimum moves with the
    second-order term by as much as the noise does, and
    (x - truth)^T P^-1 (x - truth) exceeds its chi-square law even though the
    cost difference at the truth (the likelihood ratio) keeps it.
    """
    w = w_all[mask]
    r0, _, _ = problem.evaluate(p, mask)
    vals, vecs = np.linalg.eigh(cov[:6, :6] / np.outer(np.sqrt(np.diag(cov[:6, :6])), np.sqrt(np.diag(cov[:6, :6]))))
    d = np.sqrt(np.diag(cov[:6, :6]))
    out = []
    for k in range(6):
        u = np.zeros(p.size)
        u[:6] = d * vecs[:, k] * np.sqrt(max(vals[k], 0.0))
        rp, _, _ = problem.evaluate(p + u, mask)
        rm, _, _ = problem.evaluate(p - u, mask)
        e2 = 0.5 * (rp + rm) - r0
        out.append(float(np.sqrt(np.sum(w * e2**2))))
    return {"per_axis": out, "max": float(max(out)), "linear": bool(max(out) < 0.3)}


def _prior_rows(prior, p):
    if prior is None:
        return None
    Ap, _ = prior
    return Ap, Ap @ p      # residual of the a-priori rows (driven to zero with r)


def _iterate(problem, p, mask, w_all, prior, max_iterations, xtol, history):
    w = w_all[mask]

    def cost(res, pp):
        c = float(np.sum(w * res**2))
        if prior is not None:
            Ap, _ = prior
            c += float(np.sum((Ap @ pp) ** 2))
        return c

    r, J, _ = problem.evaluate(p, mask)
    current = cost(r, p)
    for it in range(1, max_iterations + 1):
        step, cov, rank = _normal_solve(J, r, w, prior=_prior_rows(prior, p))
        # r is observed - computed with J = dr/dp, so the step solves r + J dp = 0 (see _normal_solve).
        sig = np.sqrt(np.maximum(np.diag(cov), 1e-300))
        full = float(np.max(np.abs(step) / sig))
        lam = 1.0
        for _ in range(9):
            trial = p + lam * step
            r_new, J_new, _ = problem.evaluate(trial, mask)
            new = cost(r_new, trial)
            if np.isfinite(new) and new <= current * (1.0 + 1e-12):
                break
            lam *= 0.5
        else:
            if full < 10 * xtol:   # the remaining step is below the noise: the cost is at round-off
                return p, it, True, "converged (cost at round-off)"
            return p, it, False, "step halving failed to lower the cost"
        moved = float(np.max(np.abs(lam * step) / sig))
        p, r, J, current = trial, r_new, J_new, new
        history.append({"iteration": len(history) + 1, "n": int(mask.sum()),
                        "rms_us": float(np.sqrt(np.mean(r**2)) * 1e6), "step_sigma": moved, "lambda": lam})
        if moved < xtol:
            return p, it, True, "converged"
    return p, max_iterations, False, "iteration limit"
