"""Batch weighted least squares on transit times: SCAT and SCOOT (seed 001, Chapter 3).

The model is the transit constraint of formats.md section 1, ``g = n_j(t) . S``
(:func:`spintrack.models.sensors.slit_scanner.slit_constraint`). As SCAT does (Chapter 3
I.B), each transit's residual is expressed in time::

    r_i = g(p, t_i, S_i, j_i) / (dg/dt)(p, t_i, S_i, j_i)    [s, observed - computed]

the first Newton step from the observed time to the predicted transit
(``newton_steps=2`` iterates once more; the difference is below 0.01 us at
30 us residuals). Jacobians ``dr/dp`` come from jax autodiff of that same
function (``jax.jacfwd`` over the parameter dict), vmapped over rows and
jitted once per model and power-of-two row bucket (the free columns are
picked from the full Jacobian, so a new free set does not recompile);
padded rows are dropped before the normal equations (zero weight).

Estimation (Chapter 3 I.B and II.B, Appendix D):

* weighted Gauss-Newton, each step from the SVD of the column-equilibrated
  weighted Jacobian, with a Levenberg-Marquardt safeguard (the damping is
  only switched on when a Gauss-Newton step fails to lower the cost);
  converged when every parameter moves by less than ``xtol`` (1e-8) times
  its own 1-sigma; at most 50 iterations (ATTUD4);
* outlier loop: transits with ``|r| > reject_k * RMS`` (2 as SCAT) are
  dropped and the problem re-solved (``reject_passes`` times, 1 as SCAT);
* covariance ``(J^T W J)^-1`` with the a-priori timing sigma, and the same
  scaled by the post-fit variance factor (residual variance over sigma^2,
  corrected for the truncation of the residual distribution by the
  rejection, ``scipy.stats.truncnorm``); correlations;
* rank deficiency: singular values of the equilibrated Jacobian below
  ``rcond`` times the largest are declared null; the step leaves those
  combinations at their starting values, their sigmas are reported as
  ``None`` and the null-space direction is named in ``rank`` and
  ``warnings`` (e.g. Gamma and sigma free with all stars in one narrow
  zenith band, the locus of Appendix D).

Azimuth terms refer to the tape epoch in every output, but each data set
is solved about its own mid time (``s(t) = a0 + a1 (t-tm) + ...``): the
epoch-referred ``s0`` of a set far from the epoch is an extrapolation whose
correlation with ``sdot`` would ruin the conditioning; the conversion is
linear and the covariance is carried through it exactly.

Second sensor model (Explorer XI, seed 000 Appendix IV): with
``model=ExplorerSpin`` the rows are Moore's observations, each with a
``kind`` (:data:`KIND_NAMES`): solar transit time and earth edge times
(horizon or terminator channel) with the same first-Newton-step time
residual of their constraints (:func:`spintrack.models.sensors.sun_sensor.sun_constraint`,
:func:`spintrack.models.sensors.earth_sensor.earth_constraint`), and sun amplitudes
whose residual is in cosine units, ``k - s . o`` with k from the
calibration (Appendix IV, "Amplitude of sun signal"). Rows carry their own
a-priori sigma (``Observations.sigma``: s for times, cosine for
amplitudes; the weight is its inverse square, Appendix IV "Examination")
and an ``extra`` vector (the Sun unit for earth rows); the sensor
calibration terms (``sun_gain``, ...) and ``earth_field_radius_deg`` are
parameters of the problem. Rows are grouped by kind and each group runs
its own jitted kernel (the slit scanner is the one-group case, unchanged).
Residual statistics are reported per kind (``rms_by_kind``); rejection and
the variance factor work on residuals divided by their sigma.

Several data sets: :func:`solve` with ``joint=True`` fits per-set azimuth
terms with shared axis and slit terms; :func:`solve_per_set` solves each set
alone (Tables 3-VI, 4-III).

>>> import numpy as np
>>> from spintrack.models.sensors.slit_scanner import SlitScanner
>>> from spintrack.models.frames import ra_dec_to_axis
>>> truth = dict(xi1_deg=179.34, xi2_deg=-0.63, s0_deg=263.38, sdot_deg_s=636.94307,
...              sddot_deg_s2=0.0, sdddot_deg_s3=0.0, gamma_deg=-11.102, sigma_deg=84.204, epsilon_deg=0.383)
>>> stars = ra_dec_to_axis([10.0, 80.0, 150.0, 220.0, 300.0], [-25.0, -20.0, -30.0, -22.0, -28.0])
>>> tr = SlitScanner().predict_transits(truth, stars, 0.0, 5.0)
>>> obs = Observations(t=tr["t"], directions=stars[tr["source"]], slit=tr["slit"])
>>> start = dict(truth, xi1_deg=179.3, s0_deg=263.3)
>>> sol = solve(obs, start, ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"], reject_k=None)
>>> sol.converged, round(sol.parameters["xi1_deg"], 8), sol.rms_residual_us < 1e-3
(True, 179.34, True)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Mapping, Sequence

import numpy as np

from spintrack.models.attitude import FixedAxis, Precessional
from spintrack.models.attitude_explorer import ExplorerSpin
from spintrack.models.sensors.base import bucket_size, pad_rows
from spintrack.models.sensors.slit_scanner import SLIT_PARAMETERS, slit_constraint

MAX_ITERATIONS = 50          # ATTUD4 (Chapter 3 I.B)
XTOL_SIGMA = 1e-8            # converged when every step < XTOL_SIGMA x its 1-sigma
# Rank: singular values of the weighted Jacobian with unit-norm columns. A
# combination with singular value below RCOND x the largest is determined
# more than 1,000 times worse than its parameters one at a time: at 30 us
# and ~600 transits that is a slit-angle sigma of degrees, far outside the
# linear regime (Gauss-Newton then crawls along the curved Gamma/sigma
# locus of Appendix D without converging). Such combinations are declared
# undetermined and held at their starting values.
RCOND = 1e-3
ILL_CONDITIONED = 100.0      # condition number worth a warning (correlations beyond ~0.9999)

# Azimuth-like terms: Taylor chains in time (value, rate, acceleration, jerk).
CHAINS = {
    FixedAxis.name: (("s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3"),),
    Precessional.name: (("psi0_deg", "psidot_deg_s"), ("phi0_deg", "phidot_deg_s")),
    ExplorerSpin.name: (("s0_deg", "sdot_deg_s"),),
}

# Measurement kinds (Observations.kind). The slit scanner's transits are kind 0;
# Moore's Appendix IV observations are the others.
KIND_SLIT, KIND_SUN_TIME, KIND_SUN_AMPLITUDE, KIND_EARTH_HORIZON, KIND_EARTH_TERMINATOR = 0, 1, 2, 3, 4
KIND_NAMES = {KIND_SLIT: "slit transit", KIND_SUN_TIME: "sun time", KIND_SUN_AMPLITUDE: "sun amplitude",
              KIND_EARTH_HORIZON: "earth horizon", KIND_EARTH_TERMINATOR: "earth terminator"}
TIME_KINDS = (KIND_SLIT, KIND_SUN_TIME, KIND_EARTH_HORIZON, KIND_EARTH_TERMINATOR)   # residuals in s
# sensor parameters of each attitude model's problem (after the attitude terms)
SUN_EARTH_PARAMETERS = ("sun_gain", "sun_gain_drift_per_day", "sun_cal_exponent", "earth_field_radius_deg")
SENSOR_PARAMETERS = {ExplorerSpin.name: SUN_EARTH_PARAMETERS}
SENSOR_DEFAULTS = {ExplorerSpin.name: {"sun_gain": 1.0, "sun_gain_drift_per_day": 0.0, "sun_cal_exponent": 1.0,
                                       "earth_field_radius_deg": 5.0}}


def model_parameters(model=FixedAxis) -> tuple:
    """Every estimable parameter of ``model``: attitude terms then sensor terms
    (slit angles; for :class:`ExplorerSpin` the sun calibration and the earth
    field radius, :data:`SUN_EARTH_PARAMETERS`)."""
    return tuple(model.parameters) + SENSOR_PARAMETERS.get(model.name, SLIT_PARAMETERS)


def model_defaults(model=FixedAxis) -> dict:
    """Default values of the parameters of ``model``'s problem that have one."""
    return {**SENSOR_DEFAULTS.get(model.name, {}), **model.defaults}


