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
  (proper motion to the date and annual parallax: :func:`astrometric_star_directions`)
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

**Linearisation** (as :mod:`spintrack.filters.scanner.gentime`'s tables): the rows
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
from spintrack.filters.scanner.state import ARCSEC_DEG, DRIFT_ARCSEC_PER_SQRT_H, RELINEARISE
from spintrack.filters.estimation.kalman import joseph_update

__all__ = [
    "OrbitTransits",
    "OrbitFilterSettings",
    "OrbitTrackResult",
    "track_orbit",
    "rts_smooth_transitions",
    "apparent_star_direction",
    "astrometric_star_directions",
    "simulate_star_transits",
    "transits_from_simulation",
    "ORBIT_NAMES",
]

ORBIT_NAMES = ("x_km", "y_km", "z_km", "vx_km_s", "vy_km_s", "vz_km_s")
ATT9 = ("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3",
        "gamma_deg", "sigma_deg", "epsilon_deg")     # spintrack.models.orbit.measurements.ATTITUDE_KEYS
SLIT_KEYS = ("gamma_deg", "sigma_deg", "epsilon_deg")
C_KM_S = 299792.458
AU_KM = 149597870.700
STAR_DISTANCE_AU = 1e9        # any large distance: aberration of a direction
CHUNK = 128
GAP_PIECE_S = 1800.0          # process noise over a gap: pieces carried by Phi


# ------------------------------------------------------------------ observations
@dataclass
class OrbitTransits:
    """Labelled transits, one row per transit, sorted by ``tau_s`` on construction.

    ``t``: measured time (s after the day's tape epoch); ``tau_s``: TDB s after
    the orbit epoch at ``t``; ``slit`` 1..3; ``set_key`` data set; ``is_moon``:
    Moon trailing-edge egress (else a star); ``direction`` (N, 3) catalogue
    ICRS unit vector at the date (stars; ignored for the Moon); ``zeta_rad``
    slit half-width; ``sigma_s`` timing sigma (s); ``set_attitude``: set_key ->
    the set's given attitude (:data:`ATT9` keys, tape-epoch referred) used
    to initialise it; ``source``: names; ``day``: labels.
    """

    t: np.ndarray
    tau_s: np.ndarray
    slit: np.ndarray
    set_key: np.ndarray
    is_moon: np.ndarray
    direction: np.ndarray
    zeta_rad: np.ndarray
    sigma_s: np.ndarray
    set_attitude: dict
    source: np.ndarray | None = None
    day: np.ndarray | None = None

    def __post_init__(self):
        self.tau_s = np.asarray(self.tau_s, dtype=np.float64).reshape(-1)
        n = self.tau_s.size
        order = np.argsort(self.tau_s, kind="stable")
        self.tau_s = self.tau_s[order]
        self.t = np.asarray(self.t, dtype=np.float64).reshape(n)[order]
        self.slit = np.asarray(self.slit, dtype=np.int64).reshape(n)[order]
        self.set_key = np.asarray(self.set_key, dtype=np.int64).reshape(n)[order]
        self.is_moon = np.asarray(self.is_moon, dtype=bool).reshape(n)[order]
        self.direction = np.asarray(self.direction, dtype=np.float64).reshape(n, 3)[order]
        self.zeta_rad = np.broadcast_to(np.asarray(self.zeta_rad, dtype=np.float64), (n,))[order].copy()
        self.sigma_s = np.broadcast_to(np.asarray(self.sigma_s, dtype=np.float64), (n,))[order].copy()
        self.source = (np.where(self.is_moon, "Moon", "star") if self.source is None
                       else np.asarray(self.source).astype(str).reshape(n)[order])
        self.day = np.full(n, "") if self.day is None else np.asarray(self.day).astype(str).reshape(n)[order]
        if n and not np.isin(self.slit, (1, 2, 3)).all():
            raise ValueError("OrbitTransits.slit must be 1, 2 or 3")
        missing = set(np.unique(self.set_key).tolist()) - set(int(k) for k in self.set_attitude)
        if missing:
            raise ValueError(f"OrbitTransits: no given attitude for set(s) {sorted(missing)[:5]}")
        # sets must be contiguous in time (the azimuth chain is per set)
        change = np.flatnonzero(np.diff(self.set_key) != 0)
        if np.unique(self.set_key).size != change.size + (1 if n else 0):
            raise ValueError("OrbitTransits: the transits of a data set must be contiguous in time")

    def __len__(self):
        return self.tau_s.size

    def select(self, mask) -> "OrbitTransits":
        m = np.asarray(mask)
        return OrbitTransits(self.t[m], self.tau_s[m], self.slit[m], self.set_key[m], self.is_moon[m],
                             self.direction[m], self.zeta_rad[m], self.sigma_s[m], self.set_attitude,
                             self.source[m], self.day[m])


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


# ------------------------------------------------------------------ jax kernels (compiled once)
_KERNELS = {}


def _kernels():
    if _KERNELS:
        return _KERNELS
    from spintrack.models.jaxconfig import jax
    from spintrack.models.orbit.integrate import interpolate_state, interpolate_stm
    from spintrack.models.orbit.measurements import slit_normal

    def g_row(att, t, S, slit):
        def g(a, tt):
            return slit_normal(a, tt, slit) @ S
        val, (ga, gt) = jax.value_and_grad(g, argnums=(0, 1))(att, t)
        return val, gt, ga, slit_normal(att, t, slit)

    def interp_row(traj, t):
        return interpolate_state(traj, t), interpolate_stm(traj, t)

    _KERNELS["g"] = jax.jit(jax.vmap(g_row))
    _KERNELS["interp"] = jax.jit(jax.vmap(interp_row, in_axes=(None, 0)))
    return _KERNELS


def _chunked(fn, arrays, extra=()):
    from spintrack.models.sensors.base import pad_rows

    n = arrays[0].shape[0]
    outs = []
    for start in range(0, max(n, 1), CHUNK):
        part = [pad_rows(a[start:start + CHUNK], CHUNK) for a in arrays]
        outs.append([np.asarray(o) for o in fn(*extra, *part)])
    return tuple(np.concatenate([o[k] for o in outs])[:n] for k in range(len(outs[0])))


def _slit_rows(att, t_rel, S, slit_index):
    """(g, dg/dt, dg/datt (N, 9), n (N, 3)) of n_j(t) . S per row (jax autodiff)."""
    return _chunked(_kernels()["g"], (np.asarray(att, float), np.asarray(t_rel, float), np.asarray(S, float),
                                      np.asarray(slit_index, np.int64)))


def _interp_rows(traj, tau):
    return _chunked(_kernels()["interp"], (np.asarray(tau, float),), extra=(traj,))


# ------------------------------------------------------------------ star directions
def _earth_velocity_km_s(epoch, tau_s):
    """Barycentric velocity of the Earth (DE421, km/s) at TDB ``tau_s`` after ``epoch``: (N, 3)."""
    from spintrack.models.ephemeris import ephemeris
    from spintrack.models.timescales import timescale

    tau_s = np.atleast_1d(np.asarray(tau_s, dtype=float))
    times = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + tau_s / 86400.0)
    return np.asarray(ephemeris()["earth"].at(times).velocity.km_per_s, dtype=np.float64).T.reshape(-1, 3)


