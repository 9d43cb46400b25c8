"""Sequential orbit-and-attitude EKF from labelled star and Moon transits (issue 6; seed 001 Ch. 3-4).

The batch navigator (:mod:`spintrack.filters.navigation.differential_correction`) takes the attitude of each
data set as given and corrects the orbit at the epoch.  This filter does
both at once, transit by transit, in time order, with the state

    x = (r, v, xi1, xi2, s, sdot [, Gamma, sigma, epsilon])

- ``r, v``: the spacecraft's GCRS position and velocity (km, km/s) *at the
  time of the current transit* (TDB seconds ``tau`` after the orbit epoch);
- ``xi1, xi2`` (deg): the spin-axis angles (Chapter 3 I.A, ICRF), carried
  from set to set as a random walk (default: the report's drift, 14 arcmin
  in 28 days, :data:`spintrack.filters.scanner.state.DRIFT_ARCSEC_PER_SQRT_H`);
- ``s, sdot`` (deg, deg/s): the azimuth and spin rate *about the data set's
  reference time* (its first transit, tape seconds) -- a linear change of
  coordinates of the Taylor chain of Chapter 3 eq. (2), so that inside a set
  they are constants; at the first transit of the next set they are
  re-initialised from that set's given attitude (independent azimuth
  origins: the transition's block is zero there), ``sddot, sdddot`` held at
  the given values;
- optionally the slit angles (``estimate_slits``), random walks.

**Measurements** (formats.md section 1):

- *star* (a point source): the slit centre crosses the apparent direction,
  ``n_j(t) . S = 0`` (Chapter 3 eq. 4).  ``S`` is the catalogue direction
  (proper motion to the date and annual parallax:
  :func:`spintrack.filters.navigation.star_directions.astrometric_star_directions`)
  aberrated by the observer's barycentric velocity ``v_E + v`` with skyfield's
  relativistic formula (:func:`skyfield.relativity.add_aberration`).  So a star
  transit depends on the orbit only through ``v``, by ``dS/dv = (I - S S^T)/c``
  (first order in v/c): ``dt/dv = -n (I - S S^T) / (c dg/dt)``, about
  3e-7 s per km/s -- included, but 1e-4 of the 30 us timing noise for a 1 m/s
  velocity error, so the star transits inform the attitude only.  The
  parallax of the spacecraft's 42,000 km from the geocentre (< 0.3 mas for the
  nearest star) and the Sun's light deflection (a few mas; the time error
  < 3 ns) are neglected;
- *Moon* trailing-edge egress: ``n_j(t) . m + sin(phi + zeta) = 0`` with the
  apparent Moon ``m`` (light time, aberration), its apparent radius ``phi``
  and the slit half-width ``zeta`` (Chapter 2 E eq. 1; Chapter 4 eqs. 3, 8),
  predicted and differentiated by
  :func:`spintrack.models.orbit.measurements.moon_transit_and_partials` (Newton along the
  reference trajectory, ``dt/dx0 = -(dh/dx) Phi / (dh/dt)``, eq. 18);
  ``dt/dx(tau) = dt/dx0 Phi(tau)^-1``.

Attitude partials ``dg/d(attitude)``, ``dg/dt`` and the slit normal come from
jax autodiff of :func:`spintrack.models.orbit.measurements.slit_normal` (one vmapped
kernel); the predicted time is ``t_c = t - g / (dg/dt)`` (stars: two Newton
steps from the measured time, < 1e-12 s).

**Linearisation** (as the star tracker linearises its candidate transits, docs/sequential.md): the rows
of a data set are linearised in one batch at the state when the set starts;
the predicted time under the current state is ``t_c + H (x - x_lin)``.  A
set's remaining rows are re-linearised when the attitude has moved from its
linearisation point by more than :data:`spintrack.filters.scanner.state.RELINEARISE`
(second-order terms < 3e-9 s) or the position from the reference trajectory by
more than ``reference_tolerance_km``.

**Propagation**: the orbit is propagated by the full force model with its
transition matrix (:func:`spintrack.models.orbit.integrate.propagate_orbit`, the
report's eqs. 10 and 12) from the posterior at the last transit -- a new
reference trajectory at every gap longer than ``rereference_gap_s`` (between
nights, so the mean is propagated non-linearly across each gap, EKF-exact) or
when the estimate has left the reference by ``reference_tolerance_km``.
Between transits on one reference, ``x(tau_k) = X(tau_k) + Phi(tau_k)
Phi(tau_{k-1})^-1 (x(tau_{k-1}) - X(tau_{k-1}))``: the second-order error over
a night for a 10 km deviation is ~1e-6 km.  The reference uses the same
step and step count as :func:`spintrack.filters.navigation.differential_correction.solve_orbit` and
:func:`spintrack.models.orbit.simulate_nav.simulate_moon_navigation` so that its
compiled propagation is shared.

**Process noise**: white unmodelled acceleration of one-sided density
``q = accel_noise**2`` per axis (``accel_noise_km_s2_sqrt_s`` in
km/s^2 x sqrt(s) = km/s^1.5: the velocity random walk per sqrt(s)); over a
short ``dt``: ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``, over a gap summed
over half-hour pieces, each carried to the gap's end by the transition
matrix.  Default 2e-9 km/s^1.5: a 6e-12 km/s^2 acceleration (10 % of solar
pressure for A/m = 0.01 m^2/kg) persisting for a day (``q = a^2 T``); it grows
to ~1 km over the 8-day arc.  The attitude: random walks (deg^2/s).

**Update**: Joseph form (:func:`spintrack.filters.estimation.kalman.joseph_update`); NIS
``y^2/S`` per transit, summarised by :func:`spintrack.filters.estimation.consistency.nis_summary`.
**Iterations** (``iterations=2``): a second pass with the same priors and data, linearised about
the first pass's smoothed estimate (reference orbits from the smoothed states, attitude rows at the
smoothed attitude) -- an iterated Kalman filter, for no process noise a Gauss-Newton step of the
batch problem with the prior.  One pass linearises at its running estimate: over the weakly observed
first nights (a 2.4 m/s prior error drifts ~1000 km along-track in three days) that departs from the
batch by several sigma; the second pass brings it to ~0.1 sigma (tests/test_orbit_filter.py).
**Smoother**: Rauch-Tung-Striebel over the stored priors and posteriors with
the stored transition matrices (:func:`rts_smooth_transitions`; the same
recursion as :func:`spintrack.filters.scanner.results.rts_smooth`, whose transition is the
attitude Layout's Taylor shift and cannot carry the orbit's Phi or the per-set
re-initialisation).
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field

import numpy as np

from spintrack.filters.estimation.consistency import mean_bounds95, nis_summary
from spintrack.filters.estimation.kalman import joseph_update
from spintrack.filters.navigation.orbit_transits import OrbitTransits
from spintrack.filters.navigation.star_directions import C_KM_S, apparent_star_direction, earth_velocity_km_s
from spintrack.filters.navigation.transit_kernels import ATT9, interp_rows, slit_rows
from spintrack.filters.scanner.state import ARCSEC_DEG, DRIFT_ARCSEC_PER_SQRT_H, RELINEARISE

__all__ = [
    "OrbitTransits",
    "OrbitFilterSettings",
    "OrbitTrackResult",
    "track_orbit",
    "rts_smooth_transitions",
    "ORBIT_NAMES",
]

ORBIT_NAMES = ("x_km", "y_km", "z_km", "vx_km_s", "vy_km_s", "vz_km_s")
SLIT_KEYS = ("gamma_deg", "sigma_deg", "epsilon_deg")
GAP_PIECE_S = 1800.0          # process noise over a gap: pieces carried by Phi


@dataclass(frozen=True)
class OrbitFilterSettings:
    """Filter options (units in the names).

    ``set_prior_sigma``: a-priori sigma of a set's azimuth (at its reference
    time) and spin rate about the given values; ``axis_prior_sigma_deg`` /
    ``slit_prior_sigma_deg``: the first set's axis (and slit) angles."""

    estimate_attitude: bool = True
    estimate_slits: bool = False
    accel_noise_km_s2_sqrt_s: float = 2e-9
    axis_arcsec_per_sqrt_h: float = DRIFT_ARCSEC_PER_SQRT_H
    slit_arcsec_per_sqrt_h: float = 0.0
    set_prior_sigma: tuple = (("s0_deg", 0.05), ("sdot_deg_s", 1e-3))
    axis_prior_sigma_deg: float = 0.02
    slit_prior_sigma_deg: float = 0.01
    rereference_gap_s: float = 3600.0
    reference_tolerance_km: float = 10.0