def is_slit_model(model) -> bool:
    """Whether ``model``'s rows are slit-scanner transits (else Moore's sun/earth rows)."""
    return model.name not in SENSOR_PARAMETERS


def chain_keys(model=FixedAxis) -> tuple:
    return tuple(k for chain in CHAINS[model.name] for k in chain)


# ------------------------------------------------------------------ observations
@dataclass
class Observations:
    """Identified transits: one row per (source, slit) event.

    ``t`` seconds after the tape epoch, ``directions`` (N, 3) unit vectors of
    the source in S1 (apparent, as seen from the spacecraft), ``slit`` 1..3.
    ``target`` is the constraint value at the event (0 for a point source).
    ``row`` indexes the tape row each transit came from (reported for
    rejected transits). ``frame`` names S1 ("ICRF" or "mean-of-date").

    Sun/earth rows (Moore, Appendix IV): ``kind`` per row (:data:`KIND_NAMES`,
    default all :data:`KIND_SLIT`; ``slit`` is 0 on other rows);
    ``directions`` is the Sun unit for sun rows and the spacecraft -> Earth
    centre vector in Earth radii for earth rows; ``target`` the raw spike
    amplitude on amplitude rows; ``extra`` (N, 3) the Sun unit on earth
    rows; ``sigma`` the a-priori sigma of each row (s for time rows, cosine
    units for amplitude rows; None: ``solve``'s uniform ``sigma_us``).
    """

    t: np.ndarray
    directions: np.ndarray
    slit: np.ndarray
    set_id: np.ndarray | None = None
    source: list | None = None
    row: np.ndarray | None = None
    target: np.ndarray | None = None
    frame: str = "ICRF"
    n_pulses: int | None = None
    skipped: dict = field(default_factory=dict)
    kind: np.ndarray | None = None
    sigma: np.ndarray | None = None
    extra: np.ndarray | None = None

    def __post_init__(self):
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        n = self.t.shape[0]
        self.directions = np.broadcast_to(np.asarray(self.directions, dtype=np.float64), (n, 3)).copy()
        self.slit = np.asarray(self.slit, dtype=np.int64).reshape(-1)
        self.set_id = (np.ones(n, dtype=np.int64) if self.set_id is None
                       else np.asarray(self.set_id, dtype=np.int64).reshape(-1))
        self.source = ["?"] * n if self.source is None else list(self.source)
        self.row = np.arange(n) if self.row is None else np.asarray(self.row, dtype=np.int64).reshape(-1)
        self.target = np.zeros(n) if self.target is None else np.asarray(self.target, dtype=np.float64).reshape(-1)
        self.kind = (np.zeros(n, dtype=np.int64) if self.kind is None
                     else np.asarray(self.kind, dtype=np.int64).reshape(-1))
        if self.sigma is not None:
            self.sigma = np.broadcast_to(np.asarray(self.sigma, dtype=np.float64), (n,)).copy()
        self.extra = (np.zeros((n, 3)) if self.extra is None
                      else np.broadcast_to(np.asarray(self.extra, dtype=np.float64), (n, 3)).copy())
        for name in ("slit", "set_id", "row", "target", "kind"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"Observations.{name} has {getattr(self, name).shape[0]} rows, t has {n}")
        if len(self.source) != n:
            raise ValueError(f"Observations.source has {len(self.source)} rows, t has {n}")
        if n and not np.isin(self.kind, tuple(KIND_NAMES)).all():
            raise ValueError(f"Observations.kind must be one of {sorted(KIND_NAMES)}")
        if self.sigma is not None and not np.all(self.sigma > 0):
            raise ValueError("Observations.sigma must be positive")
        if n and not np.isin(self.slit[self.kind == KIND_SLIT], (1, 2, 3)).all():
            raise ValueError("Observations.slit must be 1, 2 or 3")
        if self.n_pulses is None:
            self.n_pulses = n

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def select(self, mask) -> "Observations":
        mask = np.asarray(mask)
        idx = np.flatnonzero(mask) if mask.dtype == bool else mask
        return replace(self, t=self.t[idx], directions=self.directions[idx], slit=self.slit[idx],
                       set_id=self.set_id[idx], source=[self.source[i] for i in idx], row=self.row[idx],
                       target=self.target[idx], kind=self.kind[idx],
                       sigma=None if self.sigma is None else self.sigma[idx], extra=self.extra[idx])

    def sets(self) -> list:
        return sorted(set(int(s) for s in self.set_id))