def astrometric_star_directions(catalog, epoch, tau_s):
    """(N, 3) geocentric astrometric ICRS unit vectors of ``catalog``'s stars at TDB ``tau_s`` after
    ``epoch``: proper motion to the date (:meth:`spintrack.models.catalog.StarCatalog.directions_icrs`) and the
    annual parallax of the Earth's barycentric position (DE421; up to 0.75 arcsec for the nearest
    bright stars).  The spacecraft's 42,000 km from the geocentre adds < 0.3 mas: neglected."""
    from spintrack.models.ephemeris import ephemeris
    from spintrack.models.timescales import timescale

    tau = float(tau_s)
    u = catalog.directions_icrs(float(epoch.tt) + tau / 86400.0)
    t = timescale().tdb_jd(epoch.whole, epoch.tdb_fraction + tau / 86400.0)
    earth_au = np.asarray(ephemeris()["earth"].at(t).position.au, dtype=np.float64).reshape(3)
    plx = np.asarray(catalog.parallax_mas, dtype=float) * (np.pi / 180.0 / 3.6e6)
    dist_au = np.where(plx > 0, 1.0 / np.where(plx > 0, plx, 1.0), np.inf)
    p = np.where(np.isfinite(dist_au)[:, None], u * np.where(np.isfinite(dist_au), dist_au, 0.0)[:, None]
                 - earth_au, u)
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def apparent_star_direction(u_icrs, observer_velocity_km_s):
    """Aberrated unit vectors (N, 3) of catalogue directions ``u_icrs`` (N, 3) for an observer moving
    at ``observer_velocity_km_s`` (N, 3; barycentric, the Earth's plus the spacecraft's): skyfield's
    relativistic formula (:func:`skyfield.relativity.add_aberration`) on a distant point."""
    from skyfield.relativity import add_aberration

    u = np.atleast_2d(np.asarray(u_icrs, dtype=float))
    v = np.atleast_2d(np.asarray(observer_velocity_km_s, dtype=float)) * 86400.0 / AU_KM   # AU/day
    p = (u * STAR_DISTANCE_AU).T.copy()
    add_aberration(p, v.T.copy(), STAR_DISTANCE_AU * AU_KM / C_KM_S / 86400.0)
    return (p / np.linalg.norm(p, axis=0)).T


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
        X, Phi = _interp_rows(self.traj, tau)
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
    q_orb = st.accel_noise_km_s2_sqrt_s ** 2
    qa = (st.axis_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
    qs = (st.slit_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
    set_sig = dict(st.set_prior_sigma)

    N, n = len(obs), lay.n
    hist = {k: np.zeros((N, n)) for k in ("x_prior", "x_post")}
    hist.update({k: np.zeros((N, n, n)) for k in ("P_prior", "P_post", "F")})
    innov, S_hist, nis = np.zeros(N), np.zeros(N), np.zeros(N)
    H_hist = np.zeros((N, n))

    # state at the epoch
    first_given = obs.set_attitude[int(obs.set_key[0])]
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
    tau_prev = 0.0
    ref = None
    X_prev, Phi_prev = None, None
    n_relin = n_refs = 0
    attitude_by_set = {}

    # contiguous data sets
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(obs.set_key) != 0) + 1, [N]])
    for b in range(bounds.size - 1):
        i0, i1 = int(bounds[b]), int(bounds[b + 1])
        key = int(obs.set_key[i0])
        given = obs.set_attitude[key]
        t_ref = float(obs.t[i0])
        chain = _set_chain(given, t_ref)
        att9_fixed = np.array([float(given.get(k, 0.0)) for k in ATT9])
        att9_fixed[2:6] = chain
        new_set = True
        j = i0
        while j < i1:
            # ---- (re)linearise rows j..i1-1 of this set
            gap = float(obs.tau_s[j]) - tau_prev
            need_ref = ref is None or gap > st.rereference_gap_s
            if not need_ref and X_prev is not None and lin is None:
                need_ref = np.linalg.norm(x[:3] - X_prev[:3]) > st.reference_tolerance_km
            if need_ref:
                if lin is None:
                    base = x[:6].copy()
                else:
                    base = np.array(lin["x_epoch"] if j == 0 else lin["x"][j - 1][:6], dtype=float)
                if j == 0:
                    epoch_base = base.copy()
                ref = _Reference(force_model, tau_prev, base, step_s, n_steps)
                X_prev, Phi_prev = base.copy(), np.eye(6)
                n_refs += 1
            rows = np.arange(j, i1)
            X_rows, Phi_rows = ref.at(obs.tau_s[rows])
            # attitude linearisation point: the state (at a set's first row, its chain re-initialised)
            a_lin = att9_fixed.copy()
            if lay.att:
                a_state = x[6:].copy() if lin is None else np.array(lin["x"][j][6:], dtype=float)
                if new_set and lin is None:
                    for ii, value in zip(lay.i_chain, chain[:2]):
                        a_state[ii - 6] = value
                a_lin[lay.col9] = a_state
            tc, Hx, Ha = _linearise(obs, rows, a_lin, lay.col9, t_ref, X_rows, Phi_rows, ref, tables, epoch)
            att_lin_state = a_lin[lay.col9] if lay.att else np.zeros(0)
            # ---- sequential updates
            moved = False
            for r_i, k in enumerate(rows):
                tau = float(obs.tau_s[k])
                # transition from the previous update (or the epoch) to tau
                F = np.eye(n)
                Q = np.zeros((n, n))
                Phi_k = Phi_rows[r_i]
                Fo = Phi_k @ np.linalg.inv(Phi_prev)
                F[:6, :6] = Fo
                Q[:6, :6] = ref.gap_noise(q_orb, tau_prev, Phi_prev, tau, Phi_k) if q_orb > 0 else 0.0
                dt = tau - tau_prev
                x_new = x.copy()
                x_new[:6] = X_rows[r_i] + Fo @ (x[:6] - X_prev)
                for i in lay.i_axis:
                    Q[i, i] = qa * dt
                for i in lay.i_slit:
                    Q[i, i] = qs * dt
                if new_set and lay.i_chain:
                    ic = lay.i_chain
                    F[np.ix_(ic, range(n))] = 0.0
                    x_new[ic[0]] = chain[0]
                    x_new[ic[1]] = chain[1]
                    Q[ic[0], ic[0]] = set_sig["s0_deg"] ** 2
                    Q[ic[1], ic[1]] = set_sig["sdot_deg_s"] ** 2
                new_set = False
                Pp = F @ P @ F.T + Q
                Pp = 0.5 * (Pp + Pp.T)
                x = x_new
                hist["x_prior"][k], hist["P_prior"][k], hist["F"][k] = x, Pp, F
                # measurement
                H = np.zeros(n)
                H[:6] = Hx[r_i]
                pred = tc[r_i] + Hx[r_i] @ (x[:6] - X_rows[r_i])
                if lay.att:
                    H[6:] = Ha[r_i]
                    pred += Ha[r_i] @ (x[6:] - att_lin_state)
                y = float(obs.t[k] - t_ref - pred)
                R = float(obs.sigma_s[k]) ** 2
                S = float(H @ Pp @ H) + R
                x, P = joseph_update(x, Pp, H, y, S, R)
                innov[k], S_hist[k], nis[k] = y, S, y * y / S
                H_hist[k] = H
                hist["x_post"][k], hist["P_post"][k] = x, P
                tau_prev, X_prev, Phi_prev = tau, X_rows[r_i], Phi_k
                j = k + 1
                # relinearise the rest of the set when the state has left the linearisation point
                if j < i1 and lin is None:
                    far_att = lay.att and np.any(np.abs(x[6:] - att_lin_state) > lay.tol)
                    far_orb = np.linalg.norm(x[:3] - X_prev[:3]) > st.reference_tolerance_km
                    if far_att or far_orb:
                        moved = True
                        n_relin += 1
                        break
            if not moved:
                j = i1
        if lay.att:
            attitude_by_set[key] = dict(zip(lay.att, x[6:].tolist()), t_ref_s=t_ref)

    res = OrbitTrackResult(
        names=lay.names, tau_s=obs.tau_s.copy(), set_key=obs.set_key.copy(), is_moon=obs.is_moon.copy(),
        slit=obs.slit.copy(), source=obs.source.copy(), innovation_s=innov, S_s2=S_hist, nis=nis,
        x_prior=hist["x_prior"], P_prior=hist["P_prior"], x_post=hist["x_post"], P_post=hist["P_post"],
        transition=hist["F"], H=H_hist, final_state=x[:6].copy(), final_covariance=P[:6, :6].copy(),
        final_tau_s=float(obs.tau_s[-1]), consistency={}, relinearisations=n_relin, references=n_refs,
        attitude_by_set=attitude_by_set)
    res.epoch_base = epoch_base
    return res