@dataclass
class OrbitTrackResult:
    """Per update (transit) histories and the final orbit (km, km/s, s).

    ``x_post``/``P_post`` are in ``names`` order (orbit first) at ``tau_s``;
    ``innovation_s``, ``S_s2``, ``nis``, measurement row ``H`` (s per state unit) per update;
    ``transition[k]``: the state transition from update k-1 (the epoch for k = 0) to k; ``final_state`` (6,) and
    ``final_covariance`` (6, 6) at ``final_tau_s``; ``smoothed`` (``x``, ``P``
    per update) with ``smooth=True``; errors true - estimated (GCRS and
    radial/along/cross) with ``truth``."""

    names: list
    tau_s: np.ndarray
    set_key: np.ndarray
    is_moon: np.ndarray
    slit: np.ndarray
    source: np.ndarray
    innovation_s: np.ndarray
    S_s2: np.ndarray
    nis: np.ndarray
    x_prior: np.ndarray
    P_prior: np.ndarray
    x_post: np.ndarray
    P_post: np.ndarray
    transition: np.ndarray
    H: np.ndarray
    final_state: np.ndarray
    final_covariance: np.ndarray
    final_tau_s: float
    consistency: dict
    relinearisations: int = 0
    references: int = 0
    elapsed_s: float = 0.0
    smoothed: dict | None = None
    position_error_km: np.ndarray | None = None
    position_error_rsw_km: np.ndarray | None = None
    smoothed_position_error_km: np.ndarray | None = None
    smoothed_position_error_rsw_km: np.ndarray | None = None
    attitude_by_set: dict = field(default_factory=dict)
    iterations: int = 1
    epoch_base: np.ndarray | None = None

    def position_sigma_km(self, smoothed=False) -> np.ndarray:
        P = self.smoothed["P"] if smoothed else self.P_post
        return np.sqrt(np.stack([P[:, i, i] for i in range(3)], axis=1))