def observations_from_labels(tape, sources, slits, config=None, catalog=None, rotation=None, frame="ICRF",
                             skip=("Moon", "Sun")):
    """Observations from a tape and per-row labels (``sources[i]`` a name or None,
    ``slits[i]`` 1..3 or 0), with apparent directions as the simulator computes
    them: catalog stars and planets once per data set at the set's mid time,
    seen from the geostationary spacecraft at ``config.spacecraft`` (formats.md
    section 1). The Moon (an extended body seen at its trailing-edge egress)
    and the Sun sensor's pulses are left out and counted in ``skipped``.
    ``rotation`` (3, 3), if given, maps ICRF components into the output
    ``frame`` (e.g. :func:`spintrack.models.ephemeris.mean_of_date_rotation`).
    """
    from spintrack.models.errors import InputError
    from spintrack.models import catalog as catalog_mod
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    n = len(tape)
    sources = list(sources)
    slits = np.asarray(slits, dtype=np.int64).reshape(-1)
    if len(sources) != n or slits.shape[0] != n:
        raise InputError("<labels>", None, f"labels have {len(sources)} sources / {slits.shape[0]} slits, tape {n} rows")
    lon = config.spacecraft.longitude_deg if config is not None else -47.0
    lat = config.spacecraft.latitude_deg if config is not None else 0.0
    is_pulse = np.asarray(tape.kind) == "pulse"
    use = np.array([bool(s) and s not in skip for s in sources]) & (slits > 0) & is_pulse
    skipped = {}
    for s, ok, sl in zip(sources, use, slits):
        if not ok and s:
            skipped[s] = skipped.get(s, 0) + 1
    hips = sorted({int(s.split()[1]) for s, ok in zip(sources, use) if ok and s.startswith("HIP ")})
    if catalog is None and hips:
        limit = config.search.magnitude_limit if config is not None else 4.0
        catalog = catalog_mod.load_bright_stars(max(limit, 4.0))
        missing = [h for h in hips if not np.any(catalog.hip == h)]
        if missing:
            catalog = catalog_mod.load_bright_stars(max(limit, 6.5))
    star_rows = {}
    for h in hips:
        try:
            star_rows[h] = catalog.index_of(h)
        except KeyError as exc:
            raise InputError("<labels>", None, str(exc)) from None
    stars_sel = catalog.select(np.array([star_rows[h] for h in hips], dtype=int)) if hips else None
    sky = catalog_mod.to_skyfield_stars(stars_sel) if hips else None
    hip_col = {h: i for i, h in enumerate(hips)}

    idx = np.flatnonzero(use)
    directions = np.zeros((idx.size, 3))
    set_col = tape.set_id[idx]
    for set_number in np.unique(set_col):
        in_set = tape.set_id == set_number
        mid = 0.5 * (float(tape.t[in_set].min()) + float(tape.t[in_set].max()))
        t_mid = time_from_utc(tape.epoch, np.array([mid]))
        pos, vel = eph.spacecraft_geostationary(t_mid, lon, lat)
        star_dirs = (np.atleast_2d(eph.apparent_star_directions(sky, time_from_utc(tape.epoch, mid), pos[0], vel[0]))
                     if sky is not None else None)
        rows_here = np.flatnonzero(set_col == set_number)
        cache = {}
        for k in rows_here:
            name = sources[idx[k]]
            if name.startswith("HIP "):
                directions[k] = star_dirs[hip_col[int(name.split()[1])]]
            else:
                if name not in cache:
                    try:
                        unit, _ = eph.apparent_body(name.lower(), t_mid, pos, vel)
                    except ValueError as exc:
                        raise InputError("<labels>", None, f"unknown source {name!r}: {exc}") from None
                    cache[name] = np.atleast_2d(unit)[0]
                directions[k] = cache[name]
    if rotation is not None:
        directions = directions @ np.asarray(rotation, dtype=float).T
    return Observations(t=tape.t[idx], directions=directions, slit=slits[idx], set_id=set_col,
                        source=[sources[i] for i in idx], row=idx, frame=frame,
                        n_pulses=int(is_pulse.sum()), skipped=skipped)


def initial_azimuth(obs: Observations, params: Mapping, sdot_min_deg_s: float, sdot_max_deg_s: float,
                    optical_axis_offset_deg: float = 19.90, field_halfwidth_deg: float = 15.0) -> dict:
    """Starting ``s0_deg`` (tape epoch) and ``sdot_deg_s`` from labelled transits
    and an approximate axis: each transit puts the azimuth at its crossing
    value (closed form, :meth:`SlitScanner.crossing_azimuths_deg`) modulo 360;
    the rate maximising ``|sum exp(i (s_cross - sdot t))|`` over the
    configured bounds (a periodogram, resolution 1/50 of its peak width,
    then a parabola through the three best points) and the phase at that
    rate give the linear azimuth."""
    from spintrack.models.sensors.slit_scanner import SlitScanner

    sc = SlitScanner(optical_axis_offset_deg=optical_axis_offset_deg, field_halfwidth_deg=field_halfwidth_deg)
    s_cross, _, _ = sc.crossing_azimuths_deg(params, obs.directions)
    s_obs = np.radians(s_cross[np.arange(len(obs)), obs.slit - 1])
    t = obs.t - obs.t.mean()
    span = max(float(np.ptp(obs.t)), 1e-3)
    step = 360.0 / span / 50.0
    grid = np.arange(sdot_min_deg_s, sdot_max_deg_s + step, step)
    power = np.empty(grid.size)
    for i0 in range(0, grid.size, 256):
        g = grid[i0:i0 + 256]
        phase = s_obs[None, :] - np.radians(g)[:, None] * t[None, :]
        power[i0:i0 + 256] = np.abs(np.exp(1j * phase).sum(axis=1))
    k = int(np.argmax(power))
    rate = grid[k]
    if 0 < k < grid.size - 1:
        y0, y1, y2 = power[k - 1:k + 2]
        denom = y0 - 2 * y1 + y2
        if denom < 0:
            rate = grid[k] + 0.5 * step * (y0 - y2) / denom
    s_mid = np.degrees(np.angle(np.exp(1j * (s_obs - np.radians(rate) * t)).sum()))
    s0 = (s_mid - rate * obs.t.mean()) % 360.0
    return {"s0_deg": float(s0), "sdot_deg_s": float(rate)}


# ------------------------------------------------------------------ jax kernels
@lru_cache(maxsize=None)
def _row_residual(model, newton_steps: int):
    """r(p, t, S, slit_index, target): observed minus computed transit time (s)."""
    from spintrack.models.jaxconfig import jax

    g = slit_constraint(model)

    def residual(params, t, direction, slit_index, target):
        f = lambda tt: g(params, tt, direction, slit_index) - target  # noqa: E731
        tk = t
        for _ in range(newton_steps):
            value, rate = jax.value_and_grad(f)(tk)
            tk = tk - value / rate
        return t - tk

    return residual


@lru_cache(maxsize=None)
def _kernels(model, newton_steps: int):
    """Jitted, vmapped ``(residuals, (residuals, jacobians))`` over rows.

    Arguments: ``shared`` (dict of scalars: every parameter that is the same
    for all rows), ``chain`` (dict of per-row arrays: the azimuth terms of
    each row's data set about its reference time), then the rows ``t``
    (relative to that reference time), ``S``, slit index and target. The
    Jacobian is taken with respect to every parameter and the free columns
    are picked afterwards, so one compilation per model and row bucket
    serves every free set.
    """
    from spintrack.models.jaxconfig import jax

    row = _row_residual(model, newton_steps)

    def f(shared, chain, t, direction, slit_index, target):
        return row({**shared, **chain}, t, direction, slit_index, target)

    def f_and_jac(*args):
        return f(*args), jax.jacfwd(f, argnums=(0, 1))(*args)

    axes = (None, 0, 0, 0, 0, 0)
    return jax.jit(jax.vmap(f, in_axes=axes)), jax.jit(jax.vmap(f_and_jac, in_axes=axes))