def _nis_part(v):
    return {"nis_mean": float(np.mean(v)) if v.size else None, "nis_count": int(v.size),
            "nis_bounds95": mean_bounds95(int(v.size), 1)}


def _errors(truth, tau, xs):
    from spintrack.filters.navigation.differential_correction import rsw_basis

    Xt, _ = _interp_rows(truth, tau) if truth.stm is not None else (_states(truth, tau), None)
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
        v_obs = _earth_velocity_km_s(epoch, obs.tau_s[rows[s]]) + X_rows[s, 3:]
        S = apparent_star_direction(obs.direction[rows[s]], v_obs)
        dt = np.zeros(s.size)
        for _ in range(2):                       # Newton from the measured time
            g, gt, ga, nrm = _slit_rows(att[s], t_rel[s] + dt, S, obs.slit[rows[s]] - 1)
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
        _, _, ga, _ = _slit_rows(att[m], t_c, dirs, obs.slit[rows[m]] - 1)
        Ga[m] = -ga / hdot[:, None]
    return tc, Hx, Ga[:, col9]


def rts_smooth_transitions(F, x_prior, P_prior, x_post, P_post) -> dict:
    """Rauch-Tung-Striebel smoother with given transitions ``F[k]`` (k-1 -> k, the orbit STM and a
    zero block where a set's azimuth is re-initialised): :func:`spintrack.filters.estimation.kalman.rts_recursion`."""
    from spintrack.filters.estimation.kalman import rts_recursion

    out = rts_recursion(lambda k: F[k + 1], x_prior, P_prior, x_post, P_post)
    return {"x": np.array(out["x"]), "P": np.array(out["P"])}