# ------------------------------------------------------------------ layout
class _Layout:
    def __init__(self, settings: OrbitFilterSettings):
        self.att = []
        if settings.estimate_attitude:
            self.att = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]
            if settings.estimate_slits:
                self.att += list(SLIT_KEYS)
        self.names = list(ORBIT_NAMES) + self.att
        self.n = len(self.names)
        self.col9 = np.array([ATT9.index(k) for k in self.att], dtype=int)     # state att -> att9 column
        self.i_chain = [6 + self.att.index(k) for k in ("s0_deg", "sdot_deg_s") if k in self.att]
        self.i_axis = [6 + self.att.index(k) for k in ("xi1_deg", "xi2_deg") if k in self.att]
        self.i_slit = [6 + self.att.index(k) for k in SLIT_KEYS if k in self.att]
        self.tol = np.array([RELINEARISE[k] for k in self.att])


def _set_chain(given, t_ref):
    """Azimuth chain (s, sdot, sddot, sdddot) of a set's given attitude about tape time ``t_ref``."""
    c = [float(given.get(k, 0.0)) for k in ("s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3")]
    t = float(t_ref)
    return np.array([c[0] + c[1] * t + c[2] * t * t / 2 + c[3] * t ** 3 / 6, c[1] + c[2] * t + c[3] * t * t / 2,
                     c[2] + c[3] * t, c[3]])


def _orbit_q_short(q, dt):
    """Q (6, 6) of white acceleration (density q per axis) over a short ``dt``, the dynamics
    neglected: q [[dt^3/3, dt^2/2], [dt^2/2, dt]]."""
    dt = abs(dt)
    Q = np.zeros((6, 6))
    I3 = np.eye(3)
    Q[:3, :3] = q * dt ** 3 / 3 * I3
    Q[:3, 3:] = Q[3:, :3] = q * dt ** 2 / 2 * I3
    Q[3:, 3:] = q * dt * I3
    return Q