@lru_cache(maxsize=None)
def _row_residual_sun_earth(model, kind: int, newton_steps: int):
    """r(p, t, vector, target, extra) of one of Moore's observations (Appendix IV, "Examination").

    * sun time: ``g = j4 . S`` (the fan plane, :func:`~spintrack.models.sensors.sun_sensor.sun_constraint`;
      Moore's ``s . do/dt = 0``), r = observed - computed time (s);
    * earth horizon / terminator: :func:`~spintrack.models.sensors.earth_sensor.earth_constraint`
      channel 0 / 1 with ``vector`` = spacecraft -> Earth (Earth radii) and
      ``extra`` = the Sun unit, r in s as above (horizon: Moore's
      ``Delta t = (cos rho - e . o) / (e . do/dt)`` up to the sign convention
      and the field radius);
    * sun amplitude: ``r = k - S . o`` in cosine units, k = the calibration's
      inverse at the raw amplitude ``target`` (unclipped, so that noise above
      full scale keeps its information and its derivative).
    """
    from spintrack.models.jaxconfig import jax, jnp
    from spintrack.models.sensors.earth_sensor import HORIZON, TERMINATOR, earth_constraint
    from spintrack.models.sensors.sun_sensor import calibration_gain, sun_constraint

    if kind == KIND_SUN_AMPLITUDE:
        def residual(params, t, vector, target, extra):
            ratio = target / calibration_gain(params, t)
            k = jnp.sign(ratio) * jnp.abs(ratio) ** (1.0 / params["sun_cal_exponent"])
            return k - model.matrix(params, t)[0] @ vector

        return residual
    if kind == KIND_SUN_TIME:
        g, channel = sun_constraint(model), 0
    elif kind == KIND_EARTH_HORIZON:
        g, channel = earth_horizon_constraint(model), HORIZON
    elif kind == KIND_EARTH_TERMINATOR:
        g, channel = earth_constraint(model), TERMINATOR
    else:
        raise ValueError(f"kind {kind} is not a sun/earth observation")

    def residual(params, t, vector, target, extra):
        p = {**params, "sun_unit": extra}
        f = lambda tt: g(p, tt, vector, channel)  # noqa: E731
        tk = t
        for _ in range(newton_steps):
            # forward-mode time derivative: under the parameter jacfwd a forward-over-forward graph
            # compiles several times faster than value_and_grad's forward-over-reverse one
            value, rate = jax.jvp(f, (tk,), (jnp.ones_like(tk),))
            tk = tk - value / rate
        return t - tk

    return residual


@lru_cache(maxsize=None)
def earth_horizon_constraint(model=ExplorerSpin):
    """Channel 0 of :func:`spintrack.models.sensors.earth_sensor.earth_constraint` alone,
    ``o . e - cos(rho + alpha)`` (that function evaluates both channels and
    selects one; the terminator's 64-point circle would otherwise be traced,
    compiled and run for every horizon row). Same signature."""
    from spintrack.models.jaxconfig import jnp

    def g(params, t, d, channel):
        M = model.matrix(params, t)
        D = jnp.sqrt(d @ d)
        rho = jnp.arcsin(1.0 / D)
        return M[0] @ (d / D) - jnp.cos(rho + jnp.radians(params["earth_field_radius_deg"]))

    g.__name__ = f"earth_horizon_constraint_{model.name}"
    return g


@lru_cache(maxsize=None)
def _kernels_sun_earth(model, kind: int, newton_steps: int):
    """As :func:`_kernels` for the rows of one sun/earth ``kind``: arguments
    ``fixed, free, chain, t, vector, target, extra`` (``fixed`` and ``free``
    dicts of scalars). The Jacobian is taken with respect to ``free`` and
    ``chain`` only: the model has 17 parameters and the terminator row a
    64-point circle, so differentiating the fixed ones would cost ~4x the
    run time; jit compiles once per free set (the dict structure)."""
    from spintrack.models.jaxconfig import jax

    row = _row_residual_sun_earth(model, kind, newton_steps)

    def f(fixed, free, chain, t, vector, target, extra):
        return row({**fixed, **free, **chain}, t, vector, target, extra)

    def f_and_jac(*args):
        return f(*args), jax.jacfwd(f, argnums=(1, 2))(*args)

    axes = (None, None, 0, 0, 0, 0, 0)
    return jax.jit(jax.vmap(f, in_axes=axes)), jax.jit(jax.vmap(f_and_jac, in_axes=axes))


# ------------------------------------------------------------------ problem layout
def _taylor_shift(values: Sequence[float], tau: float) -> np.ndarray:
    """Chain (c0, c1, ...) at time 0 -> the same polynomial's terms about time tau."""
    return _shift_matrix(len(values), tau) @ np.asarray(values, dtype=float)


def _shift_matrix(n: int, tau: float) -> np.ndarray:
    """M with (terms about tau) = M (terms about 0): M[m, k] = tau^(k-m)/(k-m)!, k >= m."""
    M = np.zeros((n, n))
    for m in range(n):
        for k in range(m, n):
            M[m, k] = tau ** (k - m) / math.factorial(k - m)
    return M