# ------------------------------------------------------------------ simulated star transits
def simulate_star_transits(sim, seed: int, sigma_us: float = 30.0, magnitude_limit: float = 3.5,
                           detection=None, moon_blank_halfwidth_deg: float = 25.0, sensor=None) -> dict:
    """Star transits for the data sets of a :class:`spintrack.models.orbit.simulate_nav.NavSimulation`.

    Each set spans its Moon transits (+- a quarter spin period) with the set's true attitude;
    stars of the Hipparcos catalogue (``magnitude_limit`` in V) near the scanner's field, the
    catalogue direction at the date aberrated by ``v_E + v`` of the true orbit
    (:func:`apparent_star_direction`), transits from :meth:`SlitScanner.predict_transits`, refined by
    Newton on ``n_j(t) . S(tau) = 0`` with ``S`` at each transit's own time (so that the filter's
    measurement model holds to < 1e-12 s); detected with the simulator's
    :class:`spintrack.models.simulator.DetectionModel` and blanked within ``moon_blank_halfwidth_deg`` of the
    Moon's spin azimuth (Chapter 4 I.B: the Moon floods the detector); Gaussian noise ``sigma_us``.
    Returns a dict of row arrays (``t``, ``t_true``, ``tau_s``, ``slit``, ``set_key``, ``direction``,
    ``source``, ``sigma_s``)."""
    from spintrack.models import catalog as catalog_mod
    from spintrack.models.attitude import FixedAxis
    from spintrack.models.frames import H_matrix
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.orbit import measurements as M
    from spintrack.models.orbit.simulate_nav import tdb_seconds_after
    from spintrack.models.sensors.slit_scanner import SlitScanner
    from spintrack.models.simulator import DetectionModel
    from spintrack.models.timescales import time_from_utc

    rng = np.random.default_rng(seed)
    sensor = sensor or SlitScanner()
    detection = detection or DetectionModel()
    epoch = time_from_utc(sim.orbit_epoch_utc)
    stars = catalog_mod.load_bright_stars(magnitude_limit)
    out = {k: [] for k in ("t", "t_true", "tau_s", "slit", "set_key", "direction", "source")}
    Xall, _ = _interp_rows(sim.truth_trajectory, sim.tau_s)
    for key in np.unique(sim.set_key):
        m = sim.set_key == key
        params = sim.attitude_true[int(key)]
        date = str(sim.date[m][0])
        period = 360.0 / float(params["sdot_deg_s"])
        t0, t1 = float(sim.t[m].min()) - 0.25 * period, float(sim.t[m].max()) + 0.25 * period
        tmid = 0.5 * (t0 + t1)
        tau_mid = float(tdb_seconds_after(epoch, time_from_utc(sim.tape_epoch[date], tmid)))
        x_mid, _ = _interp_rows(sim.truth_trajectory, np.array([tau_mid]))
        x_mid = x_mid[0]
        axis = np.asarray(FixedAxis.spin_axis(params))
        u_all = astrometric_star_directions(stars, epoch, tau_mid)
        zen = np.degrees(np.arccos(np.clip(u_all @ axis, -1, 1)))
        band = np.flatnonzero(np.abs(zen - sensor.field_centre_zenith_deg(float(params["sigma_deg"])))
                              <= sensor.field_halfwidth_deg + 2.0)
        if band.size == 0:
            continue
        u = u_all[band]
        S_mid = apparent_star_direction(u, _earth_velocity_km_s(epoch, [tau_mid]) + x_mid[3:])
        tr = sensor.predict_transits(params, S_mid, t0, t1)
        if tr["t"].size == 0:
            continue
        # Moon blanking in spin azimuth
        Hm = np.asarray(H_matrix(float(params["xi1_deg"]), float(params["xi2_deg"])))
        mu, _ = M.moon_apparent_jit(sim.tables, tau_mid, jnp.asarray(x_mid[:3]), jnp.asarray(x_mid[3:]))
        az = lambda d: np.degrees(np.arctan2(*(np.atleast_2d(d) @ Hm.T)[:, [1, 0]].T))  # noqa: E731
        blank = np.abs((az(S_mid) - az(np.asarray(mu)) + 180.0) % 360.0 - 180.0) < moon_blank_halfwidth_deg
        p = detection.probability(stars.instrument_mag[band][tr["source"]], tr["off_axis_deg"])
        p = np.where(blank[tr["source"]], 0.0, p)
        keep = rng.random(p.size) < p
        if not keep.any():
            continue
        t_pred, src, slit = tr["t"][keep], tr["source"][keep], tr["slit"][keep]
        tau = tdb_seconds_after(epoch, time_from_utc(sim.tape_epoch[date], t_pred))
        X, _ = _interp_rows(sim.truth_trajectory, tau)
        S = apparent_star_direction(u[src], _earth_velocity_km_s(epoch, tau) + X[:, 3:])
        att = np.tile([float(params.get(k, 0.0)) for k in ATT9], (t_pred.size, 1))
        t_true = t_pred.copy()
        for _ in range(3):
            g, gt, _, _ = _slit_rows(att, t_true, S, slit - 1)
            t_true = t_true - g / gt
        noise = rng.normal(0.0, sigma_us * 1e-6, t_true.size)
        out["t"].append(t_true + noise)
        out["t_true"].append(t_true)
        out["tau_s"].append(tau + (t_true - t_pred) + noise)
        out["slit"].append(slit)
        out["set_key"].append(np.full(t_true.size, int(key)))
        out["direction"].append(u[src])
        out["source"].extend([f"HIP {int(h)}" for h in stars.hip[band][src]])
    cat = {k: (np.concatenate(v) if k != "source" else np.asarray(v, dtype=str)) for k, v in out.items()}
    cat["sigma_s"] = np.full(cat["t"].size, sigma_us * 1e-6)
    return cat


