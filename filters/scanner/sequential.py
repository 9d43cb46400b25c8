"""Sequential estimation: EKF and UKF tracking a pass transit by transit, RTS smoother (issue 5).

State (seed 001, Chapter 3 I.A, fixed-axis model): the free parameters of
:func:`spintrack.filters.estimation.parameters.model_parameters` in that order -- spin-axis angles
``xi1_deg``, ``xi2_deg``, the azimuth Taylor terms *at the state's time*
``s, sdot, sddot, sdddot`` (the free ones must be a prefix of that chain; the
fixed tail keeps its configured value and is carried along exactly) and the
slit angles ``gamma_deg``, ``sigma_deg``, ``epsilon_deg``. Fixed parameters
are not in the state.

Propagation over ``dt``: the azimuth terms by the Taylor transition
``c(t + dt) = M(dt) c(t)`` (``M[m, k] = dt^(k-m)/(k-m)!``, the batch solver's
:func:`spintrack.filters.estimation.parameters._shift_matrix`), exact for the cubic azimuth; axis and
slit terms are random walks with process noise in arcsec per sqrt(hour).
The default axis scale is the report's drift, under 14 arcmin over 28 days
(Chapter 3 II.B): 14 arcmin / sqrt(672 h) = 32.4 arcsec/sqrt(h) (a random
walk reaching 14 arcmin in 28 days). The slit angles default to zero noise
(a rigid reticle); an optional white spin-acceleration noise drives the
highest free azimuth term.

Measurement: the pulse time ``t_obs`` against the transit time of its
associated source and slit; the residual is the batch solver's
``r = g / (dg/dt)`` (:func:`spintrack.filters.estimation.residual_kernels._kernels`, jax autodiff of
:func:`spintrack.models.sensors.slit_scanner.slit_constraint`), so ``h(x) = t_obs - r``.
GENTIME: for a window of the pass the transits of every tracked source are
predicted at a linearisation state ``x_lin`` (:meth:`SlitScanner.predict_transits`
at the first window; later windows, within a data set and into the next one of a
contiguous pass, by extending the last spin period: a pair transits at the same
azimuth every revolution) together with the Jacobian ``J = dr/dp``, all in one
jitted, batched jax call per refresh (forward-mode autodiff of
:func:`transit_residual`, the scalar form of the batch solver's residual; equal to
its kernel to 1e-13 s). A pulse's predicted time under the current state is then
``t_pred - J (x - x_lin)``. The table is re-linearised (one call: a Newton step
from the first-order times) when the state moves from ``x_lin`` by more than
:data:`RELINEARISE` (angles 1e-2 deg: the second-order term, ~delta^2 / omega, is
then below 3e-9 s, 1e-4 of the 30 us timing noise), so the EKF is linearised at its
current estimate to that accuracy. Inside a table the filter keeps the azimuth terms
about the table's reference time (a linear change of coordinates), so a pulse costs
a bisection, a few dot products and one scalar update in numpy: no jax per pulse.
The UKF evaluates the full nonlinear residual at every sigma point
(:func:`transit_residual` in numpy, vectorised over the points).

Association (per pulse): the predicted transits within a window of
``6 sqrt(S)`` around it; each candidate's innovation ``y`` and ``S = H P H^T +
R``; the most likely (largest Gaussian density) candidate whose NIS
``y^2 / S`` is inside the chi-square gate (``gate_probability`` 0.999, 10.83
for one degree of freedom) and whose transit has not been used already; it
must also beat the clutter hypothesis (``clutter_test``): ``P_D N(y; 0, S)``
(``P_D`` from the initialisation's detection counts, else 1) above the
measured density of pulses that did not associate (per second), the
likelihood-ratio test of a target against uniform clutter (Bar-Shalom & Li,
PDA), applied once ``S < 4 R`` (with a diffuse prior it would reject true
pulses of large innovation and bias the estimate). The pulse width joins both
likelihoods (``width_test``): log-normal width models learned online per
(source, slit) from its associated pulses and for clutter from the pulses
that associated with nothing. A rarely detected (source, slit) is not used
while a pulse in its gate would be its own with probability below
``min_source_posterior`` (0.95): ``P_D / (P_D + (1 - P_D) q)``, q the chance
of a clutter pulse in its gate at a missed transit. Each update records its
acceptance region ``NIS <= nis_limit`` (gate and clutter test), from which
:mod:`spintrack.filters.estimation.consistency` derives the bounds of the gated NIS mean. Over
seeded passes at 50 noise pulses/s the noise pulses among the updates fall
from 2.4 % (time likelihood only) to 0.6 %
(tests/benchmarks/bench_sequential.py). A pulse with none is noise and never updates the state.

Divergence: the NIS mean over the last ``window`` updates above its
``1 - 1e-6`` chi-square bound, no association for ``starve_scans`` spin
periods while predicted transits passed, or (with the initialisation's
detection counts) fewer than a quarter of the expected associations over
:data:`RATE_WINDOW_S`, declares divergence; the tracker
then re-acquires (identification plus batch solve of the data set that
follows) and reports the event.

EKF update in Joseph form ``P = (I - K H) P (I - K H)^T + K R K^T``,
symmetrised; UKF with filterpy's :class:`MerweScaledSigmaPoints` and
:func:`unscented_transform` (the transition is linear, so its prediction is
``F P F^T + Q`` exactly). RTS smoother (:func:`rts_smooth`) over the stored
prior/posterior pairs.

All azimuth terms are reported referred back to the tape epoch (formats.md
section 4), ``s0_deg`` in [0, 360).
"""
from __future__ import annotations

import bisect
import collections.abc
import math
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from spintrack.filters.estimation import batch, observations, parameters
from spintrack.filters.estimation.kalman import joseph_update, rts_recursion, wrap180  # noqa: F401 (re-exported)
from spintrack.models.attitude import FixedAxis

CHAIN = ("s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3")
ARCSEC_DEG = 1.0 / 3600.0
DRIFT_ARCSEC_PER_SQRT_H = 14.0 * 60.0 / math.sqrt(28.0 * 24.0)   # Chapter 3 II.B: < 14 arcmin in 28 days
# relinearisation tolerances (deg, deg/s, ...): second-order term of the transit time below ~1e-8 s
RELINEARISE = {"xi1_deg": 1e-2, "xi2_deg": 1e-2, "s0_deg": 1e-2, "sdot_deg_s": 5e-3, "sddot_deg_s2": 5e-4,
               "sdddot_deg_s3": 5e-5, "gamma_deg": 1e-2, "sigma_deg": 1e-2, "epsilon_deg": 1e-2}
GENTIME_WINDOW_S = 8.0
RATE_WINDOW_S = 2.0        # association-rate divergence test window
NEXT_SET_GAP_S = 60.0      # a new data set within this of the last table: extend the table periodically
SKIP_SOURCES = ("Moon", "Sun")


def _shift(n: int, tau: float) -> np.ndarray:
    """(n, n) Taylor shift: terms about t -> terms about t + tau,
    ``M[m, k] = tau^(k-m) / (k-m)!`` (:func:`spintrack.filters.estimation.parameters._shift_matrix`)."""
    t2 = tau * tau / 2.0
    M = np.array([[1.0, tau, t2, t2 * tau / 3.0], [0.0, 1.0, tau, t2], [0.0, 0.0, 1.0, tau], [0.0, 0.0, 0.0, 1.0]])
    return M[:n, :n]


# ------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class ProcessNoise:
    """Random-walk process noise in physical units.

    ``axis_arcsec_per_sqrt_h``: xi1, xi2 (default: the report's drift,
    32.4 arcsec/sqrt(h)); ``slit_arcsec_per_sqrt_h``: Gamma, sigma, epsilon;
    ``spin_accel_deg_s2_per_sqrt_s``: white noise on the highest free azimuth
    term (units of that term per sqrt(s), the term's own units)."""

    axis_arcsec_per_sqrt_h: float = DRIFT_ARCSEC_PER_SQRT_H
    slit_arcsec_per_sqrt_h: float = 0.0
    spin_accel_per_sqrt_s: float = 0.0

    @classmethod
    def none(cls) -> "ProcessNoise":
        return cls(0.0, 0.0, 0.0)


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
    lookahead: bool = True                 # hold an association until its gate closes (best pulse wins)
    width_test: bool = True                # pulse width joins the likelihood (learned per source/slit and for clutter)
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
    M = _shift(4, t)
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
    M = _shift(4, -st.t)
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
        F[np.ix_(layout.i_chain, layout.i_chain)] = _shift(4, dt)[:layout.nc, :layout.nc]
    return F