class _Problem:
    """Bookkeeping between parameter dicts and the free-parameter vector."""

    def __init__(self, model, obs: Observations, params0: Mapping, free, joint: bool):
        self.model = model
        names = model_parameters(model)
        defaults = model_defaults(model)
        full = {k: float(params0.get(k, defaults.get(k, 0.0))) for k in names}
        missing = [k for k in names if k not in params0 and k not in defaults]
        if missing:
            raise KeyError(f"starting values missing for {', '.join(missing)}")
        unknown = [k for k in free if k not in names]
        if unknown:
            raise KeyError(f"unknown free parameter(s) {', '.join(unknown)} for model {model.name}; known: {', '.join(names)}")
        self.free = tuple(k for k in names if k in free)
        self.params0 = full
        self.chains = CHAINS[model.name]
        self.chain_set = set(chain_keys(model))
        self.shared_free = tuple(k for k in self.free if k not in self.chain_set)
        self.chain_free = tuple(k for k in chain_keys(model) if k in self.free)
        self.shared_fixed = tuple(k for k in names if k not in self.chain_set and k not in self.free)
        self.chain_fixed = tuple(k for k in chain_keys(model) if k not in self.free)
        # groups: one per data set (joint) or a single one
        sets = np.asarray(obs.set_id)
        if joint:
            self.group_ids = np.unique(sets)
            self.group_of_row = np.searchsorted(self.group_ids, sets)
        else:
            self.group_ids = np.array([0])
            self.group_of_row = np.zeros(len(obs), dtype=np.int64)
        self.n_groups = len(self.group_ids)
        # reference times: mid time of each group, when the free terms of every chain are a prefix
        prefix_ok = all(all(c[i] in self.free for i in range(sum(k in self.free for k in c))) for c in self.chains)
        t_ref = np.zeros(self.n_groups)
        # (sun/earth models: the slowly moving frame, calibration drift, nutation and roll phases are
        # referred to the epoch through the row time, so their rows keep t about the epoch)
        if prefix_ok and len(obs) and is_slit_model(model):
            for gi in range(self.n_groups):
                tt = obs.t[self.group_of_row == gi]
                t_ref[gi] = 0.5 * (tt.min() + tt.max()) if tt.size else 0.0
        self.t_ref = t_ref
        # chain terms about each group's reference time (the internal parameters)
        self.chain_values = np.zeros((self.n_groups, len(chain_keys(model))))
        ck = chain_keys(model)
        for gi in range(self.n_groups):
            col = 0
            for chain in self.chains:
                vals = _taylor_shift([full[k] for k in chain], t_ref[gi])
                # the angle itself modulo 360 (the model is periodic): a set an hour after the epoch has
                # s ~ 2e6 deg, whose round-off (2e-10 deg) would exceed the convergence tolerance
                vals[0] = vals[0] % 360.0
                self.chain_values[gi, col:col + len(chain)] = vals
                col += len(chain)
        self.chain_index = {k: i for i, k in enumerate(ck)}
        # layout of the free vector: shared free, then per group the free chain terms
        self.labels = list(self.shared_free)
        for gi in range(self.n_groups):
            for k in self.chain_free:
                self.labels.append(k if not joint else f"{k}[set {int(self.group_ids[gi])}]")
        self.n_free = len(self.labels)

    def x0(self) -> np.ndarray:
        x = [self.params0[k] for k in self.shared_free]
        for gi in range(self.n_groups):
            x += [self.chain_values[gi, self.chain_index[k]] for k in self.chain_free]
        return np.array(x, dtype=float)

    def split(self, x):
        ns = len(self.shared_free)
        xs = {k: float(x[i]) for i, k in enumerate(self.shared_free)}
        chain = self.chain_values.copy()
        xc_group = np.asarray(x[ns:], dtype=float).reshape(self.n_groups, len(self.chain_free))
        for j, k in enumerate(self.chain_free):
            chain[:, self.chain_index[k]] = xc_group[:, j]
        return xs, chain

    def column_of(self, gi: int, k: str) -> int:
        return len(self.shared_free) + gi * len(self.chain_free) + self.chain_free.index(k)

    def epoch_parameters(self, x, group: int = 0) -> dict:
        """All parameters with the chain terms of ``group`` referred to the tape epoch."""
        xs, chain = self.split(x)
        out = dict(self.params0)
        out.update(xs)
        col = 0
        for c in self.chains:
            vals = _taylor_shift(chain[group, col:col + len(c)], -self.t_ref[group])
            out.update({k: float(v) for k, v in zip(c, vals)})
            col += len(c)
        return out

    def epoch_transform(self) -> np.ndarray:
        """Jacobian of the epoch-referred free parameters with respect to the internal ones."""
        T = np.eye(self.n_free)
        for gi in range(self.n_groups):
            for c in self.chains:
                fk = [k for k in c if k in self.free]
                if not fk:
                    continue
                M = _shift_matrix(len(c), -self.t_ref[gi])[:len(fk), :len(fk)]
                cols = [self.column_of(gi, k) for k in fk]
                T[np.ix_(cols, cols)] = M
        return T


class _Evaluator:
    """Residuals (s; cosine on amplitude rows) and Jacobian (per unit of each free parameter).

    Rows are evaluated in parts, one per kernel: all rows at once for the
    slit scanner, one part per observation kind for sun/earth rows; each
    part is padded to its own power-of-two bucket."""

    def __init__(self, problem: _Problem, obs: Observations, newton_steps: int = 1):
        from spintrack.models.jaxconfig import jnp

        self.p = problem
        self.n = len(obs)
        gr = problem.group_of_row
        t_rel = obs.t - problem.t_ref[gr]
        self.parts = []
        self.slit = is_slit_model(problem.model)
        if self.slit:
            idx = np.arange(self.n)
            size = bucket_size(self.n)
            rows = (jnp.asarray(pad_rows(t_rel, size)), jnp.asarray(pad_rows(obs.directions, size)),
                    jnp.asarray(pad_rows(obs.slit - 1, size)), jnp.asarray(pad_rows(obs.target, size)))
            self.parts.append((_kernels(problem.model, newton_steps), rows, pad_rows(gr, size), idx))
            return
        for kind in np.unique(obs.kind):
            idx = np.flatnonzero(obs.kind == kind)
            size = bucket_size(idx.size)
            rows = tuple(jnp.asarray(pad_rows(a[idx], size))
                         for a in (t_rel, obs.directions, obs.target, obs.extra))
            self.parts.append((_kernels_sun_earth(problem.model, int(kind), newton_steps), rows,
                               pad_rows(gr[idx], size), idx))

    def _args(self, x, part):
        from spintrack.models.jaxconfig import jnp

        _, rows, group, _ = part
        xs, chain = self.p.split(x)
        per_row = chain[group]
        shared = {k: jnp.asarray(float(self.p.params0[k])) for k in self.p.shared_fixed}
        chain_rows = {k: jnp.asarray(per_row[:, i]) for k, i in self.p.chain_index.items()}
        if not self.slit:
            return (shared, {k: jnp.asarray(v) for k, v in xs.items()}, chain_rows) + rows
        shared.update({k: jnp.asarray(v) for k, v in xs.items()})
        return (shared, chain_rows) + rows

    def residuals(self, x) -> np.ndarray:
        r = np.zeros(self.n)
        for part in self.parts:
            (f, _), _, _, idx = part
            r[idx] = np.asarray(f(*self._args(x, part)))[: idx.size]
        return r

    def residuals_and_jacobian(self, x):
        n = self.n
        r = np.zeros(n)
        J = np.zeros((n, self.p.n_free))
        gr_all = self.p.group_of_row
        nc = len(self.p.chain_free)
        ns = len(self.p.shared_free)
        for part in self.parts:
            (_, fj), _, _, idx = part
            m = idx.size
            rp, (js, jc) = fj(*self._args(x, part))
            r[idx] = np.asarray(rp)[:m]
            for i, k in enumerate(self.p.shared_free):
                J[idx, i] = np.asarray(js[k])[:m]
            gr = gr_all[idx]
            for j, k in enumerate(self.p.chain_free):
                J[idx, ns + gr * nc + j] = np.asarray(jc[k])[:m]
        return r, J


# ------------------------------------------------------------------ result
@dataclass
class BatchSolution:
    """What :func:`solve` returns. Angles in degrees, rates per second, times in s.

    ``parameters``: every parameter of the model, azimuth terms referred to
    the tape epoch (joint solutions: those of the first set; every set's in
    ``set_terms``). ``sigma``: 1-sigma of each free parameter scaled by the
    post-fit variance factor (``None`` where not determined, see ``rank``);
    ``sigma_apriori``: from the a-priori timing sigma alone. ``covariance``
    (scaled) and ``covariance_apriori`` and ``correlation`` are over
    ``labels``. ``residual_us`` holds the final residual of every input
    observation (rejected ones included), ``used`` marks those in the fit.
    """

    model: str
    frame: str
    free: tuple
    labels: list
    parameters: dict
    sigma: dict
    sigma_apriori: dict
    covariance: np.ndarray
    covariance_apriori: np.ndarray
    correlation: np.ndarray
    residual_us: np.ndarray
    used: np.ndarray
    rejected_rows: np.ndarray
    rms_residual_us: float
    n_used: int
    n_pulses: int
    variance_factor: float
    iterations: int
    converged: bool
    termination: str
    rank: dict
    warnings: list
    identified: list
    set_terms: list = field(default_factory=list)
    sigma_us: float = 30.0
    rejected: list = field(default_factory=list)   # [{row, set, source, slit, residual_us}]
    # per row, natural units (s for time rows, cosine for amplitude rows) and kind (KIND_NAMES)
    residual: np.ndarray | None = None
    kind: np.ndarray | None = None
    # {kind name: {"n_used", "rms", "unit", "sigma"}}; time kinds in ms, amplitudes in cosine units
    rms_by_kind: dict = field(default_factory=dict)