# ------------------------------------------------------------------ the filter
class _Reference:
    """A reference trajectory from (tau_base, x_base) with Phi(tau, tau_base)."""

    def __init__(self, fm, tau_base, x_base, step_s, n_steps):
        from spintrack.models.jaxconfig import jnp
        from spintrack.models.orbit.integrate import propagate_orbit

        self.tau_base = float(tau_base)
        self.traj = propagate_orbit(fm, self.tau_base, jnp.asarray(x_base, dtype=jnp.float64), step_s, n_steps, True)
        self.node_t = np.asarray(self.traj.t_s)
        self.node_stm = np.asarray(self.traj.stm)

    def at(self, tau):
        X, Phi = interp_rows(self.traj, tau)
        return X, Phi

    def gap_noise(self, q, tau_a, Phi_a, tau_b, Phi_b):
        """Q over [tau_a, tau_b]: white-acceleration pieces carried to tau_b by Phi."""
        dt = tau_b - tau_a
        if q == 0.0:
            return np.zeros((6, 6))
        if dt <= GAP_PIECE_S:
            return _orbit_q_short(q, dt)
        n = int(math.ceil(dt / GAP_PIECE_S))
        edges = np.linspace(tau_a, tau_b, n + 1)
        mids = 0.5 * (edges[1:] + edges[:-1])
        _, Phi_m = self.at(mids)
        Q = np.zeros((6, 6))
        for k in range(n):
            A = Phi_b @ np.linalg.inv(Phi_m[k])        # Phi(tau_b, mid_k)
            Q += A @ _orbit_q_short(q, edges[k + 1] - edges[k]) @ A.T
        return 0.5 * (Q + Q.T)


def track_orbit(observations: OrbitTransits, x0, P0, epoch, *, force_model=None, tables=None,
                settings: OrbitFilterSettings | None = None, truth=None, smooth=False, step_s=None,
                tau_end_s=None, area_to_mass_m2_kg=0.01, attitude_covariance=None,
                iterations: int = 1) -> OrbitTrackResult:
    """Filter ``observations`` in time order from the orbit prior ``x0`` (6,), ``P0`` (6, 6) at ``epoch``
    (a skyfield Time, tau = 0).

    ``force_model``/``tables``: as :func:`spintrack.filters.navigation.differential_correction.solve_orbit` (built here if None);
    ``truth``: a :class:`spintrack.models.orbit.integrate.Trajectory` for position errors; ``smooth``: also
    run the RTS smoother; ``attitude_covariance``: a-priori covariance of the first set's attitude
    state (default from the settings); ``iterations`` > 1: run the filter again with the same
    priors and data, linearised about the previous pass's smoothed estimate (reference orbits
    propagated from the smoothed states, attitude rows at the smoothed attitude): an iterated
    (re-linearised) Kalman filter, which for no process noise is a Gauss-Newton step of the batch
    problem with the prior per pass."""
    from spintrack.models.orbit import measurements as M
    from spintrack.models.orbit.forces import build_force_model
    from spintrack.models.orbit.integrate import GEO_STEP_S

    started = _time.perf_counter()
    obs = observations
    st = settings or OrbitFilterSettings()
    lay = _Layout(st)
    if len(obs) == 0:
        raise ValueError("track_orbit: no observations")
    if np.min(obs.tau_s) < 0:
        raise ValueError("track_orbit: observations before the orbit epoch")
    step_s = GEO_STEP_S if step_s is None else float(step_s)
    end = float(np.max(obs.tau_s)) if tau_end_s is None else float(tau_end_s)
    n_steps = M.arc_steps(end, step_s)
    if force_model is None:
        force_model = build_force_model(epoch, -2 * step_s, (n_steps + 2) * step_s,
                                        area_to_mass_m2_kg=area_to_mass_m2_kg)
    if tables is None:
        tables = M.moon_tables(epoch, -86400.0, n_steps * step_s + 86400.0)
    lin = None
    passes = max(int(iterations), 1)
    for it in range(passes):
        res = _track_pass(obs, x0, P0, epoch, force_model, tables, st, lay, step_s, n_steps,
                          attitude_covariance, lin)
        if it + 1 < passes:
            sm = rts_smooth_transitions(res.transition, res.x_prior, res.P_prior, res.x_post, res.P_post)
            F0 = res.transition[0][:6, :6]
            x_epoch = res.epoch_base + np.linalg.solve(F0, sm["x"][0][:6] - res.x_prior[0][:6])
            lin = {"x": sm["x"], "x_epoch": x_epoch}
    res.iterations = passes
    nis = res.nis
    res.consistency = nis_summary(nis, 1)
    res.consistency["stars"] = _nis_part(nis[~obs.is_moon])
    res.consistency["moon"] = _nis_part(nis[obs.is_moon])
    if smooth:
        res.smoothed = rts_smooth_transitions(res.transition, res.x_prior, res.P_prior, res.x_post, res.P_post)
    if truth is not None:
        res.position_error_km, res.position_error_rsw_km = _errors(truth, obs.tau_s, res.x_post)
        if res.smoothed is not None:
            res.smoothed_position_error_km, res.smoothed_position_error_rsw_km = _errors(
                truth, obs.tau_s, res.smoothed["x"])
    res.elapsed_s = _time.perf_counter() - started
    return res


