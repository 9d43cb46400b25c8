"""CCSDS messages from spintrack solutions (issue 8), written with ``ccsds-ndm-py``.

* **AEM** (Attitude Ephemeris Message, KVN, CCSDS 504.0) with
  ``ATTITUDE_TYPE = SPIN`` from any ``spintrack-solution/1`` (an
  ``explorer-spin`` one, Explorer XI: :func:`explorer_spin_states`): per sample
  ``SPIN_ALPHA``, ``SPIN_DELTA`` (right ascension and declination of the spin
  axis k3 in REF_FRAME_A), ``SPIN_ANGLE`` and ``SPIN_ANGLE_VEL``.
  CCSDS defines SPIN as the 3-1-3 frame rotation ``Z(alpha + 90) X(90 -
  delta) Z(phi)`` (ADM annex; Orekit's reading): the body X axis makes the
  angle ``phi`` with the ascending node ``N = (-sin alpha, cos alpha, 0)`` of
  the spin plane, positive about k3. Our body frame is ``R(s) H(xi1, xi2)``
  (formats.md section 1), whose X axis makes the angle ``s`` with the first
  row ``h1`` of H, so ``phi = s(t) + angle(N -> h1)``; the offset is constant
  for a fixed axis. ``SPIN_ANGLE_VEL = ds/dt``. Between samples (the spin
  is 637 deg/s) interpolate the angle with the rate, not linearly.
* AEM has no covariance: the companion JSON ``spintrack-attitude-covariance/1``
  holds the solution's parameter covariance, the 2x2 covariance of (SPIN_ALPHA,
  SPIN_DELTA) in deg^2 and, per sample, the full 4x4 covariance of the four
  SPIN values with the 1-sigma of SPIN_ANGLE and SPIN_ANGLE_VEL, all propagated through the same functions by central
  differences (docs/guide.md, "Attitude covariance").
* **OEM** from a ``spintrack-orbit/1`` file (``spintrack navigate``): states sampled along the arc by the
  force model of the file's ``force`` settings (every 300 s over ``arc_tdb_s`` by default), each with a
  covariance matrix ``Phi P0 Phi^T`` (variational equations) in the ``COVARIANCE_START`` section,
  ``INTERPOLATION = LAGRANGE``, 7;
  the **OPM** holds the epoch state and its covariance. GCRF, centre EARTH, km and km/s.
* Epochs in the chosen ``TIME_SYSTEM`` (TAI by default; TT, TDB, UTC), to the nanosecond; UTC before
  1972 is the rubber-second UTC, and the message says so in a COMMENT (issue 18 item 2).
* The AEM says ``INTERPOLATION_METHOD = HERMITE``, degree 7, and is sampled every 0.05 s by default
  (32 deg of spin): docs/guide.md gives the interpolation errors measured with Orekit.
"""
from __future__ import annotations

import math
from datetime import datetime, timedelta, timezone

import numpy as np

ATS3_NAME, ATS3_ID = "ATS-3", "1967-111A"   # COSPAR designator of ATS-3 (launched 1967-11-05)
EXPLORER11_NAME, EXPLORER11_ID = "EXPLORER 11", "1961-013A"   # launched 1961-04-27
ORIGINATOR = "SPINTRACK"
COVARIANCE_FORMAT = "spintrack-attitude-covariance/1"
CCSDS_FRAMES = {"ICRF": "ICRF", "mean-of-date": "MOD", "GCRS": "GCRF"}


def _epoch(text: str) -> datetime:
    from spintrack.filters.io.tape import parse_epoch

    return parse_epoch(text)