# ------------------------------------------------------------------ solver core
def _gauss_newton(ev: _Evaluator, x0, weights, max_iter, xtol, rcond, roundoff=1e-9):
    """Weighted GN with an LM safeguard. Returns (x, r, J, iterations, converged, reason).

    A step is accepted when the cost decreases, or when the decrease the
    linear model predicts is below ``roundoff`` x cost: the cost of ~1,000
    residuals is only known to ~1e-11 relative, flat within ~1e-4 sigma of
    the minimum, so near convergence the (gradient-based) Gauss-Newton step
    is trusted instead of the cost comparison. Converged when every step
    component is below ``xtol`` times that parameter's formal 1-sigma."""
    x = np.array(x0, dtype=float)
    r, J = ev.residuals_and_jacobian(x)
    cost = 0.5 * float(np.sum((weights * r) ** 2))
    lam = 0.0
    reason = "maximum iterations"
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        A = weights[:, None] * J
        b = weights * r
        D = np.linalg.norm(A, axis=0)
        D = np.where(D > 0, D, 1.0)
        U, s, Vt = np.linalg.svd(A / D, full_matrices=False)
        keep = s > rcond * s[0] if s.size else s.astype(bool)
        Utb = U.T @ b
        sig = np.sqrt(np.sum((Vt[keep].T / s[keep]) ** 2, axis=1)) / D  # formal 1-sigma, unit weights
        accepted = False
        for _ in range(12):
            filt = np.where(keep, s / (s ** 2 + lam * s[0] ** 2), 0.0)
            step_scaled = -(Vt.T @ (filt * Utb))
            delta = step_scaled / D
            # predicted reduction of the linearised cost
            lin = U.T @ b + s * (Vt @ step_scaled)
            predicted = 0.5 * float(Utb @ Utb - lin @ lin)
            x_new = x + delta
            r_new, J_new = ev.residuals_and_jacobian(x_new)
            cost_new = 0.5 * float(np.sum((weights * r_new) ** 2))
            if np.isfinite(cost_new) and (cost_new <= cost or predicted <= roundoff * cost):
                accepted = True
                break
            lam = max(lam * 10.0, 1e-8)
        small = bool(np.all(np.abs(delta) <= xtol * np.where(sig > 0, sig, np.inf))) if delta.size else True
        if not accepted:
            converged = small
            reason = "steps below tolerance" if small else "step rejected (cost does not decrease)"
            break
        x, r, J, cost = x_new, r_new, J_new, cost_new
        lam = lam / 10.0 if lam > 1e-8 else 0.0
        if small:
            converged, reason = True, f"steps below {xtol:g} sigma"
            break
    return x, r, J, it, converged, reason


def _truncation_variance(k_sigma: float) -> float:
    """Variance of a unit normal truncated to |z| < k_sigma:
    1 - 2 k phi(k) / (2 Phi(k) - 1) (the ``scipy.stats.truncnorm(-k, k).var()``)."""
    from scipy.stats import norm

    k = float(k_sigma)
    if k > 12.0:
        return 1.0
    return 1.0 - 2.0 * k * float(norm.pdf(k)) / (2.0 * float(norm.cdf(k)) - 1.0)


def _variance_factor(r_w: np.ndarray, dof: int, threshold_w: float | None) -> float:
    """Post-fit variance factor of unit-weight residuals.

    Without rejection: sum r^2 / dof. When rows beyond ``threshold_w``
    (unit-weight) were rejected, the kept residuals follow a normal of
    variance v truncated at that threshold, whose variance is
    v c(threshold / sqrt(v)): solve ``v c(T/sqrt v) = sum r^2 / dof`` for v
    (brentq; the left side increases from 0 to T^2/3)."""
    if dof <= 0:
        return float("nan")
    s2 = float(np.sum(r_w ** 2)) / dof
    if threshold_w is None or not np.isfinite(threshold_w):
        return s2
    T2 = float(threshold_w) ** 2
    if s2 >= T2 / 3.0 * (1.0 - 1e-9):
        return s2
    from scipy.optimize import brentq

    h = lambda v: v * _truncation_variance(math.sqrt(T2 / v)) - s2  # noqa: E731
    hi = s2
    while h(hi) < 0:
        hi *= 2.0
    return float(brentq(h, s2 * 0.999999, hi, xtol=1e-14 * s2, rtol=1e-12))


def solve(observations: Observations, params0: Mapping, free: Sequence[str], model=FixedAxis,
          sigma_us: float = 30.0, reject_k: float | None = 2.0, reject_passes: int = 1,
          max_iter: int = MAX_ITERATIONS, joint: bool = False, xtol: float = XTOL_SIGMA, rcond: float = RCOND,
          newton_steps: int = 1) -> BatchSolution:
    """Weighted batch least squares of the ``free`` parameters on identified transits.

    ``params0``: starting (and fixed) values of every parameter of ``model``
    (degrees, seconds; azimuth terms referred to the tape epoch). ``free``:
    any subset of :func:`model_parameters`. ``sigma_us``: a-priori timing
    sigma of one transit. ``reject_k``: reject ``|r| > reject_k * RMS`` and
    re-solve (None: no rejection). ``joint``: per-set azimuth terms with
    shared axis/slit terms.
    """
    obs = observations
    if len(obs) == 0:
        raise ValueError("no observations to solve")
    problem = _Problem(model, obs, params0, free, joint)
    sigma_s = float(sigma_us) * 1e-6
    per_row = obs.sigma is not None
    row_sigma = obs.sigma if per_row else np.full(len(obs), sigma_s)
    if not is_slit_model(model) and not per_row:
        raise ValueError(f"model {model.name}: sun/earth rows need Observations.sigma (s or cosine units per row)")
    x = problem.x0()
    used = np.ones(len(obs), dtype=bool)
    threshold = None
    total_iter = 0
    passes = 0
    slit = is_slit_model(model)
    full_ev = None if slit else _Evaluator(problem, obs, newton_steps)
    while True:
        if slit:
            sub = obs.select(used)
            sub_problem = problem if used.all() else _subproblem(problem, obs, used)
            ev = _Evaluator(sub_problem, sub, newton_steps)
            w = np.full(len(sub), 1.0 / sigma_s) if not per_row else 1.0 / row_sigma[used]
            x, r_used, J, it, converged, reason = _gauss_newton(ev, x, w, max_iter, xtol, rcond)
            full_ev = _Evaluator(problem, obs, newton_steps)
            r_all = full_ev.residuals_and_jacobian(x)[0]  # same compiled kernel as the iterations
        else:
            # rejected rows keep their place with zero weight: the row buckets of the compiled
            # kernels do not change between rejection passes
            w_all = np.where(used, 1.0 / row_sigma, 0.0)
            x, r_all, J_all, it, converged, reason = _gauss_newton(full_ev, x, w_all, max_iter, xtol, rcond)
            J, w = J_all[used], w_all[used]
        total_iter += it
        if reject_k is None or passes >= reject_passes:
            break
        z = r_all / row_sigma if per_row else r_all     # mixed units: reject on residual / sigma
        rms = float(np.sqrt(np.mean(z[used] ** 2)))
        new_used = used & (np.abs(z) <= reject_k * rms)
        passes += 1
        if new_used.sum() == used.sum():
            break
        threshold = reject_k * rms
        used = new_used
    threshold_w = None if threshold is None else (threshold if per_row else threshold / sigma_s)
    return _finish(problem, obs, x, r_all, used, J, w, row_sigma, threshold_w, total_iter, converged, reason,
                   rcond, sigma_us)


