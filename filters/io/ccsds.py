"""CCSDS messages from spintrack solutions (issue 8), written with ``ccsds-ndm-py``.

* **AEM** (Attitude Ephemeris Message, KVN, CCSDS 504.0) with
  ``ATTITUDE_TYPE = SPIN`` from any ``spintrack-solution/1``: per sample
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
* **OEM** (with a ``COVARIANCE_START`` block) and **OPM** (with its covariance)
  from a ``spintrack-orbit/1`` file (``spintrack navigate``): the state at the
  orbit epoch, TDB, GCRF, centre EARTH, km and km/s.
"""
from __future__ import annotations

import math
from datetime import datetime, timedelta, timezone

import numpy as np

ATS3_NAME, ATS3_ID = "ATS-3", "1967-111A"   # COSPAR designator of ATS-3 (launched 1967-11-05)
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


def sample_times(start_s: float, duration_s: float, step_s: float) -> np.ndarray:
    if not step_s > 0 or not duration_s >= 0:
        raise ValueError("step must be > 0 and duration >= 0")
    n = int(math.floor(duration_s / step_s + 1e-9)) + 1
    return start_s + step_s * np.arange(n)


def aem_document(solution, t_s, object_name=ATS3_NAME, object_id=ATS3_ID):
    """A ``ccsds_ndm.Aem`` (one SPIN segment) of ``solution`` sampled at ``t_s``."""
    import ccsds_ndm as ndm

    epoch = _epoch(solution["epoch"])
    t = np.asarray(t_s, dtype=float)
    states = spin_states(solution["parameters"], t)
    epochs = [ccsds_time(epoch + timedelta(seconds=float(x))) for x in t]
    frame = solution.get("frame", "ICRF")
    comments = [f"spintrack {solution['method']} solution, model {solution.get('model')}, frame {frame}",
                "SPIN_ANGLE = s(t) + angle(node -> first row of H); interpolate with SPIN_ANGLE_VEL",
                "attitude covariance: companion file " + COVARIANCE_FORMAT]
    header = ndm.AdmHeader(creation_date=_creation_date(), originator=ORIGINATOR)
    meta = ndm.AemMetadata(object_name=object_name, object_id=object_id, ref_frame_a=CCSDS_FRAMES.get(frame, frame),
                           ref_frame_b="SC_BODY_1", start_time=epochs[0], stop_time=epochs[-1], time_system="UTC",
                           attitude_type="SPIN", comment=comments)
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
    keep = [i for i, k in enumerate(labels) if k in solution["parameters"] and np.isfinite(C[i, i])]
    labels = [labels[i] for i in keep]
    C = C[np.ix_(keep, keep)]
    base = solution["parameters"]
    y0 = spin_states(base, t)
    J = np.zeros((t.size, 4, len(labels)))
    for j, k in enumerate(labels):
        h = step
        plus, minus = dict(base), dict(base)
        plus[k] += h
        minus[k] -= h
        d = spin_states(plus, t) - spin_states(minus, t)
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


def write_aem(path, solution, t_s, covariance_path=None) -> None:
    """Write the AEM (KVN) and, if asked, the covariance companion, atomically."""
    import json

    from spintrack.models.atomic import atomic_write

    text = aem_document(solution, t_s).to_str("kvn")
    with atomic_write(path) as handle:
        handle.write(text)
    if covariance_path:
        doc = attitude_covariance(solution, t_s)
        doc["aem"] = str(path)
        with atomic_write(covariance_path) as handle:
            handle.write(json.dumps(doc, indent=1, allow_nan=False) + "\n")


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


def tdb_epoch(orbit) -> str:
    """The orbit epoch (a UTC instant in the file, formats.md) as a TDB calendar reading in the CCSDS form: the
    time system the OEM and OPM declare. In September 1968 TDB - UTC = 38.98 s (TAI - UTC 6.18 s of the
    rubber-second UTC, TT - TAI 32.184 s, TDB - TT ~1 ms); writing the UTC digits would put the state 39 s
    (~120 km along a geostationary track) off."""
    from spintrack.models.timescales import time_from_utc

    y, mo, d, h, mi, sec = time_from_utc(orbit["epoch"]).tdb_calendar()
    whole = int(sec)
    micro = int(round((float(sec) - whole) * 1e6))
    if micro == 1_000_000:
        whole, micro = whole + 1, 0
    base = datetime(int(y), int(mo), int(d), int(h), int(mi), tzinfo=timezone.utc) + timedelta(seconds=whole,
                                                                                               microseconds=micro)
    return ccsds_time(base)


def _orbit_frame(orbit):
    if orbit.get("time_scale", "TDB") != "TDB":
        raise ValueError(f"time scale {orbit.get('time_scale')!r}: only TDB orbits are exported")
    return CCSDS_FRAMES.get(orbit.get("frame", "GCRS"), orbit.get("frame"))


def oem_document(orbit, object_name=ATS3_NAME, object_id=ATS3_ID):
    """A ``ccsds_ndm.Oem``: the state at the orbit epoch with its covariance."""
    import ccsds_ndm as ndm

    _, x, P = orbit_state_covariance(orbit)
    frame = _orbit_frame(orbit)
    e = tdb_epoch(orbit)
    meta = ndm.OemMetadata(object_name=object_name, object_id=object_id, start_time=e, stop_time=e,
                           center_name="EARTH", ref_frame=frame, time_system="TDB", comment=_orbit_comments(orbit))
    data = ndm.OemData.from_numpy([e], x[None, :], covariance_matrix_epochs=[e], covariance_matrix_numpy=P[None],
                                  cov_ref_frames=[frame])
    return ndm.Oem(ndm.OdmHeader(creation_date=_creation_date(), originator=ORIGINATOR),
                   [ndm.OemSegment(meta, data)])


def opm_document(orbit, object_name=ATS3_NAME, object_id=ATS3_ID):
    """A ``ccsds_ndm.Opm``: state vector and covariance at the orbit epoch."""
    import ccsds_ndm as ndm

    _, x, P = orbit_state_covariance(orbit)
    frame = _orbit_frame(orbit)
    names = ["x", "y", "z", "x_dot", "y_dot", "z_dot"]
    lower = {}
    for i in range(6):
        for j in range(i + 1):
            lower[f"c{names[i]}_{names[j]}"] = float(P[i, j])
    meta = ndm.OpmMetadata(object_name=object_name, object_id=object_id, center_name="EARTH", ref_frame=frame,
                           time_system="TDB", comment=_orbit_comments(orbit))
    data = ndm.OpmData(ndm.StateVector(tdb_epoch(orbit), *[float(v) for v in x]))
    data.covariance_matrix = ndm.OpmCovarianceMatrix(cov_ref_frame=frame, **lower)
    return ndm.Opm(ndm.OdmHeader(creation_date=_creation_date(), originator=ORIGINATOR), ndm.OpmSegment(meta, data))


def write_message(path, message) -> None:
    from spintrack.models.atomic import atomic_write

    text = message.to_str("kvn")
    with atomic_write(path) as handle:
        handle.write(text)