def _track_pass(obs, x0, P0, epoch, force_model, tables, st, lay, step_s, n_steps, attitude_covariance, lin):
    """One filter pass; ``lin``: None (linearise at the running estimate) or the previous pass's
    smoothed states (``x`` per update, ``x_epoch``) to linearise about."""
    x, P = _initial_state(obs, x0, P0, st, lay, attitude_covariance)
    return _Pass(obs, epoch, force_model, tables, st, lay, step_s, n_steps, lin).run(x, P)


def _initial_state(obs, x0, P0, st, lay, attitude_covariance):
    """State and covariance at the epoch: the orbit prior, the first data set's given attitude with the
    settings' axis and slit sigmas (or ``attitude_covariance`` over the attitude state)."""
    first_given = obs.set_attitude[int(obs.set_key[0])]
    n = lay.n
    x = np.zeros(n)
    x[:6] = np.asarray(x0, dtype=float)
    P = np.zeros((n, n))
    P[:6, :6] = np.asarray(P0, dtype=float)
    for i, k in enumerate(lay.att):
        x[6 + i] = float(first_given[k])
    for i in lay.i_axis:
        P[i, i] = st.axis_prior_sigma_deg ** 2
    for i in lay.i_slit:
        P[i, i] = st.slit_prior_sigma_deg ** 2
    if attitude_covariance is not None and lay.att:
        P[6:, 6:] = np.asarray(attitude_covariance, dtype=float)
    return x, P


