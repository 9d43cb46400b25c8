"""Moore's observations from a sun/earth tape, and the Appendix IV solution (seed 000).

A ``spintrack-tape/1`` of Explorer XI carries ``sun`` rows (the solar
transit time and the spike's raw ``amplitude``) and ``earth_in`` /
``earth_out`` rows (the edges of the earth-sensor pulse). Appendix IV,
"Observations": each spike gives two independent data, the time of solar
transit and the amplitude ("it is essential to recognize these data as
independent and to treat them separately"); each edge is a "time of
horizon crossing" -- or of a terminator crossing, which Moore does not
model; here the earth edge is assigned to one of the two channels of
:func:`spintrack.models.sensors.earth_sensor.earth_constraint`.

Geometry per row ("Examination": "the time is also used to determine the
direction of the center of the earth, or the direction of the sun"):

* the Sun: DE421 (skyfield, offline) apparent geocentric position on a
  600 s grid, interpolated linearly (error < 1e-8 rad) and seen from the
  spacecraft (parallax, ~10 arcsec);
* the spacecraft -> Earth vector in Earth radii from the ``[orbit]``
  elements (:func:`spintrack.models.explorer_orbit.earth_vector_er`, Appendix I).

Horizon or terminator: first decided at the starting attitude, then again
at each converged solution, until the decision no longer changes
(:func:`classify_earth_edges`): a horizon reading is valid when the limb
point the field touches is sunlit, a terminator reading when the field
overlaps the disk; among the valid channels the smaller time residual
wins.

Initial approximation (Appendix IV, "Input": "an initial approximation
must be obtained by the direct solutions described in Appendices II and
III"): the spin rate from the spike spacing, the axis from
:func:`spintrack.filters.explorer.moore_direct.solve_rotations` over rotations spread over
the first part of the tape, the azimuth origin from the first spike
(:func:`initial_approximation`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spintrack.filters.estimation import batch, batch_problem, observations, parameters, residual_kernels
from spintrack.models.errors import InputError
from spintrack.models.attitude_explorer import ExplorerSpin, flat_if_possible

SUN_GRID_S = 600.0
DIRECT_WINDOW_S = 14400.0       # rotations for the direct solution: the first 4 h (2.5 orbits: the false reflection moves with the Earth; 10 deg/day precession moves the axis 1.7 deg, inside the 2 deg match)
DIRECT_MAX_ROTATIONS = 40
MAX_ALTERNATIVES = 3            # rival axes of the direct solution tried by a base least-squares fit
MAX_CLASSIFICATION_PASSES = 6
# rejection in the classification passes
ROBUST_K = 3.0
ROBUST_PASSES = 6
RIVAL_KEEP = 1.5                # _best_start: starts within this factor of the lowest cost after one step get a second
# Convergence: steps below 1e-3 sigma. The terminator residual (a maximum over a 64-point circle refined
# by a parabola) is only piecewise smooth at the ~1 us level, 2e-4 of a 5 ms edge sigma; batch's 1e-8
# sigma (made for ATS-III's smooth slit residuals) is not reachable.
XTOL_SUN_EARTH = 1e-3


@dataclass
class SunEarthTape:
    """The usable rows of a sun/earth tape with their geometry (S1 = ``frame``)."""

    epoch: str
    frame: str
    t_sun: np.ndarray               # (Ns,) s after the epoch
    amplitude: np.ndarray           # (Ns,) raw units, NaN where absent
    sun_at_spike: np.ndarray        # (Ns, 3)
    row_sun: np.ndarray             # tape rows of the spikes
    t_earth: np.ndarray             # (Ne,)
    earth_kind: np.ndarray          # "earth_in" / "earth_out"
    earth_vector: np.ndarray        # (Ne, 3) spacecraft -> Earth, Earth radii
    sun_at_edge: np.ndarray         # (Ne, 3)
    row_earth: np.ndarray
    set_sun: np.ndarray
    set_earth: np.ndarray
    n_rows: int
    skipped: dict = field(default_factory=dict)


def _rotation_for(config, epoch):
    if config.frame != "mean-of-date":
        return None
    from spintrack.models.ephemeris import mean_of_date_rotation
    from spintrack.models.timescales import time_from_utc

    return np.asarray(mean_of_date_rotation(time_from_utc(epoch)))


def sun_units(epoch: str, t_s, orbit, rotation=None) -> np.ndarray:
    """(N, 3) apparent Sun direction from the spacecraft at ``t_s`` (s after ``epoch``).

    DE421 geocentric apparent Sun every :data:`SUN_GRID_S` seconds,
    linear interpolation of its position vector, minus the spacecraft's
    GCRS position (:func:`spintrack.models.explorer_orbit.position_km`)."""
    from spintrack.models import ephemeris as eph
    from spintrack.models.explorer_orbit import position_km
    from spintrack.models.timescales import time_from_utc

    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    if t.size == 0:
        return np.zeros((0, 3))
    lo, hi = float(t.min()), float(t.max())
    grid = np.arange(lo - SUN_GRID_S, hi + 2 * SUN_GRID_S, SUN_GRID_S)
    unit, dist = eph.apparent_body("sun", time_from_utc(epoch, grid))
    vec = np.atleast_2d(unit) * np.asarray(dist).reshape(-1, 1)
    sun_km = np.stack([np.interp(t, grid, vec[:, i]) for i in range(3)], axis=-1)
    rel = sun_km - position_km(orbit, t)
    out = rel / np.linalg.norm(rel, axis=-1, keepdims=True)
    if rotation is not None:
        out = out @ np.asarray(rotation).T
    return out


def read_sun_earth_tape(tape, config) -> SunEarthTape:
    """Geometry of every ``sun`` / ``earth_in`` / ``earth_out`` row (others are counted in ``skipped``)."""
    from spintrack.models.explorer_orbit import earth_vector_er

    if config.sensor.type != "sun-earth":
        raise InputError(config.path, None, "a sun/earth solution needs [sensor] type = \"sun-earth\"")
    orbit = (config.orbit if config.orbit is not None else _default_orbit()).orbit()
    kind = np.asarray(tape.kind)
    is_sun = kind == "sun"
    is_earth = (kind == "earth_in") | (kind == "earth_out")
    skipped = {}
    for k in np.unique(kind[~(is_sun | is_earth)]):
        skipped[str(k)] = int(np.sum(kind == k))
    if not is_sun.any():
        raise InputError(getattr(tape, "path", "<tape>"), None, "no sun rows on the tape")
    rot = _rotation_for(config, tape.epoch)
    t_all = np.asarray(tape.t, dtype=float)
    need = is_sun | is_earth
    sun_all = np.zeros((len(tape), 3))
    sun_all[need] = sun_units(tape.epoch, t_all[need], orbit, rot)
    d = earth_vector_er(orbit, t_all[is_earth]) if is_earth.any() else np.zeros((0, 3))
    if rot is not None and d.size:
        d = d @ rot.T
    return SunEarthTape(
        epoch=tape.epoch, frame=config.frame, t_sun=t_all[is_sun], amplitude=np.asarray(tape.amplitude)[is_sun],
        sun_at_spike=sun_all[is_sun], row_sun=np.flatnonzero(is_sun), t_earth=t_all[is_earth],
        earth_kind=kind[is_earth].astype(str), earth_vector=d, sun_at_edge=sun_all[is_earth],
        row_earth=np.flatnonzero(is_earth), set_sun=np.asarray(tape.set_id)[is_sun],
        set_earth=np.asarray(tape.set_id)[is_earth], n_rows=len(tape), skipped=skipped)


def _default_orbit():
    from spintrack.filters.io.config import OrbitConfig

    return OrbitConfig()


def sensor_parameters(config) -> dict:
    """The sun calibration and earth field radius of the configuration (problem parameters)."""
    s = config.sensor
    return {"sun_gain": s.sun_gain, "sun_gain_drift_per_day": s.sun_gain_drift_per_day,
            "sun_cal_exponent": s.sun_cal_exponent, "earth_field_radius_deg": s.earth_field_radius_deg}


def build_observations(data: SunEarthTape, config, earth_channels=None, use_amplitudes: bool = True):
    """:class:`spintrack.filters.estimation.observations.Observations` for Appendix IV: per spike a sun-time row
    (sigma ``sun_sigma_ms``) and, if the amplitude is present, an amplitude row
    (sigma in cosine units ``amplitude_sigma`` x the cosine the amplitude reads with the configured
    calibration, floored at 0.05: the amplitude's error is relative, "a few percent"); per edge a
    horizon or terminator row (``earth_channels``: 0/1 per edge, default all horizon; sigma
    ``earth_sigma_ms``, ``terminator_sigma_ms`` on the terminator)."""
    from spintrack.models.sensors.earth_sensor import TERMINATOR

    s = config.sensor
    ns, ne = data.t_sun.size, data.t_earth.size
    ch = np.zeros(ne, dtype=np.int64) if earth_channels is None else np.asarray(earth_channels, dtype=np.int64)
    amp_ok = np.isfinite(data.amplitude) & use_amplitudes
    ia = np.flatnonzero(amp_ok)
    t = np.concatenate([data.t_sun, data.t_sun[ia], data.t_earth])
    vec = np.concatenate([data.sun_at_spike, data.sun_at_spike[ia], data.earth_vector])
    kind = np.concatenate([np.full(ns, observations.KIND_SUN_TIME),
                           np.full(ia.size, observations.KIND_SUN_AMPLITUDE),
                           np.where(ch == TERMINATOR, observations.KIND_EARTH_TERMINATOR,
                                    observations.KIND_EARTH_HORIZON)])
    gain = s.sun_gain * (1.0 + s.sun_gain_drift_per_day * data.t_sun[ia] / 86400.0)
    cos_read = np.clip(data.amplitude[ia] / gain, 0.05, None) ** (1.0 / s.sun_cal_exponent)
    sigma = np.concatenate([np.full(ns, s.sun_sigma_ms * 1e-3), s.amplitude_sigma * cos_read,
                            np.where(ch == TERMINATOR, s.terminator_sigma_ms, s.earth_sigma_ms) * 1e-3])
    target = np.concatenate([np.zeros(ns), data.amplitude[ia], np.zeros(ne)])
    extra = np.concatenate([np.zeros((ns + ia.size, 3)), data.sun_at_edge])
    rows = np.concatenate([data.row_sun, data.row_sun[ia], data.row_earth])
    sets = np.concatenate([data.set_sun, data.set_sun[ia], data.set_earth])
    source = ["Sun"] * (ns + ia.size) + [("Earth terminator" if c == TERMINATOR else "Earth horizon") for c in ch]
    order = np.argsort(t, kind="stable")
    return observations.Observations(t=t[order], directions=vec[order], slit=np.zeros(t.size, dtype=np.int64),
                                     set_id=sets[order], source=[source[i] for i in order], row=rows[order],
                                     target=target[order], frame=data.frame, n_pulses=data.n_rows,
                                     skipped=dict(data.skipped),
                                     kind=kind[order], sigma=sigma[order], extra=extra[order])


def earth_channel_residuals(params, data: SunEarthTape, model=ExplorerSpin) -> np.ndarray:
    """(Ne, 2) time residuals (s, observed - computed) of every edge in the horizon
    and terminator channels at ``params`` (the solver's own kernels)."""
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.sensors.base import bucket_size, pad_rows

    n = data.t_earth.size
    out = np.zeros((n, 2))
    if n == 0:
        return out
    names = parameters.model_parameters(model)
    defaults = parameters.model_defaults(model)
    shared = {k: jnp.asarray(float(params.get(k, defaults.get(k, 0.0)))) for k in names}
    size = bucket_size(n, steps=batch_problem.SUN_EARTH_BUCKET_STEPS)
    rows = tuple(jnp.asarray(pad_rows(a, size)) for a in (data.t_earth, data.earth_vector, np.zeros(n),
                                                            data.sun_at_edge))
    kernel_model = flat_if_possible(model, {**defaults, **params})
    for col, kind in enumerate((observations.KIND_EARTH_HORIZON, observations.KIND_EARTH_TERMINATOR)):
        f, _ = residual_kernels._kernels_sun_earth(kernel_model, kind, 1)
        out[:, col] = np.asarray(f(shared, {}, {}, *rows))[:n]
    return out


def _valid_channels(params, data: SunEarthTape, model=ExplorerSpin):
    """(horizon_ok, terminator_ok) per edge at the observed times.

    Horizon: the limb point the field touches first (the field-edge point
    nearest the Earth's centre, its tangent point X = -d + D (u . e) u) is
    lit, X . S > 0 (as :func:`spintrack.models.sensors.earth_sensor.limb_contact_sunlit`,
    with a Sun per row). Terminator: the field overlaps the disk,
    o . e > cos(rho + alpha)."""
    p = {**parameters.model_defaults(model), **{k: float(v) for k, v in params.items()}}
    from spintrack.models.jaxconfig import jnp

    t = data.t_earth
    o = np.asarray(model.matrix({k: jnp.asarray(v) for k, v in p.items()}, t))[:, 0, :]
    d = data.earth_vector
    D = np.linalg.norm(d, axis=-1, keepdims=True)
    e = d / D
    w = e - np.sum(e * o, axis=-1, keepdims=True) * o
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    a = np.radians(p["earth_field_radius_deg"])
    u = np.cos(a) * o + np.sin(a) * w
    X = -d + D * np.sum(u * e, axis=-1, keepdims=True) * u
    horizon_ok = np.sum(X * data.sun_at_edge, axis=-1) > 0.0
    rho = np.arcsin(1.0 / D[:, 0])
    terminator_ok = np.sum(o * e, axis=-1) > np.cos(rho + a)
    return horizon_ok, terminator_ok


def classify_earth_edges(params, data: SunEarthTape, model=ExplorerSpin):
    """Horizon (0) or terminator (1) per edge (Appendix IV's horizon-vs-terminator question).

    Among the channels valid at ``params`` (:func:`_valid_channels`) the one
    with the smaller |time residual|; an edge valid in neither takes the
    smaller residual. Returns ``(channel, residuals_s (Ne, 2))``."""
    r = earth_channel_residuals(params, data, model)
    if r.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), r
    h_ok, t_ok = _valid_channels(params, data, model)
    cost = np.abs(r)
    cost = np.where(~np.isfinite(cost), np.inf, cost)
    valid = np.stack([h_ok, t_ok], axis=-1)
    penal = np.where(valid, cost, np.inf)
    none = ~valid.any(axis=1)
    penal[none] = cost[none]
    return np.argmin(penal, axis=1).astype(np.int64), r


# ------------------------------------------------------------------ initial approximation
def spin_rate_from_spikes(t_sun) -> float:
    """Spin rate (deg/s) from the spike spacing: the median spacing gives the period,
    then the number of turns over the whole span refines it."""
    t = np.sort(np.asarray(t_sun, dtype=float))
    if t.size < 2:
        raise ValueError("need two sun spikes for the spin rate")
    dt = np.diff(t)
    period = float(np.median(dt[dt > 1e-3]))
    one = dt[np.abs(dt - period) < 0.25 * period]
    period = float(np.mean(one)) if one.size else period
    turns = np.round((t - t[0]) / period)
    if t[-1] > t[0] and turns[-1] >= 1:
        # least-squares slope of spike time on turn number
        A = np.vstack([turns, np.ones_like(turns)]).T
        period = float(np.linalg.lstsq(A, t, rcond=None)[0][0])
    return 360.0 / period


@dataclass
class InitialApproximation:
    params: dict
    axis: np.ndarray
    direct: object          # spintrack.filters.explorer.moore_direct.MultiRotationSolution
    n_rotations: int
    spin_rate_deg_s: float
    alternatives: list = field(default_factory=list)   # starting params of the rival axes, by support


def _start_params(axis, rate, data, config):
    from spintrack.models.frames import H_matrix, xi_from_axis

    xi1, xi2 = (float(v) for v in xi_from_axis(np.asarray(axis, dtype=float)))
    # s0: at the first spike the Sun is in the fan, at the telescope's azimuth in the spin frame
    u = np.asarray(H_matrix(xi1, xi2)) @ data.sun_at_spike[0]
    az = float(np.degrees(np.arctan2(u[1], u[0])))
    params = dict(ExplorerSpin.defaults)
    params.update(xi1_deg=xi1, xi2_deg=xi2, s0_deg=(az - rate * float(data.t_sun[0])) % 360.0, sdot_deg_s=rate)
    params.update(sensor_parameters(config))
    return params


def initial_approximation(data: SunEarthTape, config, window_s: float = DIRECT_WINDOW_S,
                          max_rotations: int = DIRECT_MAX_ROTATIONS) -> InitialApproximation:
    """Appendix III direct solution over rotations spread over the first ``window_s``
    seconds -> xi1, xi2; spin rate from the spikes; s0 from the first spike
    (module docstring). Precession, nutation and roll start at zero."""
    from spintrack.filters.explorer.moore_direct import rotation_data_from_events, solve_rotations
    from spintrack.models.frames import H_matrix, xi_from_axis
    from spintrack.models.jaxconfig import jnp
    from spintrack.models.sensors.sun_sensor import cos_from_amplitude

    rate = spin_rate_from_spikes(data.t_sun)
    cal = {k: jnp.asarray(v) for k, v in sensor_parameters(config).items()}
    t0 = float(min(data.t_sun.min(), data.t_earth.min() if data.t_earth.size else np.inf))
    sel_s = np.isfinite(data.amplitude) & (data.t_sun <= t0 + window_s)
    sel_e = data.t_earth <= t0 + window_s + 360.0 / rate
    te = data.t_earth[sel_e]
    de = data.earth_vector[sel_e]
    ts, ss = data.t_sun, data.sun_at_spike

    def sun_at(t):
        i = int(np.argmin(np.abs(ts - t)))
        return ss[i]

    def earth_at(t):
        return np.array([np.interp(t, te, de[:, i]) for i in range(3)])

    # the calibration's inverse of every spike in one call (per spike, eager jax costs ~1 ms each)
    t_spk, a_spk = data.t_sun[sel_s], data.amplitude[sel_s]
    k_spk = dict(zip(t_spk.tolist(), np.asarray(cos_from_amplitude(cal, t_spk, a_spk)).tolist()))
    rots = rotation_data_from_events(
        {"t": t_spk, "amplitude": a_spk},
        {"t": te, "kind": data.earth_kind[sel_e]}, rate, sun_at, earth_at,
        lambda t, A: k_spk[float(t)],
        field_radius_deg=config.sensor.earth_field_radius_deg)
    if not rots:
        raise InputError("<tape>", None, "no rotation with a sun spike followed by a complete earth pulse: "
                                         "no direct solution (Appendix III) for the initial approximation")
    if len(rots) > max_rotations:
        rots = [rots[i] for i in np.unique(np.linspace(0, len(rots) - 1, max_rotations).round().astype(int))]
    ms = solve_rotations(rots)
    axis = np.asarray(ms.axis, dtype=float)
    params = _start_params(axis, rate, data, config)
    # rivals: the other plausible axes of the rotations, clustered (2 deg), by the rotations supporting
    # them; the vote can prefer the false reflection when the geometry changed little over the window
    from spintrack.filters.explorer.moore_direct import plausible_axes
    from spintrack.models.frames import angular_separation_deg

    clusters = []
    for r in rots:
        for c in plausible_axes(r):
            for cl in clusters:
                if angular_separation_deg(cl[0], c) <= 2.0:
                    cl[1] += 1
                    break
            else:
                clusters.append([np.asarray(c, dtype=float), 1])
    clusters.sort(key=lambda cl: -cl[1])
    alternatives = [_start_params(c, rate, data, config) for c, n in clusters[:MAX_ALTERNATIVES]
                    if angular_separation_deg(c, axis) > 2.0]
    return InitialApproximation(params=params, axis=axis, direct=ms, n_rotations=len(rots), spin_rate_deg_s=rate,
                                alternatives=alternatives)


# ------------------------------------------------------------------ the solution
@dataclass
class SunEarthSolution:
    solution: object                 # spintrack.filters.estimation.batch.BatchSolution
    channels: np.ndarray             # final horizon (0) / terminator (1) per edge
    classification_passes: int
    changed_per_pass: list
    n_terminator: int
    n_horizon: int
    initial: dict
    observations: object             # the final estimation.observations.Observations
    stable: bool = True              # the final solution classifies every edge as used
    n_grazing: int = 0               # earth edges left out as grazing (drop_grazing_edges)
    n_ambiguous: int = 0             # earth edges left out as ambiguous (channel still changing)
    iterations: int = 0              # Gauss-Newton iterations of every fit (rival starts, passes, final)


def _robust_cost(sol, sigma) -> float:
    """Mean of min(z^2, 9) over every row: comparable between fits whatever their rejections and
    row counts (candidates classify the edges differently)."""
    z = sol.residual / np.where(sigma > 0, sigma, 1.0)
    return float(np.mean(np.minimum(z * z, 9.0)))


def _best_start(init, data, config, model, xtol, use_amplitudes, counter=None, **solve_kw) -> dict:
    """The direct solution's axis, or a rival of it when a base fit (axis, s0, sdot; sun and horizon
    rows, robust) from the rival explains the whole record better (seen: one seed in seven over
    6 h, where the first rotations voted for the reflection).

    A two-round tournament of Gauss-Newton steps, the same number for every start so that their
    robust costs compare: one step each; the starts within :data:`RIVAL_KEEP` times the lowest
    cost get a second; the lowest cost after it wins. From the right axis (~1 deg off) the steps
    converge quadratically, a false reflection crawls (34 steps seen) far above; the
    classification passes of :func:`solve_tape` go on from the winner."""
    if not init.alternatives:
        return init.params
    base = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]
    kw = dict(solve_kw, max_iter=1)

    def step(p0, obs):
        sol = batch.solve(obs, p0, base, model=model, reject_k=ROBUST_K, reject_passes=ROBUST_PASSES, xtol=xtol,
                          **kw)
        if counter is not None:
            counter.append(int(sol.iterations))
        return {**p0, **{k: sol.parameters[k] for k in base}}, _robust_cost(sol, np.asarray(obs.sigma))

    round1 = []
    for p0 in [init.params] + list(init.alternatives):
        channels, _ = classify_earth_edges(p0, data, model)
        obs = build_observations(data, config, channels, use_amplitudes)
        obs = obs.select(obs.kind != observations.KIND_EARTH_TERMINATOR)
        try:
            round1.append((*step(p0, obs), obs))
        except (ValueError, np.linalg.LinAlgError):
            continue
    if not round1:
        return init.params
    lowest = min(c for _, c, _ in round1)
    best, best_cost = init.params, None
    for p1, c1, obs in round1:
        if c1 > RIVAL_KEEP * lowest:
            continue
        try:
            p2, c2 = step(p1, obs)
        except (ValueError, np.linalg.LinAlgError):
            continue
        if best_cost is None or c2 < best_cost:
            best, best_cost = p2, c2
    return best