def ccsds_time(when: datetime) -> str:
    """ISO 8601 without zone designator, microseconds (CCSDS 'YYYY-MM-DDThh:mm:ss.d')."""
    return when.astimezone(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")


def _creation_date() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S")


# --------------------------------------------------------------- time systems
TIME_SYSTEMS = ("TAI", "TT", "TDB", "UTC")
DEFAULT_TIME_SYSTEM = "TAI"
UTC_1972 = datetime(1972, 1, 1, tzinfo=timezone.utc)
PRE_1972_UTC_NOTE = ("TIME_SYSTEM = UTC before 1972-01-01 is the rubber-second UTC of the BIH/USNO table "
                     "(TAI - UTC = A + (MJD - B) C, 6.8 s in 1968); a reader that takes TAI - UTC = 10 s there "
                     "is 3.2 s off: prefer TAI")


def epochs_text(times, time_system: str) -> list:
    """CCSDS epochs of skyfield ``times`` read in ``time_system`` (TAI, TT, TDB, UTC), to the nanosecond
    (a microsecond is 0.6 mdeg of ATS-3 spin and 3 mm along a geostationary orbit). ERFA's ``eraD2dtf``
    formats the two-part Julian dates; UTC comes from TAI by ``eraTaiutc``, whose pre-1972 rubber-second
    table (``eraDat``) is the one spintrack.models.timescales reads UTC epochs with."""
    import erfa

    if time_system not in TIME_SYSTEMS:
        raise ValueError(f"time system {time_system!r}: one of {', '.join(TIME_SYSTEMS)}")
    whole = np.atleast_1d(np.asarray(times.whole, dtype=float))
    if time_system == "UTC":
        j1, j2 = erfa.taiutc(whole, np.atleast_1d(np.asarray(times.tai_fraction, dtype=float)))
    else:
        frac = {"TAI": times.tai_fraction, "TT": times.tt_fraction, "TDB": times.tdb_fraction}[time_system]
        j1, j2 = whole, np.atleast_1d(np.asarray(frac, dtype=float))
    j1, j2 = np.broadcast_arrays(j1, j2)
    iy, im, iday, hmsf = erfa.d2dtf(time_system, 9, j1, j2)
    hmsf = np.atleast_2d(np.asarray(hmsf.tolist() if hmsf.dtype.names else hmsf)).reshape(-1, 4)
    return [f"{int(y):04d}-{int(m):02d}-{int(d):02d}T{int(h):02d}:{int(mi):02d}:{int(sec):02d}.{int(f):09d}"
            for y, m, d, (h, mi, sec, f) in zip(np.atleast_1d(iy), np.atleast_1d(im), np.atleast_1d(iday), hmsf)]


def pre_1972_utc(time_system: str, first_epoch_utc) -> bool:
    """True when a message in ``time_system`` starting at ``first_epoch_utc`` (ISO string or aware
    datetime) gives a pre-1972, rubber-second UTC epoch: the CLI then warns, the message has a COMMENT."""
    when = _epoch(first_epoch_utc) if isinstance(first_epoch_utc, str) else first_epoch_utc
    return time_system == "UTC" and when < UTC_1972


# --------------------------------------------------------------- attitude
def spin_axis_xyz(xi1_deg, xi2_deg) -> np.ndarray:
    """k3 = (sin xi2, -sin xi1 cos xi2, cos xi1 cos xi2), the third row of H (Chapter 3 I.A)."""
    x1, x2 = math.radians(xi1_deg), math.radians(xi2_deg)
    return np.array([math.sin(x2), -math.sin(x1) * math.cos(x2), math.cos(x1) * math.cos(x2)])


def h1_xyz(xi1_deg, xi2_deg) -> np.ndarray:
    """First row of H(xi1, xi2): (cos xi2, sin xi1 sin xi2, -cos xi1 sin xi2)."""
    x1, x2 = math.radians(xi1_deg), math.radians(xi2_deg)
    return np.array([math.cos(x2), math.sin(x1) * math.sin(x2), -math.cos(x1) * math.sin(x2)])


def spin_axis_alpha_delta_deg(xi1_deg, xi2_deg) -> tuple:
    k = spin_axis_xyz(xi1_deg, xi2_deg)
    return math.degrees(math.atan2(k[1], k[0])) % 360.0, math.degrees(math.asin(max(-1.0, min(1.0, k[2]))))


def phase_offset_deg(xi1_deg, xi2_deg) -> float:
    """Angle from the node N = (-sin alpha, cos alpha, 0) to h1, positive about k3."""
    k = spin_axis_xyz(xi1_deg, xi2_deg)
    a, _ = spin_axis_alpha_delta_deg(xi1_deg, xi2_deg)
    n = np.array([-math.sin(math.radians(a)), math.cos(math.radians(a)), 0.0])
    h = h1_xyz(xi1_deg, xi2_deg)
    return math.degrees(math.atan2(float(np.cross(n, h) @ k), float(n @ h)))


def spin_states(params, t_s) -> np.ndarray:
    """``(N, 4)``: SPIN_ALPHA, SPIN_DELTA, SPIN_ANGLE in [0, 360), SPIN_ANGLE_VEL (deg, deg/s)
    of a fixed-axis parameter set (formats.md section 4 keys) at ``t_s`` seconds after the epoch."""
    t = np.asarray(t_s, dtype=float)
    p = params
    s = p["s0_deg"] + p["sdot_deg_s"] * t + p["sddot_deg_s2"] * t ** 2 / 2 + p["sdddot_deg_s3"] * t ** 3 / 6
    sdot = p["sdot_deg_s"] + p["sddot_deg_s2"] * t + p["sdddot_deg_s3"] * t ** 2 / 2
    a, d = spin_axis_alpha_delta_deg(p["xi1_deg"], p["xi2_deg"])
    phi = np.mod(s + phase_offset_deg(p["xi1_deg"], p["xi2_deg"]), 360.0)
    return np.column_stack([np.full(t.size, a), np.full(t.size, d), phi, sdot])


def explorer_spin_states(params, t_s) -> np.ndarray:
    """:func:`spin_states` of an ``explorer-spin`` parameter set (Explorer XI,
    :class:`spintrack.models.attitude_explorer.ExplorerSpin`): at each sample the body frame M(t) of the
    model (precessing angular momentum, nutation, roll) decomposed exactly as the SPIN 3-1-3 rotation:
    SPIN_ALPHA, SPIN_DELTA of the body k axis (the angular momentum p(t) without nutation or roll),
    SPIN_ANGLE the angle from the node to the body i axis (the telescope) about k, and SPIN_ANGLE_VEL
    its time derivative by automatic differentiation (sdot plus the slow turn of the node)."""
    from spintrack.models.attitude_explorer import ExplorerSpin
    from spintrack.models.jaxconfig import jax, jnp

    p = {k: jnp.asarray(float(v)) for k, v in {**ExplorerSpin.defaults, **params}.items()}
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    if t.size == 0:
        return np.zeros((0, 4))

    def angles(tt):
        M = ExplorerSpin.matrix(p, tt)
        i_ax, k_ax = M[0], M[2]
        a = jnp.arctan2(k_ax[1], k_ax[0])
        d = jnp.arcsin(jnp.clip(k_ax[2], -1.0, 1.0))
        node = jnp.stack([-jnp.sin(a), jnp.cos(a), 0.0 * a])
        phi = jnp.arctan2(jnp.dot(jnp.cross(node, i_ax), k_ax), jnp.dot(node, i_ax))
        return jnp.degrees(jnp.stack([a, d, phi]))

    ang = np.asarray(jax.vmap(angles)(jnp.asarray(t)), dtype=float)
    rate = np.asarray(jax.vmap(jax.grad(lambda tt: angles(tt)[2]))(jnp.asarray(t)), dtype=float)
    return np.column_stack([ang[:, 0] % 360.0, ang[:, 1], ang[:, 2] % 360.0, rate])


def _spin_states_of(solution):
    """``(parameter values, states function)`` of a solution: the explorer-spin model's own values
    (``model_parameters``) with :func:`explorer_spin_states`, else ``parameters`` with :func:`spin_states`."""
    if solution.get("model") == "explorer-spin":
        return {**solution["parameters"], **(solution.get("model_parameters") or {})}, explorer_spin_states
    return solution["parameters"], spin_states


def object_of(solution) -> tuple:
    """``(OBJECT_NAME, OBJECT_ID)``: Explorer XI (COSPAR 1961-013A) for an explorer-spin solution, else ATS-3."""
    if solution.get("model") == "explorer-spin":
        return EXPLORER11_NAME, EXPLORER11_ID
    return ATS3_NAME, ATS3_ID


MAX_SAMPLES = 1_000_000                  # epochs of one AEM (11.6 days at 1 s)
MAX_OFFSET_S = 100 * 365.25 * 86400.0    # samples within 100 years (3.16e9 s) of the solution epoch


class SamplingError(ValueError):
    """Sampling that is refused: not finite, not positive, over :data:`MAX_SAMPLES` or :data:`MAX_OFFSET_S`."""


def check_sampling(start_s: float, duration_s: float, step_s: float,
                   names=("start", "duration", "step")) -> int:
    """The number of epochs of :func:`sample_times`, or a :class:`SamplingError` whose sentence names the
    value at fault by ``names`` (the options it came from): a value that is not finite, a step <= 0, a
    duration < 0, more than :data:`MAX_SAMPLES` epochs, or an epoch beyond :data:`MAX_OFFSET_S`.

    >>> check_sampling(0.0, 10.0, 1.0)
    11
    >>> check_sampling(0.0, 1e12, 1e-3)
    Traceback (most recent call last):
    ...
    spintrack.filters.io.ccsds.SamplingError: duration 1e+12 s every step 0.001 s is 1e+15 epochs, over the cap of 1,000,000; use a larger step or a shorter span
    """
    start_name, duration_name, step_name = names
    for name, v in ((start_name, start_s), (duration_name, duration_s), (step_name, step_s)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
            raise SamplingError(f"{name} must be a finite number of seconds, got {v!r}")
    if not step_s > 0:
        raise SamplingError(f"{step_name} must be > 0, got {step_s!r}")
    if not duration_s >= 0:
        raise SamplingError(f"{duration_name} must be >= 0, got {duration_s!r}")
    ratio = duration_s / step_s
    n = int(math.floor(ratio + 1e-9)) + 1 if ratio < 2 * MAX_SAMPLES else math.inf
    if n > MAX_SAMPLES:
        raise SamplingError(f"{duration_name} {duration_s:g} s every {step_name} {step_s:g} s is {ratio + 1:.3g} "
                            f"epochs, over the cap of {MAX_SAMPLES:,}; use a larger {step_name} or a shorter span")
    last = start_s + step_s * (n - 1)
    if max(abs(start_s), abs(last)) > MAX_OFFSET_S:
        raise SamplingError(f"epochs from {start_s:g} s to {last:g} s after the solution epoch: the cap is "
                            f"{MAX_OFFSET_S:.3g} s (100 years) either side of it")
    return n


def sample_times(start_s: float, duration_s: float, step_s: float) -> np.ndarray:
    """``start_s + k step_s`` for k = 0 .. floor(duration_s / step_s); refused as :func:`check_sampling` says."""
    n = check_sampling(start_s, duration_s, step_s)
    return start_s + step_s * np.arange(n)


AEM_STEP_S = 0.05            # default sample step: 32 deg of ATS-3 spin between samples (docs/guide.md)
AEM_INTERPOLATION = ("HERMITE", 7)   # 8 samples; exact for the cubic spin angle, 1e-3 deg for a rotation interpolator


def spin_turn_per_step_deg(solution, t_s) -> float:
    """Largest spin-angle advance between consecutive samples (deg)."""
    t = np.asarray(t_s, dtype=float)
    if t.size < 2:
        return 0.0
    values, states_fn = _spin_states_of(solution)
    rate = np.abs(states_fn(values, t)[:, 3])
    return float(np.max(np.maximum(rate[1:], rate[:-1]) * np.diff(t)))


def aem_document(solution, t_s, object_name=None, object_id=None, time_system=DEFAULT_TIME_SYSTEM):
    """A ``ccsds_ndm.Aem`` (one SPIN segment) of ``solution`` sampled at ``t_s`` (SI seconds after its
    UTC epoch), epochs read in ``time_system``, with INTERPOLATION_METHOD = HERMITE, DEGREE = 7 (the object:
    :func:`object_of`)."""
    import ccsds_ndm as ndm

    from spintrack.models.timescales import time_from_utc

    t = np.asarray(t_s, dtype=float)
    values, states_fn = _spin_states_of(solution)
    states = states_fn(values, t)
    name, oid = object_of(solution)
    object_name, object_id = object_name or name, object_id or oid
    epochs = epochs_text(time_from_utc(solution["epoch"], t), time_system)
    frame = solution.get("frame", "ICRF")
    turn = spin_turn_per_step_deg(solution, t)
    comments = [f"spintrack {solution['method']} solution, model {solution.get('model')}, frame {frame}",
                ("SPIN_ANGLE = angle(node -> telescope axis i4) about k4 of the explorer-spin body frame"
                 if solution.get("model") == "explorer-spin" else
                 "SPIN_ANGLE = s(t) + angle(node -> first row of H)")
                + ", in [0, 360); interpolate it with SPIN_ANGLE_VEL (HERMITE), unwrapping by the turns the rate gives",
                f"the spin turns at most {turn:.1f} deg between samples"
                + ("" if turn < 180.0 else ": more than half a turn, shortest-arc interpolation is wrong"),
                "attitude covariance: companion file " + COVARIANCE_FORMAT]
    if pre_1972_utc(time_system, solution["epoch"]):
        comments.append(PRE_1972_UTC_NOTE)
    header = ndm.AdmHeader(creation_date=_creation_date(), originator=ORIGINATOR)
    meta = ndm.AemMetadata(object_name=object_name, object_id=object_id, ref_frame_a=CCSDS_FRAMES.get(frame, frame),
                           ref_frame_b="SC_BODY_1", start_time=epochs[0], stop_time=epochs[-1],
                           time_system=time_system, attitude_type="SPIN", comment=comments,
                           interpolation_method=AEM_INTERPOLATION[0], interpolation_degree=AEM_INTERPOLATION[1])
    data = ndm.AemData.from_numpy(epochs, states, attitude_type="SPIN")
    return ndm.Aem(header, [ndm.AemSegment(meta, data)])


def _wrap(d):
    return (d + 180.0) % 360.0 - 180.0


def attitude_covariance(solution, t_s, step=1e-6) -> dict:
    """The companion document: parameter covariance and, propagated by central
    differences, the covariance of (SPIN_ALPHA, SPIN_DELTA) and the 1-sigma of
    SPIN_ANGLE and SPIN_ANGLE_VEL at each sample."""
    cov = solution.get("covariance")
    out = {"format": COVARIANCE_FORMAT, "epoch": solution["epoch"], "frame": solution.get("frame", "ICRF"),
           "method": solution["method"], "units": "deg, deg/s, deg/s^2, deg/s^3; covariances in their squares"}
    t = np.asarray(t_s, dtype=float)
    if not cov or not cov.get("labels"):
        sig = solution.get("sigma") or {}
        labels = [k for k in sig if sig[k] is not None]
        C = np.diag([sig[k] ** 2 for k in labels])
        out["covariance_from"] = "sigma (no correlations in the solution file)"
    else:
        labels = list(cov["labels"])
        C = np.array([[np.nan if v is None else v for v in row] for row in cov["matrix"]], dtype=float)
        out["covariance_from"] = "solution covariance"
    keep = [i for i, k in enumerate(labels) if k in _spin_states_of(solution)[0] and np.isfinite(C[i, i])]
    labels = [labels[i] for i in keep]
    C = C[np.ix_(keep, keep)]
    base, states_fn = _spin_states_of(solution)
    y0 = states_fn(base, t)
    J = np.zeros((t.size, 4, len(labels)))
    for j, k in enumerate(labels):
        h = step
        plus, minus = dict(base), dict(base)
        plus[k] += h
        minus[k] -= h
        d = states_fn(plus, t) - states_fn(minus, t)
        d[:, 0] = _wrap(d[:, 0])
        d[:, 2] = _wrap(d[:, 2])
        J[:, :, j] = d / (2 * h)
    V = np.einsum("nij,jk,nlk->nil", J, C, J)
    out["parameters"] = {"labels": labels, "covariance": C.tolist()}
    out["sample_labels"] = ["spin_alpha_deg", "spin_delta_deg", "spin_angle_deg", "spin_angle_vel_deg_s"]
    out["spin_axis"] = {"spin_alpha_deg": float(y0[0, 0]), "spin_delta_deg": float(y0[0, 1]),
                        "covariance_deg2": V[0, :2, :2].tolist(),
                        "sigma_alpha_deg": float(math.sqrt(V[0, 0, 0])), "sigma_delta_deg": float(math.sqrt(V[0, 1, 1])),
                        "sigma_axis_arcsec": float(math.sqrt(max(np.linalg.eigvalsh(
                            np.diag([math.cos(math.radians(y0[0, 1])), 1.0]) @ V[0, :2, :2]
                            @ np.diag([math.cos(math.radians(y0[0, 1])), 1.0])).max(), 0.0)) * 3600.0)}
    epoch = _epoch(solution["epoch"])
    out["samples"] = [{"epoch": ccsds_time(epoch + timedelta(seconds=float(x))), "t_s": float(x),
                       "sigma_spin_angle_deg": float(math.sqrt(max(V[i, 2, 2], 0.0))),
                       "sigma_spin_angle_vel_deg_s": float(math.sqrt(max(V[i, 3, 3], 0.0))),
                       "covariance": V[i].tolist()}
                      for i, x in enumerate(t)]
    return out


def write_aem(path, solution, t_s, covariance_path=None, time_system=DEFAULT_TIME_SYSTEM) -> None:
    """Write the AEM (KVN) and, if asked, the covariance companion: both computed first, then written as
    one set (both or neither; :class:`spintrack.models.atomic.OutputSet`)."""
    import json

    from spintrack.models.atomic import atomic_write, one_set

    text = aem_document(solution, t_s, time_system=time_system).to_str("kvn")
    companion = None
    if covariance_path:
        doc = attitude_covariance(solution, t_s)
        doc["aem"] = str(path)
        companion = json.dumps(doc, indent=1, allow_nan=False) + "\n"
    with one_set():
        with atomic_write(path) as handle:
            handle.write(text)
        if companion is not None:
            with atomic_write(covariance_path) as handle:
                handle.write(companion)


def read_aem(path) -> tuple:
    """``(epochs (list of str), states (N, 4))`` of the first segment, with the library's parser."""
    import ccsds_ndm as ndm

    aem = ndm.Aem.from_file(str(path))
    data = aem.segments[0].data
    return list(data.attitude_states_epochs), np.asarray(data.attitude_states_numpy, dtype=float)


# --------------------------------------------------------------- orbit
def orbit_state_covariance(orbit) -> tuple:
    """``(epoch datetime, state (6,), covariance (6, 6))`` of a ``spintrack-orbit/1``
    document (the state block of the covariance; km, km/s, unscaled as in the file)."""
    from spintrack.models.errors import InputError

    if orbit.get("format") != "spintrack-orbit/1":
        raise InputError("<orbit>", None, f"format is {orbit.get('format')!r}, expected 'spintrack-orbit/1'")
    names = list(orbit["parameters"])
    want = ["x_km", "y_km", "z_km", "vx_km_s", "vy_km_s", "vz_km_s"]
    idx = [names.index(k) for k in want]
    P = np.asarray(orbit["covariance"], dtype=float)[np.ix_(idx, idx)]
    x = np.asarray(orbit["values"], dtype=float)[idx]
    return _epoch(orbit["epoch"]), x, P


def _orbit_comments(orbit):
    return [f"spintrack navigate: {orbit.get('method')}, {orbit.get('n_used')} Moon transits, "
            f"RMS {orbit.get('rms_residual_us', float('nan')):.2f} us",
            f"covariance (J^T W J)^-1 at the a-priori timing sigma; variance factor {orbit.get('variance_factor')}",
            f"force model: {orbit.get('force_model')}"]


OEM_STEP_S = 300.0           # default OEM sample step (the integrator's GEO step: every sample is a node)
OEM_SPAN_S = 86400.0         # default span when the orbit file has no arc_tdb_s
OEM_INTERPOLATION = ("LAGRANGE", 7)
FORCE_DEFAULTS = {"degree": 4, "order": 4, "sun": True, "moon": True, "area_to_mass_m2_kg": 0.01,
                  "reflectivity": 1.3}


def orbit_times(orbit, tau_s):
    """skyfield Times ``tau_s`` TDB seconds after the orbit epoch (a UTC instant in the file)."""
    from spintrack.models.timescales import time_from_utc, timescale

    e = time_from_utc(orbit["epoch"])
    tau = np.atleast_1d(np.asarray(tau_s, dtype=float))
    return timescale().tdb_jd(np.full(tau.shape, e.whole), e.tdb_fraction + tau / 86400.0)


def tdb_epoch(orbit) -> str:
    """The orbit epoch (a UTC instant in the file, formats.md) as a TDB calendar reading in the CCSDS form. In
    September 1968 TDB - UTC = 38.98 s (TAI - UTC 6.18 s of the rubber-second UTC, TT - TAI 32.184 s, TDB - TT
    ~1 ms); writing the UTC digits would put the state 39 s (~120 km along a geostationary track) off."""
    return epochs_text(orbit_times(orbit, 0.0), "TDB")[0]


def check_orbit_sampling(orbit) -> None:
    """ValueError naming the key when the orbit's ``time_scale``, ``force`` or ``arc_tdb_s`` cannot be used."""
    import numbers

    if orbit.get("time_scale", "TDB") != "TDB":
        raise ValueError(f"time_scale {orbit.get('time_scale')!r}: only TDB orbits are exported")
    force = orbit.get("force")
    if force is not None:
        if not isinstance(force, dict):
            raise ValueError("force: expected an object of model settings")
        for key, value in force.items():
            want = bool if key in ("sun", "moon") else numbers.Real
            if key in FORCE_DEFAULTS and (not isinstance(value, want) or (want is numbers.Real and
                                                                         (isinstance(value, bool) or
                                                                          not math.isfinite(value) or value < 0))):
                raise ValueError(f"force.{key}: {value!r} is not a {'boolean' if want is bool else 'number >= 0'}")
    arc = orbit.get("arc_tdb_s")
    if arc is not None and not (isinstance(arc, list) and len(arc) == 2 and
                                all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
                                    for v in arc) and arc[0] <= arc[1]):
        raise ValueError(f"arc_tdb_s: {arc!r} is not [start, stop] seconds with start <= stop")


def orbit_force(orbit) -> dict:
    """The force-model settings of the orbit file (``force``), the navigate defaults filling the gaps."""
    force = dict(FORCE_DEFAULTS)
    force.update({k: v for k, v in (orbit.get("force") or {}).items() if k in FORCE_DEFAULTS})
    return force


def orbit_arc(orbit) -> tuple:
    """``(start, stop)`` TDB seconds after the epoch: the file's ``arc_tdb_s`` or one day from the epoch."""
    arc = orbit.get("arc_tdb_s")
    if arc is None:
        return 0.0, OEM_SPAN_S
    return float(arc[0]), float(arc[1])


def oem_samples(orbit, start_s=None, duration_s=None, step_s=None) -> tuple:
    """``(tau (n,), states (n, 6), covariances (n, 6, 6))`` along the arc, every ``step_s``
    (default 300 s) TDB seconds from ``start_s`` over ``duration_s`` (default: the orbit's arc).
    Each state is the force model's propagation of the epoch state (:func:`orbit_force`), each
    covariance ``Phi P0 Phi^T`` with the transition matrix of the variational equations."""
    from spintrack.models.orbit.forces import build_force_model
    from spintrack.models.orbit.integrate import GEO_STEP_S, sample_with_stm
    from spintrack.models.timescales import time_from_utc

    _, x0, P0 = orbit_state_covariance(orbit)
    lo, hi = orbit_arc(orbit)
    start = lo if start_s is None else float(start_s)
    duration = (hi - start) if duration_s is None else float(duration_s)
    step = OEM_STEP_S if step_s is None else float(step_s)
    tau = sample_times(start, max(duration, 0.0), step)
    f = orbit_force(orbit)
    model = build_force_model(time_from_utc(orbit["epoch"]), min(0.0, tau[0]) - 2 * GEO_STEP_S,
                              max(0.0, tau[-1]) + 2 * GEO_STEP_S, degree=int(f["degree"]), order=int(f["order"]),
                              sun=bool(f["sun"]), moon=bool(f["moon"]),
                              area_to_mass_m2_kg=float(f["area_to_mass_m2_kg"]),
                              reflectivity=float(f["reflectivity"]))
    states, stm = sample_with_stm(model, x0, float(tau[0]), step, tau.size)
    cov = np.einsum("nij,jk,nlk->nil", stm, P0, stm)
    return tau, states, 0.5 * (cov + np.transpose(cov, (0, 2, 1)))


def _orbit_frame(orbit):
    if orbit.get("time_scale", "TDB") != "TDB":
        raise ValueError(f"time scale {orbit.get('time_scale')!r}: only TDB orbits are exported")
    return CCSDS_FRAMES.get(orbit.get("frame", "GCRS"), orbit.get("frame"))


def _time_comments(orbit, time_system):
    return [PRE_1972_UTC_NOTE] if pre_1972_utc(time_system, orbit["epoch"]) else []


def oem_document(orbit, object_name=ATS3_NAME, object_id=ATS3_ID, time_system=DEFAULT_TIME_SYSTEM,
                 start_s=None, duration_s=None, step_s=None):
    """A ``ccsds_ndm.Oem``: states sampled along the arc by the force model (:func:`oem_samples`), a
    covariance block at every sample, INTERPOLATION = LAGRANGE, degree 7, epochs in ``time_system``."""
    import ccsds_ndm as ndm

    tau, states, covs = oem_samples(orbit, start_s, duration_s, step_s)
    frame = _orbit_frame(orbit)
    epochs = epochs_text(orbit_times(orbit, tau), time_system)
    f = orbit_force(orbit)
    comments = _orbit_comments(orbit) + [
        "states: the force model ("
        + (f"harmonics {f['degree']} x {f['order']}" if f["degree"] >= 2 else "point-mass Earth")
        + f", Sun {f['sun']}, Moon {f['moon']}, SRP A/m {f['area_to_mass_m2_kg']} m^2/kg) from the epoch state, "
        f"every {tau[1] - tau[0] if tau.size > 1 else 0:g} s; covariance Phi P0 Phi^T (variational equations)"] + _time_comments(orbit, time_system)
    meta = ndm.OemMetadata(object_name=object_name, object_id=object_id, start_time=epochs[0], stop_time=epochs[-1],
                           center_name="EARTH", ref_frame=frame, time_system=time_system, comment=comments,
                           interpolation=OEM_INTERPOLATION[0], interpolation_degree=OEM_INTERPOLATION[1])
    data = ndm.OemData.from_numpy(epochs, states, covariance_matrix_epochs=epochs, covariance_matrix_numpy=covs,
                                  cov_ref_frames=[frame] * len(epochs))
    return ndm.Oem(ndm.OdmHeader(creation_date=_creation_date(), originator=ORIGINATOR),
                   [ndm.OemSegment(meta, data)])


def opm_document(orbit, object_name=ATS3_NAME, object_id=ATS3_ID, time_system=DEFAULT_TIME_SYSTEM):
    """A ``ccsds_ndm.Opm``: state vector and covariance at the orbit epoch, read in ``time_system``."""
    import ccsds_ndm as ndm

    _, x, P = orbit_state_covariance(orbit)
    frame = _orbit_frame(orbit)
    names = ["x", "y", "z", "x_dot", "y_dot", "z_dot"]
    lower = {}
    for i in range(6):
        for j in range(i + 1):
            lower[f"c{names[i]}_{names[j]}"] = float(P[i, j])
    meta = ndm.OpmMetadata(object_name=object_name, object_id=object_id, center_name="EARTH", ref_frame=frame,
                           time_system=time_system, comment=_orbit_comments(orbit) + _time_comments(orbit, time_system))
    data = ndm.OpmData(ndm.StateVector(epochs_text(orbit_times(orbit, 0.0), time_system)[0], *[float(v) for v in x]))
    data.covariance_matrix = ndm.OpmCovarianceMatrix(cov_ref_frame=frame, **lower)
    return ndm.Opm(ndm.OdmHeader(creation_date=_creation_date(), originator=ORIGINATOR), ndm.OpmSegment(meta, data))


def write_message(path, message) -> None:
    from spintrack.models.atomic import atomic_write

    text = message.to_str("kvn")
    with atomic_write(path) as handle:
        handle.write(text)