class _Pass:
    """The state of one pass over the transits in time order: the estimate ``x, P``, the current
    reference trajectory, the last update's time and point on it (``tau_prev``, ``X_prev``,
    ``Phi_prev``) and the per-update histories. Data sets are filtered one after the other
    (:meth:`_filter_set`); inside a set the rows are linearised in one batch and re-linearised
    when the estimate leaves the linearisation point (module docstring)."""

    def __init__(self, obs, epoch, force_model, tables, st, lay, step_s, n_steps, lin):
        self.obs, self.epoch, self.force_model, self.tables = obs, epoch, force_model, tables
        self.st, self.lay, self.step_s, self.n_steps, self.lin = st, lay, step_s, n_steps, lin
        self.q_orb = st.accel_noise_km_s2_sqrt_s ** 2
        self.qa = (st.axis_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
        self.qs = (st.slit_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
        self.set_sig = dict(st.set_prior_sigma)
        N, n = len(obs), lay.n
        self.hist = {k: np.zeros((N, n)) for k in ("x_prior", "x_post", "H")}
        self.hist.update({k: np.zeros((N, n, n)) for k in ("P_prior", "P_post", "F")})
        self.hist.update({k: np.zeros(N) for k in ("innovation", "S", "nis")})
        self.x = self.P = None
        self.tau_prev = 0.0
        self.ref = None
        self.X_prev, self.Phi_prev = None, None
        self.n_relin = self.n_refs = 0
        self.epoch_base = None
        self.attitude_by_set = {}

    def run(self, x, P) -> OrbitTrackResult:
        """Filter every data set (contiguous in time) from ``x, P`` at the epoch."""
        self.x, self.P = x, P
        obs = self.obs
        bounds = np.concatenate([[0], np.flatnonzero(np.diff(obs.set_key) != 0) + 1, [len(obs)]])
        for b in range(bounds.size - 1):
            self._filter_set(int(bounds[b]), int(bounds[b + 1]))
        h = self.hist
        return OrbitTrackResult(
            names=self.lay.names, tau_s=obs.tau_s.copy(), set_key=obs.set_key.copy(), is_moon=obs.is_moon.copy(),
            slit=obs.slit.copy(), source=obs.source.copy(), innovation_s=h["innovation"], S_s2=h["S"], nis=h["nis"],
            x_prior=h["x_prior"], P_prior=h["P_prior"], x_post=h["x_post"], P_post=h["P_post"],
            transition=h["F"], H=h["H"], final_state=self.x[:6].copy(), final_covariance=self.P[:6, :6].copy(),
            final_tau_s=float(obs.tau_s[-1]), consistency={}, relinearisations=self.n_relin, references=self.n_refs,
            attitude_by_set=self.attitude_by_set, epoch_base=self.epoch_base)

    def _filter_set(self, i0, i1):
        """Rows ``i0..i1-1`` (one data set): its azimuth chain re-initialised at its first row from the
        set's given attitude, linearised in batches until every row is used."""
        obs, lay = self.obs, self.lay
        key = int(obs.set_key[i0])
        given = obs.set_attitude[key]
        t_ref = float(obs.t[i0])
        chain = _set_chain(given, t_ref)
        att9_fixed = np.array([float(given.get(k, 0.0)) for k in ATT9])
        att9_fixed[2:6] = chain
        j = i0
        while j < i1:
            self._ensure_reference(j)
            j = self._filter_rows(j, i1, att9_fixed, chain, t_ref, new_set=j == i0)
        if lay.att:
            self.attitude_by_set[key] = dict(zip(lay.att, self.x[6:].tolist()), t_ref_s=t_ref)

    def _ensure_reference(self, j):
        """A new reference trajectory from the last update (or the epoch) before row ``j`` when there is
        none, after a gap longer than ``rereference_gap_s``, or when the estimate has left it."""
        st, lin = self.st, self.lin
        gap = float(self.obs.tau_s[j]) - self.tau_prev
        need_ref = self.ref is None or gap > st.rereference_gap_s
        if not need_ref and self.X_prev is not None and lin is None:
            need_ref = np.linalg.norm(self.x[:3] - self.X_prev[:3]) > st.reference_tolerance_km
        if not need_ref:
            return
        if lin is None:
            base = self.x[:6].copy()
        else:
            base = np.array(lin["x_epoch"] if j == 0 else lin["x"][j - 1][:6], dtype=float)
        if j == 0:
            self.epoch_base = base.copy()
        self.ref = _Reference(self.force_model, self.tau_prev, base, self.step_s, self.n_steps)
        self.X_prev, self.Phi_prev = base.copy(), np.eye(6)
        self.n_refs += 1

    def _attitude_point(self, j, att9_fixed, chain, new_set):
        """The attitude (att9) to linearise rows ``j..`` at: the state's (the previous pass's smoothed
        state with ``lin``), the azimuth chain re-initialised at a set's first row."""
        lay, lin = self.lay, self.lin
        a_lin = att9_fixed.copy()
        if lay.att:
            a_state = self.x[6:].copy() if lin is None else np.array(lin["x"][j][6:], dtype=float)
            if new_set and lin is None:
                for ii, value in zip(lay.i_chain, chain[:2]):
                    a_state[ii - 6] = value
            a_lin[lay.col9] = a_state
        return a_lin

    def _filter_rows(self, j, i1, att9_fixed, chain, t_ref, new_set):
        """Linearise rows ``j..i1-1`` once and update with them in turn; returns the first row not used
        (``i1``, or earlier when the estimate left the linearisation point)."""
        obs, lay = self.obs, self.lay
        rows = np.arange(j, i1)
        X_rows, Phi_rows = self.ref.at(obs.tau_s[rows])
        a_lin = self._attitude_point(j, att9_fixed, chain, new_set)
        tc, Hx, Ha = _linearise(obs, rows, a_lin, lay.col9, t_ref, X_rows, Phi_rows, self.ref, self.tables,
                                self.epoch)
        att_lin_state = a_lin[lay.col9] if lay.att else np.zeros(0)
        for r_i, k in enumerate(rows):
            self._predict(k, X_rows[r_i], Phi_rows[r_i], chain if new_set else None)
            new_set = False
            H = np.zeros(lay.n)
            H[:6] = Hx[r_i]
            pred = tc[r_i] + Hx[r_i] @ (self.x[:6] - X_rows[r_i])
            if lay.att:
                H[6:] = Ha[r_i]
                pred += Ha[r_i] @ (self.x[6:] - att_lin_state)
            self._update(k, H, float(obs.t[k] - t_ref - pred))
            self.tau_prev, self.X_prev, self.Phi_prev = float(obs.tau_s[k]), X_rows[r_i], Phi_rows[r_i]
            # relinearise the rest of the set when the state has left the linearisation point
            if k + 1 < i1 and self.lin is None and self._left_linearisation(att_lin_state):
                self.n_relin += 1
                return k + 1
        return i1

    def _predict(self, k, X_k, Phi_k, chain):
        """Prior at row ``k``: the orbit carried along the reference (``X_k``, ``Phi_k`` there) with the
        white-acceleration noise, the attitude random walks; with ``chain`` (a set's first row) the
        azimuth and rate re-initialised to it with the set prior (a zero block of the transition)."""
        lay, n = self.lay, self.lay.n
        tau = float(self.obs.tau_s[k])
        F = np.eye(n)
        Q = np.zeros((n, n))
        Fo = Phi_k @ np.linalg.inv(self.Phi_prev)
        F[:6, :6] = Fo
        Q[:6, :6] = self.ref.gap_noise(self.q_orb, self.tau_prev, self.Phi_prev, tau, Phi_k) if self.q_orb > 0 else 0.0
        dt = tau - self.tau_prev
        x_new = self.x.copy()
        x_new[:6] = X_k + Fo @ (self.x[:6] - self.X_prev)
        for i in lay.i_axis:
            Q[i, i] = self.qa * dt
        for i in lay.i_slit:
            Q[i, i] = self.qs * dt
        if chain is not None and lay.i_chain:
            ic = lay.i_chain
            F[np.ix_(ic, range(n))] = 0.0
            x_new[ic[0]] = chain[0]
            x_new[ic[1]] = chain[1]
            Q[ic[0], ic[0]] = self.set_sig["s0_deg"] ** 2
            Q[ic[1], ic[1]] = self.set_sig["sdot_deg_s"] ** 2
        Pp = F @ self.P @ F.T + Q
        self.x, self.P = x_new, 0.5 * (Pp + Pp.T)
        h = self.hist
        h["x_prior"][k], h["P_prior"][k], h["F"][k] = self.x, self.P, F

    def _update(self, k, H, y):
        """Joseph update with row ``k``'s innovation ``y`` (s) and measurement row ``H``."""
        R = float(self.obs.sigma_s[k]) ** 2
        S = float(H @ self.P @ H) + R
        self.x, self.P = joseph_update(self.x, self.P, H, y, S, R)
        h = self.hist
        h["innovation"][k], h["S"][k], h["nis"][k] = y, S, y * y / S
        h["H"][k] = H
        h["x_post"][k], h["P_post"][k] = self.x, self.P

    def _left_linearisation(self, att_lin_state) -> bool:
        """The attitude has moved from its linearisation point by more than RELINEARISE, or the
        position from the reference by more than ``reference_tolerance_km``."""
        lay = self.lay
        far_att = lay.att and np.any(np.abs(self.x[6:] - att_lin_state) > lay.tol)
        far_orb = np.linalg.norm(self.x[:3] - self.X_prev[:3]) > self.st.reference_tolerance_km
        return bool(far_att or far_orb)


def _nis_part(v):
    return {"nis_mean": float(np.mean(v)) if v.size else None, "nis_count": int(v.size),
            "nis_bounds95": mean_bounds95(int(v.size), 1)}


def _errors(truth, tau, xs):
    from spintrack.filters.navigation.differential_correction import rsw_basis

    Xt, _ = interp_rows(truth, tau) if truth.stm is not None else (_states(truth, tau), None)
    d = Xt[:, :3] - np.asarray(xs)[:, :3]
    rsw = np.stack([rsw_basis(Xt[i]) @ d[i] for i in range(d.shape[0])])
    return d, rsw


def _states(traj, tau):
    from spintrack.models.orbit.integrate import interpolate_state

    return np.stack([np.asarray(interpolate_state(traj, float(t))) for t in tau])


def _linearise(obs, rows, a_lin, col9, t_ref, X_rows, Phi_rows, ref, tables, epoch):
    """Predicted transit times (relative to t_ref) and partials wrt x(tau) (N, 6) and the
    attitude state (N, n_att), linearised at attitude ``a_lin`` (att9) and the reference orbit."""
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.orbit import measurements as M

    n = rows.size
    t_rel = obs.t[rows] - t_ref
    tc = np.zeros(n)
    Hx = np.zeros((n, 6))
    Ga = np.zeros((n, 9))
    moon = obs.is_moon[rows]
    att = np.tile(a_lin, (n, 1))
    if (~moon).any():
        s = np.flatnonzero(~moon)
        v_obs = earth_velocity_km_s(epoch, obs.tau_s[rows[s]]) + X_rows[s, 3:]
        S = apparent_star_direction(obs.direction[rows[s]], v_obs)
        dt = np.zeros(s.size)
        for _ in range(2):                       # Newton from the measured time
            g, gt, ga, nrm = slit_rows(att[s], t_rel[s] + dt, S, obs.slit[rows[s]] - 1)
            dt = dt - g / gt
        tc[s] = t_rel[s] + dt
        Ga[s] = -ga / gt[:, None]
        proj = nrm - (nrm * S).sum(axis=1)[:, None] * S          # n (I - S S^T)
        Hx[s, 3:] = -proj / (C_KM_S * gt[:, None])
    if moon.any():
        m = np.flatnonzero(moon)
        t_c, dtc_dx0, hdot = M.moon_transit_and_partials(ref.traj, tables, att[m], t_rel[m], obs.tau_s[rows[m]],
                                                         obs.slit[rows[m]] - 1, obs.zeta_rad[rows[m]])
        t_c, dtc_dx0, hdot = np.asarray(t_c), np.asarray(dtc_dx0), np.asarray(hdot)
        tc[m] = t_c
        Hx[m] = np.stack([np.linalg.solve(Phi_rows[i].T, dtc_dx0[r]) for r, i in enumerate(m)])
        tau_c = obs.tau_s[rows[m]] + (t_c - t_rel[m])
        dirs = np.zeros((m.size, 3))
        for r, i in enumerate(m):
            xr = X_rows[i]
            u, _ = M.moon_apparent_jit(tables, float(tau_c[r]), jnp.asarray(xr[:3]), jnp.asarray(xr[3:]))
            dirs[r] = np.asarray(u)
        _, _, ga, _ = slit_rows(att[m], t_c, dirs, obs.slit[rows[m]] - 1)
        Ga[m] = -ga / hdot[:, None]
    return tc, Hx, Ga[:, col9]


def rts_smooth_transitions(F, x_prior, P_prior, x_post, P_post) -> dict:
    """Rauch-Tung-Striebel smoother with given transitions ``F[k]`` (k-1 -> k, the orbit STM and a
    zero block where a set's azimuth is re-initialised): :func:`spintrack.filters.estimation.kalman.rts_recursion`."""
    from spintrack.filters.estimation.kalman import rts_recursion

    out = rts_recursion(lambda k: F[k + 1], x_prior, P_prior, x_post, P_post)
    return {"x": np.array(out["x"]), "P": np.array(out["P"])}