def _subproblem(problem: _Problem, obs: Observations, used: np.ndarray) -> _Problem:
    """The same layout (groups, reference times) restricted to the used rows."""
    sub = _Problem.__new__(_Problem)
    sub.__dict__.update(problem.__dict__)
    sub.group_of_row = problem.group_of_row[used]
    return sub


def _finish(problem, obs, x, r_all, used, J, w, row_sigma, threshold_w, iterations, converged, reason, rcond,
            sigma_us):
    A = w[:, None] * J
    D = np.linalg.norm(A, axis=0)
    zero_cols = D == 0
    D = np.where(zero_cols, 1.0, D)
    U, s, Vt = np.linalg.svd(A / D, full_matrices=False)
    keep = s > rcond * s[0] if s.size else np.zeros(0, bool)
    rank = int(keep.sum())
    cond = float(s[0] / s[-1]) if s.size and s[-1] > 0 else float("inf")
    Vk = Vt[keep].T / s[keep]
    cov_internal = (Vk @ Vk.T) / np.outer(D, D)
    T = problem.epoch_transform()
    cov_apriori = T @ cov_internal @ T.T
    n_used = int(used.sum())
    dof = n_used - rank
    r_w = r_all[used] / row_sigma[used]
    vf = _variance_factor(r_w, dof, threshold_w)
    cov = cov_apriori * vf
    warnings_out = []
    null = []
    undetermined = set()
    for i in np.flatnonzero(~keep):
        v = Vt[i]
        comp = {problem.labels[j]: round(float(v[j]), 4) for j in np.argsort(-np.abs(v)) if abs(v[j]) > 0.05}
        null.append(comp)
        undetermined.update(comp)
    deficient = rank < problem.n_free
    if deficient:
        warnings_out.append(
            f"rank deficient: {problem.n_free - rank} combination(s) of the free parameters are not determined by "
            f"these transits (condition number {cond:.3g}); left at their starting values: "
            + "; ".join(_combination(comp) for comp in null))
    elif cond > ILL_CONDITIONED:
        v = Vt[-1]
        comp = {problem.labels[j]: round(float(v[j]), 4) for j in np.argsort(-np.abs(v)) if abs(v[j]) > 0.05}
        warnings_out.append(f"ill conditioned (condition number {cond:.3g}); weakest combination: "
                            + _combination(comp))
    if not converged:
        warnings_out.append(f"not converged after {iterations} iterations ({reason})")
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    sd_ap = np.sqrt(np.clip(np.diag(cov_apriori), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    if deficient:
        # the covariance of the determined subspace is a pseudo-inverse: parameters touching a null
        # direction have no meaningful sigma
        bad = np.array([lab in undetermined for lab in problem.labels])
        sd = np.where(bad, np.nan, sd)
        sd_ap = np.where(bad, np.nan, sd_ap)
    group0 = 0
    params = problem.epoch_parameters(x, group0)
    sigma, sigma_ap = {}, {}
    for i, lab in enumerate(problem.labels):
        key = lab.split("[")[0]
        if "[" in lab and not lab.endswith(f"[set {int(problem.group_ids[group0])}]"):
            continue
        sigma[key] = None if not np.isfinite(sd[i]) else float(sd[i])
        sigma_ap[key] = None if not np.isfinite(sd_ap[i]) else float(sd_ap[i])
    set_terms = []
    if problem.n_groups > 1:
        for gi, sid in enumerate(problem.group_ids):
            pg = problem.epoch_parameters(x, gi)
            entry = {"set": int(sid), "t_ref_s": float(problem.t_ref[gi]), "n_used": int(used[problem.group_of_row == gi].sum())}
            for k in chain_keys(problem.model):
                entry[k] = pg[k]
                if k in problem.chain_free:
                    c = problem.column_of(gi, k)
                    entry[f"sigma_{k}"] = None if not np.isfinite(sd[c]) else float(sd[c])
            set_terms.append(entry)
    if "s0_deg" in params:
        params["s0_deg"] = params["s0_deg"] % 360.0
        for e in set_terms:
            e["s0_deg"] = e["s0_deg"] % 360.0
    slit_rows = is_slit_model(problem.model)
    time_rows = np.isin(obs.kind, TIME_KINDS)
    rms_by_kind = {}
    if slit_rows:
        used_sources = {}
        for name, sl, u in zip(obs.source, obs.slit, used):
            if u:
                used_sources[(name, int(sl))] = used_sources.get((name, int(sl)), 0) + 1
        identified = [{"source": s, "slit": sl, "n": n} for (s, sl), n in sorted(used_sources.items(), key=lambda kv: (-kv[1], kv[0]))]
    else:
        identified = []
        for code, name in KIND_NAMES.items():
            rows_k = (obs.kind == code)
            if not rows_k.any():
                continue
            uk = rows_k & used
            is_time = code in TIME_KINDS
            scale = 1e3 if is_time else 1.0
            rms_by_kind[name] = {"n": int(rows_k.sum()), "n_used": int(uk.sum()),
                                 "rms": float(np.sqrt(np.mean(r_all[uk] ** 2)) * scale) if uk.any() else None,
                                 "sigma": float(np.sqrt(np.mean(row_sigma[rows_k] ** 2)) * scale),
                                 "unit": "ms" if is_time else "cosine"}
            if code != KIND_SUN_AMPLITUDE:
                identified.append({"source": {KIND_SUN_TIME: "Sun", KIND_EARTH_HORIZON: "Earth horizon",
                                              KIND_EARTH_TERMINATOR: "Earth terminator"}.get(code, name),
                                   "slit": 0, "n": int(uk.sum())})
    residual_us = np.where(time_rows, r_all * 1e6, np.nan)
    rms_time = float(np.sqrt(np.mean(r_all[used & time_rows] ** 2)) * 1e6) if (used & time_rows).any() else float("nan")
    rank_info = {"rank": rank, "n_free": problem.n_free, "deficient": bool(deficient), "condition_number": cond,
                 "rcond": rcond, "singular_values": [float(v) for v in s], "null_space": null}
    return BatchSolution(
        model=problem.model.name, frame=obs.frame, free=problem.free, labels=list(problem.labels),
        parameters=params, sigma=sigma, sigma_apriori=sigma_ap, covariance=cov, covariance_apriori=cov_apriori,
        correlation=corr, residual_us=residual_us, used=used, rejected_rows=obs.row[~used],
        rms_residual_us=rms_time, n_used=n_used, n_pulses=int(obs.n_pulses),
        variance_factor=float(vf), iterations=int(iterations), converged=bool(converged), termination=reason,
        rank=rank_info, warnings=warnings_out, identified=identified, set_terms=set_terms, sigma_us=float(sigma_us),
        rejected=[{"row": int(obs.row[i]), "set": int(obs.set_id[i]), "source": obs.source[i], "slit": int(obs.slit[i]),
                   "residual_us": float(r_all[i] * 1e6)} if slit_rows else
                  {"row": int(obs.row[i]), "set": int(obs.set_id[i]), "source": obs.source[i],
                   "kind": KIND_NAMES[int(obs.kind[i])], "residual": float(r_all[i]),
                   "residual_sigma": float(r_all[i] / row_sigma[i])} for i in np.flatnonzero(~used)],
        residual=r_all, kind=obs.kind.copy(), rms_by_kind=rms_by_kind)


def solve_per_set(observations: Observations, params0: Mapping, free: Sequence[str], **kwargs) -> dict:
    """:func:`solve` on each data set alone: ``{set number: BatchSolution}``."""
    out = {}
    for sid in observations.sets():
        out[sid] = solve(observations.select(observations.set_id == sid), params0, free, **kwargs)
    return out


# ------------------------------------------------------------------ helpers for tests and peers
def residuals_and_jacobian(observations: Observations, params: Mapping, free: Sequence[str], model=FixedAxis,
                           newton_steps: int = 1):
    """``(r_s (N,), J (N, n_free), labels)`` at ``params`` with azimuth terms about
    the tape epoch (no reference-time shift): the function the solver
    minimises, for finite-difference checks and peer solvers."""
    problem = _Problem(model, observations, params, free, joint=False)
    problem.t_ref = np.zeros(problem.n_groups)
    problem.chain_values = np.array([[float(problem.params0[k]) for k in chain_keys(model)]])
    ev = _Evaluator(problem, observations, newton_steps)
    r, J = ev.residuals_and_jacobian(problem.x0())
    return r, J, list(problem.labels)


def residual_function(observations: Observations, params: Mapping, free: Sequence[str], model=FixedAxis,
                      newton_steps: int = 1):
    """``(fun(x), jac(x), x0, labels)`` over the free vector (epoch-referred
    azimuth terms), e.g. for ``scipy.optimize.least_squares``. Residuals in s."""
    problem = _Problem(model, observations, params, free, joint=False)
    problem.t_ref = np.zeros(problem.n_groups)
    problem.chain_values = np.array([[float(problem.params0[k]) for k in chain_keys(model)]])
    ev = _Evaluator(problem, observations, newton_steps)
    return ev.residuals, (lambda x: ev.residuals_and_jacobian(x)[1]), problem.x0(), list(problem.labels)


def cramer_rao(observations: Observations, params: Mapping, free: Sequence[str], model=FixedAxis,
               sigma_us: float = 30.0) -> tuple[dict, np.ndarray, list]:
    """Cramer-Rao bound of the free parameters at the truth ``params``:
    ``sigma^2 (J^T J)^-1`` for Gaussian timing noise of ``sigma_us``.
    Returns ``({name: 1-sigma}, covariance, labels)``."""
    _, J, labels = residuals_and_jacobian(observations, params, free, model)
    A = J / (sigma_us * 1e-6) if observations.sigma is None else J / observations.sigma[:, None]
    cov = np.linalg.inv(A.T @ A)
    return {k: float(np.sqrt(cov[i, i])) for i, k in enumerate(labels)}, cov, labels


def format_summary(sol: BatchSolution, title: str = "batch solution") -> str:
    """Human summary: parameters with 1-sigma in arcsec (rates arcsec/s^n), RMS, stars, rejections."""
    lines = [f"{title}: model {sol.model}, frame {sol.frame}, {sol.iterations} iterations, "
             f"{'converged' if sol.converged else 'NOT converged'} ({sol.termination})"]
    for k, v in sol.parameters.items():
        if k in sol.free:
            s = sol.sigma.get(k)
            s_txt = "undetermined" if s is None else f"+- {s * 3600:.3f} arcsec" + _unit_suffix(k)
            if k in ("s0_deg", "psi0_deg", "phi0_deg") and s is not None and "sdot_deg_s" in sol.parameters:
                s_txt += f" ({s / sol.parameters.get('sdot_deg_s', 636.9) * 1e6:.1f} us)"
            lines.append(f"  {k:14s} {v:16.8f}  {s_txt}")
        else:
            lines.append(f"  {k:14s} {v:16.8f}  (fixed)")
    if sol.rms_by_kind:
        for name, e in sol.rms_by_kind.items():
            rms_txt = "-" if e["rms"] is None else f"{e['rms']:.4g}"
            lines.append(f"  {name:16s} RMS {rms_txt} {e['unit']} (a priori {e['sigma']:.4g} {e['unit']}); "
                         f"{e['n_used']} used of {e['n']}")
        lines.append(f"  variance factor {sol.variance_factor:.3f}; {sol.n_used} observations used")
    else:
        lines.append(f"  RMS residual {sol.rms_residual_us:.1f} us (a priori {sol.sigma_us:.1f} us, variance factor "
                     f"{sol.variance_factor:.3f}); {sol.n_used} transits used of {sol.n_pulses} pulses")
    stars = sorted({d["source"] for d in sol.identified})
    if sol.rms_by_kind:
        lines.append("  " + ", ".join(f"{d['source']}: {d['n']}" for d in sol.identified))
    else:
        lines.append(f"  sources used ({len(stars)}): {', '.join(stars)}")
    lines.append(f"  rejected {'observations' if sol.rms_by_kind else 'transits'}: {len(sol.rejected_rows)}"
                 + (f" (tape rows {', '.join(str(int(r)) for r in sol.rejected_rows[:12])}"
                    + (" ..." if len(sol.rejected_rows) > 12 else "") + ")" if len(sol.rejected_rows) else ""))
    for w in sol.warnings:
        lines.append(f"  WARNING: {w}")
    return "\n".join(lines)


def _combination(comp: dict) -> str:
    return " ".join(f"{c:+.3f} {k}" for k, c in comp.items())


def _unit_suffix(key: str) -> str:
    if key.endswith("_deg_s"):
        return "/s"
    if key.endswith("_deg_s2"):
        return "/s^2"
    if key.endswith("_deg_s3"):
        return "/s^3"
    return ""