def transits_from_simulation(sim, stars: dict | None = None, attitude: str = "given", moon_sigma_us: float = 5.0,
                             moon_t=None) -> OrbitTransits:
    """:class:`OrbitTransits` from a Moon-navigation simulation (its egress transits, times ``moon_t``
    if given, e.g. with added noise) and the star rows of :func:`simulate_star_transits`."""
    given = sim.attitude_given if attitude == "given" else sim.attitude_true
    mt = np.asarray(sim.t if moon_t is None else moon_t, dtype=float)
    n_m = mt.size
    parts = dict(t=[mt], tau_s=[sim.tau_s + (mt - sim.t)], slit=[sim.slit], set_key=[sim.set_key],
                 is_moon=[np.ones(n_m, bool)], direction=[np.zeros((n_m, 3))], zeta_rad=[sim.zeta_rad],
                 sigma_s=[np.full(n_m, moon_sigma_us * 1e-6)], source=[np.full(n_m, "Moon")], day=[sim.date])
    if stars is not None and stars["t"].size:
        n_s = stars["t"].size
        day_of = {int(k): d for k, d in zip(sim.set_key, sim.date)}
        for k, v in (("t", stars["t"]), ("tau_s", stars["tau_s"]), ("slit", stars["slit"]),
                     ("set_key", stars["set_key"]), ("is_moon", np.zeros(n_s, bool)),
                     ("direction", stars["direction"]), ("zeta_rad", np.zeros(n_s)), ("sigma_s", stars["sigma_s"]),
                     ("source", stars["source"]), ("day", np.array([day_of[int(k)] for k in stars["set_key"]]))):
            parts[k].append(v)
    c = {k: np.concatenate(v) for k, v in parts.items()}
    return OrbitTransits(c["t"], c["tau_s"], c["slit"], c["set_key"], c["is_moon"], c["direction"], c["zeta_rad"],
                         c["sigma_s"], {int(k): dict(v) for k, v in given.items()}, c["source"], c["day"])