def process_covariance(layout: Layout, noise: ProcessNoise, dt: float) -> np.ndarray:
    Q = np.zeros((layout.n, layout.n))
    dt = abs(dt)
    qa = (noise.axis_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0   # deg^2 per s
    qs = (noise.slit_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
    for i in layout.axis_idx:
        Q[i, i] = qa * dt
    for i in layout.slit_idx:
        Q[i, i] = qs * dt
    if noise.spin_accel_per_sqrt_s > 0 and layout.nc:
        # white noise on the highest free term, integrated through the chain (continuous-time Taylor model)
        q = noise.spin_accel_per_sqrt_s ** 2
        m = layout.nc
        idx = layout.i_chain
        for a in range(m):
            for b in range(m):
                pa, pb = m - 1 - a, m - 1 - b      # powers of dt of each term's coupling
                Q[idx[a], idx[b]] += q * dt ** (pa + pb + 1) / ((pa + pb + 1) * math.factorial(pa) * math.factorial(pb))
    return Q


def propagate(layout: Layout, st: State, t: float, noise: ProcessNoise) -> tuple[State, np.ndarray]:
    """Prior at ``t``: the Taylor transition of the chain, random walks elsewhere. Returns (state, F)."""
    dt = float(t) - st.t
    chain = _shift(4, dt) @ np.concatenate([st.x[layout.i_chain], st.chain[layout.nc:]])
    chain[0] %= 360.0
    F = transition(layout, dt)
    x = st.x.copy()
    x[layout.i_chain] = chain[:layout.nc]
    P = F @ st.P @ F.T + process_covariance(layout, noise, dt)
    return State(t=float(t), x=x, P=0.5 * (P + P.T), fixed=st.fixed, chain=chain), F


# ------------------------------------------------------------------ sky: apparent directions per data set
class Sky:
    """Apparent directions (S1) of the catalog stars near the scanner's field and
    the planets, per data set, as :func:`spintrack.filters.estimation.observations.observations_from_labels`
    computes them (proper motion, aberration from the geostationary spacecraft,
    planets with light time and parallax). ``direction_time(t_first, sdot)``:
    the set's first pulse plus half of 25 scans, the nominal set mid time."""

    def __init__(self, epoch: str, config, axis, frame_rotation=None):
        from spintrack.models import catalog as catalog_mod
        from spintrack.models.simulator import BODY_NAMES

        self.epoch = epoch
        self.config = config
        stars = catalog_mod.load_bright_stars(config.search.magnitude_limit)
        axis = np.asarray(axis, dtype=float)
        centre = config.sensor.sigma_deg - config.sensor.optical_axis_offset_deg
        from spintrack.models.timescales import time_from_utc

        jd = float(time_from_utc(epoch).tt)
        z = np.degrees(np.arccos(np.clip(stars.directions_icrs(jd) @ axis, -1, 1)))
        band = stars.select(np.abs(z - centre) <= config.sensor.field_halfwidth_deg + 4.0)
        self.star_names = band.names()
        self.sky = catalog_mod.to_skyfield_stars(band) if len(band) else None
        self.planets = [p for p in ("venus", "mars", "jupiter", "mercury", "saturn")]
        self.planet_names = [BODY_NAMES[p] for p in self.planets]
        self.names = self.star_names + self.planet_names
        self.rotation = frame_rotation
        self._cache = {}

    def directions(self, set_id: int, t_s: float) -> np.ndarray:
        key = int(set_id)
        if key in self._cache:
            return self._cache[key]
        from spintrack.models import ephemeris as eph
        from spintrack.models.timescales import time_from_utc

        sc = self.config.spacecraft
        tm = time_from_utc(self.epoch, np.array([t_s]))
        pos, vel = eph.spacecraft_geostationary(tm, sc.longitude_deg, sc.latitude_deg)
        parts = []
        if self.sky is not None:
            parts.append(np.atleast_2d(eph.apparent_star_directions(self.sky, time_from_utc(self.epoch, t_s),
                                                                    pos[0], vel[0])))
        for p in self.planets:
            unit, _ = eph.apparent_body(p, tm, pos, vel)
            parts.append(np.atleast_2d(unit)[:1])
        d = np.concatenate(parts, axis=0)
        if self.rotation is not None:
            d = d @ np.asarray(self.rotation, dtype=float).T
        self._cache[key] = d
        return d


# ------------------------------------------------------------------ GENTIME table
PARAM_ORDER = ("xi1_deg", "xi2_deg") + CHAIN + ("gamma_deg", "sigma_deg", "epsilon_deg")


def transit_residual(xp, q, tau_s, direction, slit_index):
    """The batch residual ``r = g / (dg/dt)`` (one Newton step from the pulse time, as
    :func:`spintrack.filters.estimation.residual_kernels._row_residual` with ``newton_steps=1``) as scalar formulas, for ``xp`` =
    numpy or jax.numpy, broadcasting over rows and parameter sets (e.g. sigma points).

    ``g = n_j . (R(s(t)) H(xi1, xi2) S)`` (Chapter 3 I.A; H, R and the slit normal n_j = second row
    of B(sigma, rho_j) as in :mod:`spintrack.models.frames`, rho_j = eps + (2 - j) Gamma for slits j = 1, 2, 3);
    ``q`` the nine parameters in :data:`PARAM_ORDER` (azimuth terms about the reference time, first
    axis), ``tau_s`` the pulse time relative to it, ``direction`` (..., 3) in S1, ``slit_index`` 0..2.
    The predicted transit time is ``t_obs - r`` (s)."""
    d = math.pi / 180.0
    x1, x2 = q[0] * d, q[1] * d
    c1, s1, c2, s2 = xp.cos(x1), xp.sin(x1), xp.cos(x2), xp.sin(x2)
    S1, S2, S3 = direction[..., 0], direction[..., 1], direction[..., 2]
    u1 = c2 * S1 + s1 * s2 * S2 - c1 * s2 * S3
    u2 = c1 * S2 + s1 * S3
    u3 = s2 * S1 - s1 * c2 * S2 + c1 * c2 * S3
    t = tau_s
    s = q[2] + q[3] * t + q[4] * t * t / 2.0 + q[5] * t * t * t / 6.0
    rate = q[3] + q[4] * t + q[5] * t * t / 2.0
    rho = (q[8] + (1.0 - slit_index) * q[6]) * d
    sg = q[7] * d
    sr = xp.sin(rho)
    n1, n2, n3 = -sr * xp.cos(sg), xp.cos(rho), sr * xp.sin(sg)
    cs, sn = xp.cos(s * d), xp.sin(s * d)
    a1, a2 = cs * u1 + sn * u2, -sn * u1 + cs * u2
    g = n1 * a1 + n2 * a2 + n3 * u3
    dg = (n1 * a2 - n2 * a1) * rate * d
    return g / dg


_TABLE_KERNEL = None


def _table_kernel():
    """jit of ``q -> (r, dr/dq)`` over rows (forward-mode jax autodiff of :func:`transit_residual`)."""
    global _TABLE_KERNEL
    if _TABLE_KERNEL is None:
        from spintrack.models.jaxconfig import jax, jnp

        def r(q, tau, dirs, slit):
            return transit_residual(jnp, q, tau, dirs, slit)

        def f(q, tau, dirs, slit):
            return r(q, tau, dirs, slit), jax.jacfwd(r)(q, tau, dirs, slit)

        _TABLE_KERNEL = jax.jit(f)
    return _TABLE_KERNEL


def _table_kernel_call(layout: Layout, p: Mapping, chain: np.ndarray, tt: np.ndarray, dirs: np.ndarray,
                       slit_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residual ``r`` and ``J = dr/dp`` over the free parameters at rows ``tt`` (s, relative to the
    chain's reference time): one call of the jitted jax kernel (:func:`_table_kernel`), padded to a
    power-of-two bucket (minimum 256, so a pass compiles once or twice). Agrees with the batch
    solver's kernel (:func:`spintrack.filters.estimation.residual_kernels._kernels`) to round-off (tests/test_sequential.py)."""
    from spintrack.models.sensors.base import bucket_size, pad_rows

    n = tt.shape[0]
    if n == 0:
        return np.zeros(0), np.zeros((0, layout.n))
    size = bucket_size(n, 256)
    q = np.array([float(chain[CHAIN.index(k)]) if k in CHAIN else float(p[k]) for k in PARAM_ORDER])
    r, jac = _table_kernel()(q, pad_rows(np.asarray(tt, dtype=float), size), pad_rows(dirs, size),
                             pad_rows(np.asarray(slit_index, dtype=float), size))
    cols = [PARAM_ORDER.index(k) for k in layout.free]
    return np.asarray(r)[:n], np.asarray(jac)[:n][:, cols]


class Gentime:
    """Predicted transits of every source over ``[t_a, t_b]`` at the linearisation
    state ``lin``, with the batch residual's Jacobian over the free parameters
    (azimuth terms about ``lin.t``).

    Built by :meth:`SlitScanner.predict_transits` (a new window), or, with
    ``base`` (a table with the same reference time), re-linearised from it:
    the first-order times ``t_pred - J dx`` refined by one Newton step of the
    batch residual, in the same jitted, batched call that gives the new ``J``
    (the remaining error is second order in a step already below 1e-8 s) --
    what SCAT's GENTIME does when the estimate moves."""

    def __init__(self, layout: Layout, lin: State, directions: np.ndarray, t_a: float, t_b: float,
                 sensor, set_id: int, base: "Gentime | None" = None, periodic: "np.ndarray | None" = None):
        self.layout = layout
        self.t_ref = lin.t
        self.x_lin = lin.x.copy()
        self.chain_lin = lin.chain.copy()
        self.t_a, self.t_b = float(t_a), float(t_b)
        self.set_id = int(set_id)
        self.directions = directions
        p = lin.params(layout)
        used = None
        if base is not None:
            # same reference time: the first-order prediction, then one Newton step of the batch residual
            keep = base.t_pred >= t_a
            dx = lin.x - base.x_lin
            if layout.i_s is not None:
                dx[layout.i_s] = wrap180(dx[layout.i_s])
            tt = base.t_pred[keep] - base.J[keep] @ dx - lin.t
            self.source, self.slit, used = base.source[keep], base.slit[keep], base.used[keep]
        elif periodic is not None:
            tt, self.source, self.slit = _periodic_rows(lin, periodic, t_a, t_b)
        else:
            tr = sensor.predict_transits(p, directions, t_a - lin.t, t_b - lin.t)
            tt = tr["t"]
            self.source = tr["source"].astype(np.int64)
            self.slit = tr["slit"].astype(np.int64)
        n = tt.shape[0]
        dirs = directions[self.source] if n else np.zeros((0, 3))
        r, J = _table_kernel_call(layout, p, lin.chain, tt, dirs, self.slit - 1)
        self.t_pred = tt + lin.t - (0.0 if base is None and periodic is None else r)
        order = np.argsort(self.t_pred, kind="stable")
        if np.any(order != np.arange(n)):
            self.t_pred, self.source, self.slit, J = self.t_pred[order], self.source[order], self.slit[order], J[order]
            used = None if used is None else used[order]
        self.J = J
        self.used = np.zeros(n, dtype=bool) if used is None else used.copy()
        self.t_list = self.t_pred.tolist()

    def rows_last_period(self, dx: np.ndarray) -> np.ndarray | None:
        """``(k, 3)`` rows ``(t, source, slit)`` of the last spin period of the window with the times
        under ``x_lin + dx`` (first order), one per visible source and slit; None if empty."""
        if self.t_pred.size == 0:
            return None
        chain = self.chain_lin
        tau = self.t_b - self.t_ref
        rate = chain[1] + chain[2] * tau + chain[3] * tau * tau / 2.0
        if rate <= 0 or self.t_b - self.t_a < 1.5 * 360.0 / rate:
            return None
        tp = self.t_pred - self.J @ dx
        sel = np.flatnonzero(tp >= self.t_b - 360.0 / rate)
        code = self.source[sel] * 4 + self.slit[sel]
        _, last = np.unique(code[::-1], return_index=True)      # the latest of each source/slit
        sel = sel[::-1][last]
        return np.column_stack([tp[sel], self.source[sel], self.slit[sel]])

    def covers(self, t: float) -> bool:
        return self.t_a <= t <= self.t_b

    def offset(self, st: State) -> tuple[np.ndarray, np.ndarray]:
        """``(dx, T)``: the state minus x_lin in the table's parametrisation, and d(that)/dx."""
        L = self.layout
        T = np.eye(L.n)
        dx = st.x - self.x_lin
        if L.nc:
            M = _shift(4, self.t_ref - st.t)
            chain_ref = M @ np.concatenate([st.x[L.i_chain], st.chain[L.nc:]])
            dx[L.i_chain] = chain_ref[:L.nc] - self.chain_lin[:L.nc]
            if L.i_s is not None:
                dx[L.i_s] = wrap180(dx[L.i_s])
            T[np.ix_(L.i_chain, L.i_chain)] = M[:L.nc, :L.nc]
        return dx, T

    def stale(self, dx: np.ndarray) -> bool:
        return bool(np.any(np.abs(dx) > self.layout.tol))


def _periodic_rows(lin: State, rows: np.ndarray, t_a: float, t_b: float):
    """Transit times in ``[t_a, t_b]`` (relative to ``lin.t``) of the source/slit pairs ``rows``
    (``(t, source, slit)`` of one earlier transit each, :meth:`Gentime.rows_last_period`).

    Fixed axis and fixed directions within a data set: the slit constraint depends on time only
    through the azimuth, so a pair transits at the same azimuth every revolution, ``s_i + 360 k``
    (the set of visible pairs does not change); the times follow by inverting the cubic azimuth of
    ``lin`` (Newton), and the caller's Newton step of the batch residual absorbs the remaining
    second-order difference."""
    c = lin.chain
    poly = lambda tau: c[0] + c[1] * tau + c[2] * tau * tau / 2.0 + c[3] * tau ** 3 / 6.0  # noqa: E731
    rate = lambda tau: c[1] + c[2] * tau + c[3] * tau * tau / 2.0  # noqa: E731
    ta, tb = t_a - lin.t, t_b - lin.t
    s_i = poly(rows[:, 0] - lin.t)
    k_lo = np.ceil((poly(ta) - s_i) / 360.0)
    k_hi = np.floor((poly(tb) - s_i) / 360.0)
    counts = np.maximum(k_hi - k_lo + 1, 0).astype(int)
    rep = np.repeat(np.arange(rows.shape[0]), counts)
    k = k_lo[rep] + (np.arange(rep.size) - np.repeat(np.cumsum(counts) - counts, counts))
    target = s_i[rep] + 360.0 * k
    tt = ta + (target - poly(ta)) / rate(0.5 * (ta + tb))
    for _ in range(4):
        tt = tt - (poly(tt) - target) / rate(tt)
    return tt, rows[rep, 1].astype(np.int64), rows[rep, 2].astype(np.int64)


# ------------------------------------------------------------------ one filter
@dataclass
class Update:
    """One accepted measurement."""
    t: float
    row: int
    set_id: int
    source: str
    slit: int
    innovation_s: float
    S_s2: float
    nis: float
    k: int                      # index into the stored history
    nis_limit: float = float("inf")   # the acceptance region of this update: NIS <= nis_limit (gate, clutter test)


class Filter:
    """EKF or UKF over a :class:`Layout`. Drive it with :meth:`step` (one pulse).

    Internally the azimuth terms are kept about the GENTIME table's reference
    time ``t_ref`` (a linear change of coordinates: the Taylor transition is
    then the identity, the process noise of the random walks is added on the
    diagonal, and the measurement row is the table's ``-J`` directly), so a
    pulse costs a bisection, a few dot products and one scalar Joseph update
    in numpy; :attr:`state` and :attr:`history` convert back to terms about
    each update time. Nothing in the per-pulse path calls jax."""

    def __init__(self, layout: Layout, state: State, settings: FilterSettings, sky_names: Sequence[str]):
        from scipy.stats import chi2

        self.layout = layout
        self.settings = settings
        self.names = list(sky_names)
        self.R = (settings.sigma_us * 1e-6) ** 2
        self.gate = float(chi2.ppf(settings.gate_probability, 1))
        self.table: Gentime | None = None
        self.sensor = None
        self._used_t: list = []           # times (predicted at use) and source * 4 + slit of used transits
        self._used_code: list = []
        self.updates: list[Update] = []
        self.n_refresh = 0
        self.I = np.eye(layout.n)
        self.log_prior = np.zeros((len(self.names), 3))    # log detection prior per (source, slit)
        self._diag = np.arange(layout.n) * (layout.n + 1)
        self._n_seen = 0                   # pulses offered / not associated (the clutter rate, measured)
        self._n_clutter = 0
        self._t_first = None
        self._log_2pi = 0.5 * math.log(2.0 * math.pi)
        self._pending = None               # association held until its gate closes
        self.detections_per_scan = None    # expected associations per spin period (from detection counts)
        self._ready = None                 # update committed outside step (table change), returned by step
        # pulse-width model (log width): Welford (n, mean, M2) per (source, slit) and for clutter
        self._wstat = np.zeros((len(self.names), 3, 3))
        self._wnoise = np.zeros(3)
        self._width = float("nan")
        noise = settings.process
        qa = (noise.axis_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
        qs = (noise.slit_arcsec_per_sqrt_h * ARCSEC_DEG) ** 2 / 3600.0
        self._qdiag = np.zeros(layout.n)
        self._qdiag[layout.axis_idx] = qa
        self._qdiag[layout.slit_idx] = qs
        self._Qrate = np.diag(self._qdiag)
        self._spin_noise = noise.spin_accel_per_sqrt_s > 0 and layout.nc > 0
        # internal state: time, reference time, x and P with the chain about t_ref, the fixed chain tail
        self.fixed = state.fixed
        self.t = self.t_ref = state.t
        self.xr = state.x.copy()
        self.Pr = state.P.copy()
        self.tail = state.chain[layout.nc:].copy()
        self._dx = None
        self._raw = {"t": [state.t], "t_ref": [state.t], "x_prior": [self.xr], "P_prior": [self.Pr],
                     "x_post": [self.xr], "P_post": [self.Pr], "tail": [self.tail]}
        self._hist = None
        if settings.kind == "ukf":
            from filterpy.kalman import MerweScaledSigmaPoints

            n = layout.n
            kappa = 3.0 - n if settings.ukf_kappa is None else settings.ukf_kappa
            self.points = MerweScaledSigmaPoints(n, alpha=settings.ukf_alpha, beta=settings.ukf_beta, kappa=kappa)
            self._lambda_n = settings.ukf_alpha ** 2 * (n + kappa)
            self._fixed_q = None
        elif settings.kind != "ekf":
            raise ValueError(f"filter kind must be 'ekf' or 'ukf', got {settings.kind!r}")

    # ------------------------------------------------------------ state views
    def _state_at(self, t: float, x: np.ndarray, P: np.ndarray, t_ref: float, tail: np.ndarray) -> State:
        L = self.layout
        tau = t - t_ref
        chain = _shift(4, tau) @ np.concatenate([x[L.i_chain], tail])
        chain[0] %= 360.0
        x = x.copy()
        x[L.i_chain] = chain[:L.nc]
        T = transition(L, tau)
        P = T @ P @ T.T
        return State(t=float(t), x=x, P=0.5 * (P + P.T), fixed=self.fixed, chain=chain)

    @property
    def state(self) -> State:
        """The current estimate at its time (azimuth terms about :attr:`t`)."""
        return self._state_at(self.t, self.xr, self.Pr, self.t_ref, self.tail)

    @property
    def spin_rate_deg_s(self) -> float:
        L = self.layout
        chain = np.concatenate([self.xr[L.i_chain], self.tail])
        tau = self.t - self.t_ref
        return float(chain[1] + chain[2] * tau + chain[3] * tau * tau / 2.0)

    @property
    def history(self) -> dict:
        """Per update (index 0: the initial state): ``t``, priors, posteriors and ``chain``, with the
        azimuth terms about each update time (converted from the internal reference, vectorised; an engine
        that keeps its own arrays, :mod:`spintrack.filters.scanner.scan_engine`, leaves ``_history_builder`` to convert them
        when the history is first read)."""
        builder = self.__dict__.pop("_history_builder", None)
        if builder is not None:
            builder(self)
        raw = self._raw
        K = len(raw["t"])
        if self._hist is not None and len(self._hist["t"]) == K:
            return self._hist
        L = self.layout
        t = np.asarray(raw["t"])
        tau = t - np.asarray(raw["t_ref"])
        T = np.broadcast_to(np.eye(L.n), (K, L.n, L.n)).copy()
        M = np.zeros((K, 4, 4))
        t2 = tau * tau / 2.0
        for m in range(4):
            M[:, m, m] = 1.0
        M[:, 0, 1] = M[:, 1, 2] = M[:, 2, 3] = tau
        M[:, 0, 2] = M[:, 1, 3] = t2
        M[:, 0, 3] = t2 * tau / 3.0
        ic = L.i_chain
        if L.nc:
            T[:, ic[0]:ic[-1] + 1, ic[0]:ic[-1] + 1] = M[:, :L.nc, :L.nc]
        out = {"t": t.tolist()}
        tails = np.asarray(raw["tail"]).reshape(K, 4 - L.nc)
        for key in ("prior", "post"):
            x = np.asarray(raw["x_" + key])
            P = np.asarray(raw["P_" + key])
            xs = np.einsum("kij,kj->ki", T, x)
            Ps = T @ P @ np.transpose(T, (0, 2, 1))
            Ps = 0.5 * (Ps + np.transpose(Ps, (0, 2, 1)))
            if key == "post":
                chain = np.einsum("kij,kj->ki", M, np.concatenate([x[:, ic], tails], axis=1))
                chain[:, 0] %= 360.0
                out["chain"] = list(chain)
            if L.i_s is not None:
                xs[:, L.i_s] %= 360.0
            out["x_" + key] = list(xs)
            out["P_" + key] = list(Ps)
        self._hist = out
        return out

    # ------------------------------------------------------------ tables
    def _rereference(self, t: float) -> None:
        """Chain terms about ``t`` (coordinates change only: the estimate's time stays :attr:`t`)."""
        L = self.layout
        tau = t - self.t_ref
        if tau == 0.0 or not L.nc:
            self.t_ref = t
            return
        chain = _shift(4, tau) @ np.concatenate([self.xr[L.i_chain], self.tail])
        chain[0] %= 360.0
        x = self.xr.copy()
        x[L.i_chain] = chain[:L.nc]
        T = transition(L, tau)
        P = T @ self.Pr @ T.T
        self.xr, self.Pr, self.tail, self.t_ref = x, 0.5 * (P + P.T), chain[L.nc:].copy(), float(t)

    def _lin_state(self) -> State:
        """The current estimate with its chain about t_ref (the linearisation point of a table)."""
        L = self.layout
        chain = np.concatenate([self.xr[L.i_chain], self.tail])
        return State(t=self.t_ref, x=self.xr.copy(), P=self.Pr, fixed=self.fixed, chain=chain)

    def _install(self, tab: Gentime, marks: bool = True) -> None:
        # transits already used (same source and slit within 2 ms) keep their mark
        k0 = bisect.bisect_left(self._used_t, tab.t_a - 0.003)
        if marks and k0 < len(self._used_t) and tab.t_pred.size:
            code = tab.source * 4 + tab.slit
            for tu, cu in zip(self._used_t[k0:], self._used_code[k0:]):
                a = bisect.bisect_left(tab.t_list, tu - 2e-3)
                b = bisect.bisect_right(tab.t_list, tu + 2e-3)
                for i in range(a, b):
                    if code[i] == cu:
                        tab.used[i] = True
        self.table = tab
        self.n_refresh += 1
        self._offsets()

    def _offsets(self) -> None:
        """dx = x - x_lin in the table's coordinates (s0 wrapped)."""
        L = self.layout
        dx = self.xr - self.table.x_lin
        if L.i_s is not None:
            dx[L.i_s] = (dx[L.i_s] + 180.0) % 360.0 - 180.0
        self._dx = dx

    def table_ok(self, t: float, set_id: int) -> bool:
        tab = self.table
        return tab is not None and tab.set_id == set_id and tab.t_a <= t <= tab.t_b

    def ensure_table(self, t: float, set_id: int, directions: np.ndarray, sensor) -> Gentime:
        """A GENTIME table covering ``t`` for data set ``set_id``, linearised at the current estimate:
        within a data set or into the next one of a contiguous pass, extended from the last spin
        period of the previous table (:func:`_periodic_rows`, one jitted call); otherwise
        :meth:`SlitScanner.predict_transits`."""
        self.sensor = sensor
        old = self.table
        if self.table_ok(t, set_id) and not old.stale(self._dx):
            return old
        if self._pending is not None:
            self._ready = self._commit_pending() or self._ready
            old = self.table
        # the next data set of a contiguous pass: the same visible pairs, directions changed by far less
        # than an arcsec (aberration over seconds), absorbed by the Newton step
        contiguous = old is not None and (old.set_id == set_id or t - old.t_b < NEXT_SET_GAP_S)
        rows = old.rows_last_period(self._dx) if contiguous else None
        self._rereference(t)
        lin = self._lin_state()
        self._install(Gentime(self.layout, lin, directions, t - 0.01, t + GENTIME_WINDOW_S, sensor, set_id,
                              periodic=rows))
        return self.table

    def relinearise(self) -> None:
        """Re-linearise the current table at the current estimate (same reference time and window):
        a Newton step from the first-order predicted times; a new prediction if the estimate moved
        by more than 0.5 deg (or 0.5 deg/s ...) in any term."""
        old = self.table
        lin = self._lin_state()
        d = self.xr - old.x_lin
        if self.layout.i_s is not None:
            d[self.layout.i_s] = wrap180(d[self.layout.i_s])
        # the pulses come in time order: earlier transits are done (keep two spin periods for the extension)
        t_a = max(old.t_a, min(self.t - 0.01, old.t_b - 720.0 / self.spin_rate_deg_s))
        base = None if np.any(np.abs(d) > 0.5) else old
        self._install(Gentime(self.layout, lin, old.directions, t_a, old.t_b, self.sensor, old.set_id, base=base),
                      marks=base is None)

    # ------------------------------------------------------------ one pulse
    def step(self, t: float, row: int = -1, set_id: int = 1, width: float = float("nan")) -> Update | None:
        """Process a pulse at ``t``; returns the :class:`Update` committed by this call or None.

        With ``lookahead`` (default) the association of a pulse is held until its candidate
        transit's gate has closed (a later pulse in the same gate with a higher likelihood
        replaces it; a pulse for another transit, or past the gate, commits it), so a noise pulse
        arriving just before the true one cannot take its transit; the update then returned
        belongs to an earlier pulse (``Update.row``), :meth:`flush` commits the last one.
        The GENTIME table must cover ``t`` (:meth:`ensure_table`)."""
        if self._t_first is None:
            self._t_first = t
        self._n_seen += 1
        self._width = width
        done = self._ready
        self._ready = None
        pend = self._pending
        if pend is not None and t > pend["deadline"]:
            done = self._commit_pending()
            pend = None
        cand = self._associate(t, row, set_id)
        if cand is None:
            self._learn_clutter_width(width)
        if not self.settings.lookahead:
            if cand is None:
                self._n_clutter += 1
                return None
            return self._commit(cand)
        if cand is None:
            self._n_clutter += 1
        elif pend is None:
            self._pending = cand
        elif cand["c"] == pend["c"]:
            self._n_clutter += 1          # one of the two pulses of the gate is noise
            if cand["score"] > pend["score"]:
                self._pending = cand
        else:
            done = self._commit_pending()
            cand = self._associate(t, row, set_id)
            self._pending = cand
            if cand is None:
                self._n_clutter += 1
        return done

    def flush(self) -> Update | None:
        """Commit a held association (end of data, or before the table changes)."""
        done = self._ready
        self._ready = None
        if self._pending is not None:
            done = self._commit_pending() or done
        return done

    def _commit_pending(self) -> Update | None:
        cand, self._pending = self._pending, None
        up = self._commit(cand)
        if up is None:
            self._n_clutter += 1
        return up

    # ------------------------------------------------------------ pulse widths
    WIDTH_MIN_N = 8          # associations of a (source, slit) before its width model is used
    WIDTH_SD_FLOOR = 0.02    # floor of the log-width sd (2 %)

    @staticmethod
    def _welford(stat, x):
        stat[0] += 1.0
        d = x - stat[1]
        stat[1] += d / stat[0]
        stat[2] += d * (x - stat[1])

    def _learn_clutter_width(self, width: float) -> None:
        if self.settings.width_test and width > 0:
            self._welford(self._wnoise, math.log(width))

    def width_log_ratio(self, source_index: int, slit: int, width: float) -> float:
        """``log f_source(w) - log f_clutter(w)`` of a pulse width (log-normal models learned from the
        associated pulses of this (source, slit) and from the pulses that associated with nothing);
        0 until both models have :data:`WIDTH_MIN_N` pulses, or without a width."""
        if not (self.settings.width_test and width > 0):
            return 0.0
        a = self._wstat[source_index, slit - 1]
        b = self._wnoise
        if a[0] < self.WIDTH_MIN_N or b[0] < self.WIDTH_MIN_N:
            return 0.0
        lw = math.log(width)
        sa = max(math.sqrt(a[2] / (a[0] - 1.0)), self.WIDTH_SD_FLOOR)
        sb = max(math.sqrt(b[2] / (b[0] - 1.0)), self.WIDTH_SD_FLOOR)
        za, zb = (lw - a[1]) / sa, (lw - b[1]) / sb
        return -0.5 * za * za - math.log(sa) + 0.5 * zb * zb + math.log(sb)

    def clutter_rate_hz(self, t: float) -> float:
        """Pulses per second that did not associate so far (noise and untracked sources), at least
        one per elapsed second (floor 1 s)."""
        return (self._n_clutter + 1.0) / max(t - (self._t_first if self._t_first is not None else t), 1.0)

    def _associate(self, t: float, row: int, set_id: int) -> dict | None:
        """The best gated candidate transit of a pulse at ``t`` under the current estimate, or None."""
        bisect_left = bisect.bisect_left
        tab = self.table
        tp = tab.t_list
        n = len(tp)
        if n == 0:
            return None
        # candidates: predicted times (at the linearisation state) near t; window from the nearest one
        i0 = bisect_left(tp, t)
        j = i0 if i0 < n and (i0 == 0 or tp[i0] - t < t - tp[i0 - 1]) else i0 - 1
        if abs(tp[j] - t) > 0.05:     # nothing within 50 ms: noise without propagating
            return None
        # prior: identity transition in the reference coordinates, random-walk noise on the diagonal
        dt = t - self.t
        P = self.Pr + self._Qrate * abs(dt)
        if dt != 0.0:
            if self._spin_noise:
                P += self._spin_q(t, dt)
        J = tab.J
        R = self.R
        PJ = P @ J[j]
        S0 = float(J[j] @ PJ) + R
        w = max(self.settings.window_min_s, 6.0 * math.sqrt(S0))
        a = bisect_left(tp, t - w)
        b = bisect_left(tp, t + w)
        best = None
        used = tab.used
        src, sl = tab.source, tab.slit
        dx = self._dx
        for c in range(a, b):
            if used[c]:
                continue
            y = t - (tp[c] - float(J[c] @ dx))
            if c == j:
                S, PH = S0, PJ
            else:
                PH = P @ J[c]
                S = float(J[c] @ PH) + R
            nis = y * y / S
            if nis > self.gate:
                continue
            wl = self.width_log_ratio(int(src[c]), int(sl[c]), self._width)
            score = -0.5 * nis - 0.5 * math.log(S) + self.log_prior[src[c], sl[c] - 1] + wl
            if best is None or score > best[0]:
                best = (score, c, PH, y, S, nis)
        if best is None:
            return None
        # likelihood ratio against clutter: P_D N(y; 0, S) f_source(w) must exceed the clutter density
        # (per second) times f_clutter(w) (only once the predicted time is known to better than sqrt(3)
        # timing sigmas: with a diffuse prior the test would reject the true pulses of large innovation
        # and bias the estimate). Its acceptance region in NIS is recorded with the update.
        limit = self.gate
        score, c, PH, y, S, nis = best
        if self.settings.clutter_test and S < 4.0 * R:
            rate = self.clutter_rate_hz(t)
            rest = score + 0.5 * nis - self._log_2pi - math.log(rate)
            if rest - 0.5 * nis <= 0.0:
                return None
            limit = min(limit, 2.0 * rest)
            # a rarely detected (source, slit) (P_D from the initialisation's counts): at each transit it
            # misses, a clutter pulse falls in its gate with probability q = rate x gate width, so a pulse
            # in its gate is its own with probability P_D / (P_D + (1 - P_D) q); below the setting, the
            # source is not used (at 50 noise/s and P_D 0.1, 7 % of its associations would be noise)
            p_d = math.exp(self.log_prior[src[c], sl[c] - 1])
            if p_d < 1.0:
                q = rate * 2.0 * math.sqrt(limit * S)
                if p_d < self.settings.min_source_posterior * (p_d + (1.0 - p_d) * q):
                    return None
        deadline = (tp[c] - float(J[c] @ dx)) + math.sqrt(self.gate * S)     # the candidate's gate closes
        return {"score": score, "c": c, "PH": PH, "y": y, "S": S, "nis": nis, "P": P, "t": t, "row": row,
                "set_id": set_id, "deadline": deadline, "table": tab, "limit": limit, "width": self._width}

    def _commit(self, cand: dict) -> Update | None:
        """The Kalman update (EKF Joseph form, or UKF) of an associated pulse."""
        c, PH, y, S, nis, P, t = cand["c"], cand["PH"], cand["y"], cand["S"], cand["nis"], cand["P"], cand["t"]
        tab = cand["table"]
        J, R = tab.J, self.R
        tp, used, src, sl = tab.t_list, tab.used, tab.source, tab.slit
        row, set_id = cand["row"], cand["set_id"]
        if self.settings.kind == "ekf":
            # Joseph form with H = -J[c]: K = P H^T / S = -PH / S
            K = PH * (-1.0 / S)
            A = self.I + K[:, None] * J[c]
            Pn = A @ P @ A.T
            Pn += (R * K)[:, None] * K
            x = self.xr + K * y
        else:
            x, Pn, y, S = self._ukf_update(self.xr, P, t, tab, c)
            nis = y * y / S
            if nis > self.gate:
                return None
        Pn = 0.5 * (Pn + Pn.T)
        raw = self._raw
        raw["t"].append(t)
        raw["t_ref"].append(self.t_ref)
        raw["x_prior"].append(self.xr)
        raw["P_prior"].append(P)
        raw["x_post"].append(x)
        raw["P_post"].append(Pn)
        raw["tail"].append(self.tail)
        self.xr, self.Pr, self.t = x, Pn, t
        used[c] = True
        self._used_t.append(tp[c])
        self._used_code.append(int(src[c]) * 4 + int(sl[c]))
        up = Update(t=float(t), row=int(row), set_id=int(set_id), source=self.names[int(src[c])],
                    slit=int(sl[c]), innovation_s=float(y), S_s2=float(S), nis=float(nis), k=len(raw["t"]) - 1,
                    nis_limit=float(cand.get("limit", self.gate)))
        w = cand.get("width", float("nan"))
        if self.settings.width_test and w > 0:
            self._welford(self._wstat[int(src[c]), int(sl[c]) - 1], math.log(w))
        self.updates.append(up)
        self._offsets()
        if np.greater(np.abs(self._dx), self.layout.tol).any() and self.sensor is not None:
            self.relinearise()
        return up

    def _spin_q(self, t: float, dt: float) -> np.ndarray:
        """Spin-acceleration process noise over ``dt`` ending at ``t``, in the reference coordinates."""
        L = self.layout
        Q = process_covariance(L, ProcessNoise(0.0, 0.0, self.settings.process.spin_accel_per_sqrt_s), dt)
        T = transition(L, self.t_ref - t)
        return T @ Q @ T.T

    def _ukf_update(self, xr: np.ndarray, P: np.ndarray, t: float, tab: Gentime, c: int):
        """Unscented update with the full nonlinear batch residual  at each
        sigma point (:func:`transit_residual` in numpy). Sigma points and weights are filterpy's :class:`MerweScaledSigmaPoints` (the points
        ``x +- rows of chol((n + lambda) P)^T``, computed here in one vectorised step), the transform is
        filterpy's :func:`unscented_transform`."""
        from filterpy.kalman import unscented_transform

        L = self.layout
        U = np.linalg.cholesky(self._lambda_n * P).T
        sig = np.concatenate([xr[None, :], xr + U, xr - U], axis=0)
        if self._fixed_q is None:
            p = self._lin_state().params(L)
            self._fixed_q = [p[k] for k in PARAM_ORDER]
        q = [sig[:, L.index[k]] if k in L.index else (self.tail[CHAIN.index(k) - L.nc] if k in CHAIN else
             self._fixed_q[i]) for i, k in enumerate(PARAM_ORDER)]
        r = transit_residual(np, q, t - self.t_ref, tab.directions[tab.source[c]], int(tab.slit[c]) - 1)
        zs = (-r)[:, None]     # predicted transit time minus t at each sigma point
        Wm, Wc = self.points.Wm, self.points.Wc
        zp, S = unscented_transform(zs, Wm, Wc, np.array([[self.R]]))
        dxs = sig - xr
        Pxz = (Wc[:, None] * dxs).T @ (zs - zp)
        S = float(S[0, 0])
        K = Pxz[:, 0] / S
        y = float(-zp[0])                      # observed (t - t) minus predicted offset
        x = xr + K * y
        Pn = P - S * np.outer(K, K)
        return x, Pn, y, S


# ------------------------------------------------------------------ smoother


def rts_smooth(layout: Layout, history: dict, noise: ProcessNoise) -> dict:
    """Rauch-Tung-Striebel fixed-interval smoother over a filter's history (:func:`rts_recursion`
    with the Taylor transition of :func:`transition`). Returns ``{"t", "x", "P"}`` (azimuth terms
    about each time)."""
    t = np.asarray(history["t"])
    out = rts_recursion(lambda k: transition(layout, t[k + 1] - t[k]), history["x_prior"], history["P_prior"],
                        history["x_post"], history["P_post"], layout.i_s)
    return {"t": t, **out}


def smoothed_state(layout: Layout, smoothed: dict, history: dict, k: int, fixed: dict) -> State:
    x = smoothed["x"][k]
    chain = np.asarray(history["chain"][k]).copy()
    chain[:layout.nc] = x[layout.i_chain]
    return State(t=float(smoothed["t"][k]), x=x, P=smoothed["P"][k], fixed=fixed, chain=chain)


# ------------------------------------------------------------------ initialisation
def _reorder(sol, layout: Layout) -> tuple[dict, np.ndarray]:
    """Batch solution -> (epoch parameters, a-priori covariance over layout.free)."""
    idx = [sol.labels.index(k) for k in layout.free]
    cov = np.asarray(sol.covariance_apriori)[np.ix_(idx, idx)]
    return dict(sol.parameters), cov


def batch_initializer(config, free, labels: Callable | None = None, rotation=None, frame="ICRF",
                      reject_k: float | None = 2.0):
    """``init(tape_rows, rows) -> (params, covariance, info)`` or None: identification
    (:func:`spintrack.filters.identify.pipeline.identify_tape`, or ``labels(rows) -> (sources, slits)``
    for given labels) plus a batch solve (:func:`spintrack.filters.estimation.batch.solve`) of the rows."""
    layout = Layout(free)

    def init(sub_tape, rows):
        from spintrack.filters.identify.starting_values import starting_values

        ident = None
        if labels is not None:
            sources, slits = labels(rows)
        else:
            from spintrack.filters.identify.pipeline import identify_tape

            ident = identify_tape(sub_tape, config)
            if not ident.identified:
                return None, {"status": ident.status}
            sources, slits = ident.source, ident.slit
        obs = observations.observations_from_labels(sub_tape, sources, slits, config, rotation=rotation, frame=frame)
        if len(obs) < 3 * layout.n:
            return None, {"status": f"only {len(obs)} labelled transits"}
        if ident is None:
            if config.apriori is None or config.apriori.spin_axis_ra_deg is None:
                return None, {"status": "labels without identification need [apriori]"}
        start = starting_values(obs, config, FixedAxis, ident, rotation, layout.free)
        sol = batch.solve(obs, start, list(layout.free), sigma_us=config.sensor.transit_sigma_us,
                          reject_k=reject_k)
        if not sol.converged or sol.rank["deficient"]:
            return None, {"status": f"batch solve failed: {sol.termination}; {'; '.join(sol.warnings)}"}
        params, cov = _reorder(sol, layout)
        return (params, cov), {"status": "identified" if ident is not None else "labels", "n_used": sol.n_used,
                               "rms_residual_us": sol.rms_residual_us,
                               "sources": sorted({d["source"] for d in sol.identified}),
                               "counts": {(d["source"], int(d["slit"])): int(d["n"]) for d in sol.identified}}

    return init


# ------------------------------------------------------------------ the tracker
@dataclass
class Segment:
    filter: Filter
    start_t: float
    diverged: bool = False
    keep: np.ndarray | None = None


class Tracker:
    """Feed tape rows one at a time (:meth:`push`), then :meth:`finish`.

    Acquisition buffers the rows of a data set until it ends, then runs
    ``initializer`` (identification + batch solve) on them, starts a filter
    at the set's first pulse with the batch covariance times ``inflate`` and
    replays the buffered rows through it. Divergence (windowed NIS, or no
    association for ``starve_scans`` spin periods while transits were
    predicted) closes the segment and re-acquires from the next rows.
    ``initial=(params, cov[, sources[, counts]])`` starts tracking at the first
    row without acquisition (``counts``: detections per (source, slit) of the
    initialisation, the detection prior). ``on_update(Update, Filter)`` is called for each update.
    """

    def __init__(self, epoch: str, config, free: Sequence[str], settings: FilterSettings,
                 initializer: Callable | None = None, initial=None, inflate: float = 100.0, rotation=None,
                 on_update: Callable | None = None, on_event: Callable | None = None):
        from spintrack.models.sensors.slit_scanner import SlitScanner
        from scipy.stats import chi2

        self.epoch = epoch
        self.config = config
        self.layout = Layout(free)
        self.settings = settings
        self.initializer = initializer
        self.initial = initial
        self.inflate = float(inflate)
        self.rotation = rotation
        self.on_update = on_update
        self.on_event = on_event
        s = config.sensor
        self.sensor = SlitScanner(slit_width_arcmin=s.slit_width_arcmin, field_halfwidth_deg=s.field_halfwidth_deg,
                                  optical_axis_offset_deg=s.optical_axis_offset_deg, transit_sigma_us=s.transit_sigma_us)
        self.sky: Sky | None = None
        self.segments: list[Segment] = []
        self.events: list[dict] = []
        self.buffer: list[tuple] = []
        self.first_t: dict = {}
        self.n_rows = self.n_pulses = self.n_sun = 0
        W = settings.divergence_window
        self.nis_hi = float(chi2.ppf(1.0 - settings.divergence_probability / 2, W)) / W
        self.nis_lo = float(chi2.ppf(settings.divergence_probability / 2, W)) / W
        self._replaying = False
        self._rate_checked = -math.inf
        self._rate_since = -math.inf
        self._last_pulse_t = -math.inf

    @property
    def filter(self) -> Filter | None:
        seg = self.segments[-1] if self.segments else None
        return None if seg is None or seg.diverged else seg.filter

    def _event(self, **e):
        self.events.append(e)
        if self.on_event is not None:
            self.on_event(e)

    def push(self, set_id: int, t: float, kind: str, width: float = float("nan"), row: int = -1) -> None:
        self.n_rows += 1
        self.first_t.setdefault(int(set_id), float(t))
        if kind == "pulse":
            self.n_pulses += 1
        elif kind == "sun":
            self.n_sun += 1
        if self.filter is None:
            if self.initial is not None and not self.segments:
                params, cov = self.initial[:2]
                self._start(params, np.asarray(cov), float(t), "a-priori")
            else:
                if self.buffer and self.buffer[-1][0] != int(set_id):
                    self._acquire()
                if self.filter is None:
                    self.buffer.append((int(set_id), float(t), kind, float(width), int(row)))
                    return
        self._track(int(set_id), float(t), kind, int(row), float(width))

    def finish(self) -> None:
        if self.filter is None and self.buffer:
            self._acquire()
        f = self.filter
        if f is not None:
            up = f.flush()
            if up is not None:
                self._updated(up, f, up.t)

    @property
    def n_noise(self) -> int:
        """Pulses that updated no state (noise, untracked sources, rows of failed acquisitions)."""
        return self.n_pulses - sum(len(s.filter.updates) for s in self.segments)

    # ------------------------------------------------------------------
    def _start(self, params, cov, t0, how, sources=None, counts=None):
        if self.sky is None:
            self.sky = Sky(self.epoch, self.config, FixedAxis.spin_axis(params), self.rotation)
        st = state_from_epoch(self.layout, params, cov * self.inflate, t0)
        if sources is None and self.initial is not None and len(self.initial) > 2:
            sources = self.initial[2]
        if counts is None and self.initial is not None and len(self.initial) > 3:
            counts = self.initial[3]
        # tracked sources: those the initialisation identified (as SCAT tracks its identified stars) and the
        # planets; without a list, every catalog source in the band
        keep = (np.arange(len(self.sky.names)) if not sources else
                np.array([i for i, nm in enumerate(self.sky.names) if nm in set(sources)], dtype=int))
        self.segments.append(Segment(Filter(self.layout, st, self.settings, [self.sky.names[i] for i in keep]), t0))
        self.segments[-1].keep = keep
        if counts:
            # detection prior per (source, slit): how often the initialisation saw it (SCAT's regular stars)
            f = self.segments[-1].filter
            top = max(counts.values())
            for i, nm in enumerate(f.names):
                for j in range(3):
                    f.log_prior[i, j] = math.log((counts.get((nm, j + 1), 0) + 0.5) / (top + 1.0))
            f.detections_per_scan = float(np.sum(np.exp(f.log_prior)))
        self._event(event="start", t=t0, how=how)

    def _acquire(self):
        from spintrack.filters.io.tape import Tape

        rows = self.buffer
        self.buffer = []
        if not rows:
            return
        sub = Tape(epoch=self.epoch, metadata={"format": "spintrack-tape/1", "epoch": self.epoch},
                   set_id=[r[0] for r in rows], t=[r[1] for r in rows], kind=[r[2] for r in rows],
                   width=[r[3] for r in rows], amplitude=np.full(len(rows), np.nan))
        result, info = self.initializer(sub, np.array([r[4] for r in rows])) if self.initializer else (None, {
            "status": "no initializer"})
        if result is None:
            self._event(event="acquisition failed", t=rows[0][1], set=rows[0][0], reason=info.get("status", "?"))
            return
        params, cov = result
        self._start(params, cov, rows[0][1], f"identification + batch of set {rows[0][0]} ({info.get('status')})",
                    info.get("sources"), info.get("counts"))
        for r in rows:
            if self.filter is None:      # diverged again while replaying: keep the rest for the next acquisition
                self.buffer.append(r)
                continue
            self._track(r[0], r[1], r[2], r[4], r[3])

    def _directions(self, set_id, t):
        f = self.filter
        sdot = f.spin_rate_deg_s
        return self.sky.directions(set_id, self.first_t.get(set_id, t) + 12.5 * 360.0 / sdot)[self.segments[-1].keep]

    def _track(self, set_id, t, kind, row, width=float("nan")):
        if kind != "pulse":
            return
        f = self.filter
        if not f.table_ok(t, set_id):
            f.ensure_table(t, set_id, self._directions(set_id, t), self.sensor)
        up = f.step(t, row, set_id, width)
        if t - self._last_pulse_t > 0.5:          # a gap in the data: the rate window restarts
            self._rate_since = t
        self._last_pulse_t = t
        if t - self._rate_checked >= 1.0:
            self._rate_checked = t
            self._check_association_rate(t)
            if self.filter is None:
                return
        if up is None:
            self._check_starvation(t)
            return
        self._updated(up, f, t)

    def _check_association_rate(self, t):
        """Divergence when the associations over the last ``RATE_WINDOW_S`` fall below a quarter of
        those expected from the initialisation's detection counts: a lost filter keeps associating
        clutter (at 300 noise pulses/s some pulse is in some gate most of the time, and the clutter
        test makes those look consistent), so starvation and the NIS window alone do not see it."""
        f = self.filter
        if (f is None or f.detections_per_scan is None or t - self.segments[-1].start_t < 2 * RATE_WINDOW_S
                or t - self._rate_since < RATE_WINDOW_S):
            return
        expected = f.detections_per_scan * f.spin_rate_deg_s / 360.0 * RATE_WINDOW_S
        if expected < 20:
            return
        n = 0
        for u in reversed(f.updates):
            if u.t < t - RATE_WINDOW_S:
                break
            n += 1
        if n < 0.25 * expected:
            self._diverge(t, f"{n} associations over {RATE_WINDOW_S:.0f} s where {expected:.0f} were expected")

    def _updated(self, up, f, t):
        if self.on_update is not None:
            self.on_update(up, f)
        W = self.settings.divergence_window
        if len(f.updates) >= W and len(f.updates) % 10 == 0:
            m = float(np.mean([u.nis for u in f.updates[-W:]]))
            if not (self.nis_lo <= m <= self.nis_hi):
                self._diverge(t, f"windowed NIS {m:.2f} outside [{self.nis_lo:.2f}, {self.nis_hi:.2f}] over {W} updates")

    def _check_starvation(self, t):
        f = self.filter
        last = f.updates[-1].t if f.updates else self.segments[-1].start_t
        period = 360.0 / f.spin_rate_deg_s
        if t - last < self.settings.starve_scans * period:
            return
        tab = f.table
        passed = int(np.sum((tab.t_pred > last) & (tab.t_pred < t)))
        if passed >= 10:
            self._diverge(t, f"no association for {t - last:.2f} s while {passed} transits were predicted")

    def _diverge(self, t, reason):
        seg = self.segments[-1]
        seg.diverged = True
        self._event(event="divergence", t=float(t), reason=reason, updates=len(seg.filter.updates))
        self.buffer = []


# ------------------------------------------------------------------ results
class LazyHistory(collections.abc.Mapping):
    """A filter's :attr:`Filter.history`, converted when first read (a live pass, or a ``track`` run without
    ``--smooth``, never reads it): a read-only mapping with the same keys and values."""

    def __init__(self, f: "Filter"):
        self._f = f
        self._h = None

    def _data(self) -> dict:
        if self._h is None:
            self._h = self._f.history
        return self._h

    def __getitem__(self, key):
        return self._data()[key]

    def __iter__(self):
        return iter(self._data())

    def __len__(self):
        return len(self._data())


@dataclass
class TrackResult:
    layout: Layout
    kind: str
    parameters: dict                 # final filter estimate referred to the epoch
    covariance: np.ndarray
    updates: list
    history: dict
    events: list
    n_pulses: int
    n_rows: int
    n_noise: int
    n_refresh: int
    fixed: dict
    smoothed_parameters: dict | None = None
    smoothed_covariance: np.ndarray | None = None
    smoothed: dict | None = None
    filter: Filter | None = None

    def sigma(self, smoothed=False) -> dict:
        P = self.smoothed_covariance if smoothed else self.covariance
        return {k: float(math.sqrt(max(P[i, i], 0.0))) for i, k in enumerate(self.layout.free)}


def result_of(tracker: Tracker, smooth: bool = False) -> TrackResult:
    good = [s for s in tracker.segments if not s.diverged]
    if not good:
        raise RuntimeError("tracking never acquired: " + "; ".join(
            f"{e['event']} at t={e['t']:.2f}: {e.get('reason', '')}" for e in tracker.events))
    f = good[-1].filter
    params, cov = epoch_estimate(tracker.layout, f.state)
    res = TrackResult(layout=tracker.layout, kind=f.settings.kind, parameters=params, covariance=cov,
                      updates=f.updates, history=LazyHistory(f), events=tracker.events, n_pulses=tracker.n_pulses,
                      n_rows=tracker.n_rows, n_noise=tracker.n_noise, n_refresh=f.n_refresh, fixed=f.state.fixed,
                      filter=f)
    if smooth and len(f.history["t"]) > 1:
        sm = rts_smooth(tracker.layout, f.history, f.settings.process)
        k = 1   # the first update (index 0 is the initial prior)
        st = smoothed_state(tracker.layout, sm, f.history, k, f.state.fixed)
        res.smoothed_parameters, res.smoothed_covariance = epoch_estimate(tracker.layout, st)
        res.smoothed = sm
    return res


def track_tape(tape, config, free: Sequence[str], settings: FilterSettings | None = None, initializer=None,
               initial=None, inflate: float = 100.0, smooth: bool = False, rotation=None,
               on_update=None) -> TrackResult:
    """Run a tracker over a whole :class:`spintrack.filters.io.tape.Tape` (rows in order)."""
    settings = settings or FilterSettings(sigma_us=config.sensor.transit_sigma_us)
    if initializer is None and initial is None:
        initializer = batch_initializer(config, free, rotation=rotation, frame=config.frame)
    tr = Tracker(tape.epoch, config, free, settings, initializer=initializer, initial=initial, inflate=inflate,
                 rotation=rotation, on_update=on_update)
    kinds = tape.kind.tolist()
    for i, (sid, t, kind, w) in enumerate(zip(tape.set_id.tolist(), tape.t.tolist(), kinds, tape.width.tolist())):
        tr.push(sid, t, kind, w, i)
    tr.finish()
    return result_of(tr, smooth)


def truth_state_errors(result: TrackResult, truth: Mapping, smoothed=False) -> tuple[np.ndarray, np.ndarray]:
    """(errors (K, n), covariances (K, n, n)) of the posterior (or smoothed) states against a
    fixed-axis truth (epoch parameters), azimuth terms compared about each update time."""
    L = result.layout
    h = result.history
    xs = result.smoothed["x"] if smoothed else h["x_post"]
    Ps = result.smoothed["P"] if smoothed else h["P_post"]
    chain0 = np.array([float(truth.get(k, 0.0)) for k in CHAIN])
    errs, covs = [], []
    for k in range(1, len(h["t"])):
        ref = np.array([float(truth[kk]) for kk in L.free])
        if L.nc:
            ref[L.i_chain] = (_shift(4, h["t"][k]) @ chain0)[:L.nc]
        e = xs[k] - ref
        if L.i_s is not None:
            e[L.i_s] = wrap180(e[L.i_s])
        errs.append(e)
        covs.append(Ps[k])
    return np.array(errs), np.array(covs)