OPTIONAL_ATTITUDE_TERMS = ("nutation_deg", "nutation_phase_deg", "nutation_rate_deg_s", "roll_deg",
                           "roll_amplitude_deg", "roll_rate_deg_s", "roll_phase_deg")


def solve_tape(data: SunEarthTape, config, params0=None, free=None, reject_k: float | None = 2.0,
               max_passes: int = MAX_CLASSIFICATION_PASSES, use_amplitudes: bool = True,
               model=ExplorerSpin, xtol: float = XTOL_SUN_EARTH, **solve_kw) -> SunEarthSolution:
    """Appendix IV: iterative weighted least squares with the horizon/terminator decision.

    ``params0``: starting values (default :func:`initial_approximation`).
    Edges are classified at the start; then, until no edge changes (at most
    ``max_passes``): a robust solve (rejection beyond :data:`ROBUST_K` x the
    RMS of residual/sigma, repeated :data:`ROBUST_PASSES` times, so that an
    edge put in the wrong channel -- a residual of up to a second -- cannot
    pull the fit to a false minimum) and a re-classification at its
    solution. The final solve takes every row with the final channels and
    the caller's ``reject_k`` (None: no rejection)."""
    its = []                          # Gauss-Newton iterations of every fit below
    if params0 is None:
        init = initial_approximation(data, config)
        params0 = _best_start(init, data, config, model, xtol, use_amplitudes, counter=its, **solve_kw)
    params = {**parameters.model_defaults(model), **sensor_parameters(config), **dict(params0)}
    free = list(config.solve.free) if free is None else list(free)
    # the optional attitude terms (nutation, roll: "parameters the data can confirm or reject") join
    # only the final solve, from the converged base solution: free from the start, at the direct
    # solution's ~1 deg, a 1-deg roll walked the fit into a false minimum 100 deg away (chi2 320
    # against 205 at the truth)
    base_free = [k for k in free if k not in OPTIONAL_ATTITUDE_TERMS] or free
    channels, _ = classify_earth_edges(params, data, model)
    changed = []
    passes = 0
    flipped = np.zeros(channels.size, dtype=bool)
    for passes in range(1, max_passes + 1):
        obs = build_observations(data, config, channels, use_amplitudes)
        # the classification passes use the horizon edges only: the terminator residual is only piecewise
        # smooth (a maximum over the field's edge circle) and, near the limb-terminator junction, has
        # false local minima that hold the fit ~0.1 deg from the truth; horizon + sun rows have none
        obs = obs.select(obs.kind != observations.KIND_EARTH_TERMINATOR)
        # a later pass starts at the previous pass's robust solution: its outliers are rejected there
        # at once instead of pulling the first steps away and back
        sol = batch.solve(obs, params, base_free, model=model, reject_k=ROBUST_K, reject_passes=ROBUST_PASSES,
                          xtol=xtol, reject_at_start=passes > 1, **solve_kw)
        its.append(int(sol.iterations))
        params = dict(sol.parameters)
        new, _ = classify_earth_edges(params, data, model)
        n_changed = int(np.sum(new != channels))
        changed.append(n_changed)
        flipped = new != channels
        channels = new
        if n_changed == 0:
            break
    # edges still changing channel after the last pass swing between the two as the fit moves: both
    # channels explain them within the noise (near the limb-terminator junction), so they are left out
    ambiguous = flipped if changed and changed[-1] else np.zeros(channels.size, dtype=bool)
    obs = build_observations(data, config, channels, use_amplitudes)
    if ambiguous.any():
        obs = obs.select(~np.isin(obs.row, data.row_earth[ambiguous]))
    obs, n_grazing = drop_grazing_edges(obs, params, free, model)
    sol = batch.solve(obs, params, free, model=model, reject_k=reject_k, xtol=xtol, **solve_kw)
    its.append(int(sol.iterations))
    if n_grazing:
        sol.warnings.append(f"{n_grazing} grazing earth edge(s) left out (time ill-defined: the field's edge "
                            f"nearly tangent to the horizon or terminator)")
    if ambiguous.any():
        sol.warnings.append(f"{int(ambiguous.sum())} earth edge(s) left out as ambiguous (horizon or terminator "
                            f"within the noise: their channel still changed after {passes} passes)")
    final, _ = classify_earth_edges(sol.parameters, data, model)
    stable = bool(np.all((final == channels) | ambiguous))
    if not stable:
        sol.warnings.append(f"horizon/terminator decision not stable: {int(np.sum(final != channels))} edge(s) "
                            f"change channel at the final solution")
    n_term = int(np.sum(channels == 1))
    return SunEarthSolution(solution=sol, channels=channels, classification_passes=passes, changed_per_pass=changed,
                            n_terminator=n_term, n_horizon=int(channels.size - n_term), initial=dict(params0),
                            observations=obs, stable=stable, n_grazing=n_grazing,
                            n_ambiguous=int(ambiguous.sum()), iterations=int(sum(its)))


GRAZING_FACTOR = 30.0


def drop_grazing_edges(obs, params, free, model=ExplorerSpin):
    """Leave out earth edges whose time is ill-defined: where the field's edge meets the horizon
    or terminator almost tangentially, dg/dt -> 0 and the time residual ``g / (dg/dt)`` has a
    Jacobian (per sigma) far above its kind's typical one; one such row (seen: 2e4 x the median)
    dominates the normal matrix and leaves the rest rank deficient. Rows whose weighted Jacobian
    norm exceeds :data:`GRAZING_FACTOR` x the median of their kind are dropped: ``(obs, n_dropped)``."""
    earth = np.isin(obs.kind, (observations.KIND_EARTH_HORIZON, observations.KIND_EARTH_TERMINATOR))
    if not earth.any():
        return obs, 0
    _, J, _ = batch_problem.residuals_and_jacobian(obs, params, free, model=model)
    norm = np.linalg.norm(J / np.asarray(obs.sigma)[:, None], axis=1)
    keep = np.ones(len(obs), dtype=bool)
    for k in (observations.KIND_EARTH_HORIZON, observations.KIND_EARTH_TERMINATOR):
        rows = obs.kind == k
        if rows.sum() >= 5:
            keep &= ~(rows & (norm > GRAZING_FACTOR * np.median(norm[rows])))
        keep &= np.isfinite(norm) | ~rows
    n = int((~keep).sum())
    return (obs.select(keep) if n else obs), n
