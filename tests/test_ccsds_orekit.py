"""The CCSDS messages read back with an independent, strict reader: Orekit (tests/orekit_reader.py), not the
``ccsds-ndm-py`` library that writes them (issue 18 item 2). Checked against references that share nothing
with the writer: ERFA for the epochs, an analytic two-body propagation (universal variables, written here)
for the sampled OEM states, its finite-difference transition matrix for the covariance, and the body frame
R(s) H(xi1, xi2) of spintrack.models.frames for the attitude."""
import json
import math
import re

import numpy as np
import pytest

pytest.importorskip("orekit_jpype")
pytest.importorskip("ccsds_ndm")

from tests import orekit_reader as R  # noqa: E402

if R.orekit() is None:                 # pragma: no cover - the test extra and Java 17 are on the CI machine
    pytest.skip("no Java for Orekit", allow_module_level=True)

from spintrack.filters.cli.command import main  # noqa: E402
from spintrack.filters.io import ccsds as export  # noqa: E402
from spintrack.filters.io.solution import write_solution  # noqa: E402
from spintrack.models.frames import H_matrix, R_matrix  # noqa: E402
from spintrack.models.orbit.forces import GM_EARTH_KM3_S2  # noqa: E402
from tests.test_export import _orbit, _solution  # noqa: E402

MONTHS = {m: i + 1 for i, m in enumerate("JAN FEB MAR APR MAY JUN JUL AUG SEP OCT NOV DEC".split())}


def _vec(v):
    return np.array(list(v.toArray()), dtype=float)


def _erfa_tai_seconds(iso_utc, ref_tai=(1968, 9, 25, 0, 0, 0.0)):
    """TAI seconds of a UTC instant after a TAI calendar reading, by ERFA (rubber-second table included)."""
    import erfa

    y, mo, d = int(iso_utc[:4]), int(iso_utc[5:7]), int(iso_utc[8:10])
    h, mi, sec = int(iso_utc[11:13]), int(iso_utc[14:16]), float(iso_utc[17:].rstrip("Z"))
    a1, a2 = erfa.utctai(*erfa.dtf2d("UTC", y, mo, d, h, mi, sec))
    r1, r2 = erfa.dtf2d("TAI", *ref_tai)
    return ((a1 - r1) + (a2 - r2)) * 86400.0


def test_shipped_leap_second_table_is_erfas():
    """tests/data/orekit/tai-utc.dat (Orekit's only data file here) gives ERFA's TAI - UTC at every row."""
    import erfa

    rows = 0
    for line in (R.DATA / "tai-utc.dat").read_text().splitlines():
        m = re.match(r"\s*(\d{4}) (\w{3})\s+(\d+) =JD\s+([\d.]+)\s+TAI-UTC=\s*([\d.]+) S \+ \(MJD - ([\d.]+)\) X ([\d.]+) S",
                     line)
        assert m, line
        y, mon, d = int(m.group(1)), MONTHS[m.group(2)], int(m.group(3))
        a, b, c = float(m.group(5)), float(m.group(6)), float(m.group(7))
        mjd = float(m.group(4)) - 2400000.5
        for fd in (0.0, 0.7):
            assert abs(a + (mjd + fd - b) * c - erfa.dat(y, mon, d, fd)) < 1e-9, line
        rows += 1
    assert rows == 41


# ------------------------------------------------------------------ AEM
def _body(params, t):
    s = params["s0_deg"] + params["sdot_deg_s"] * t + params["sddot_deg_s2"] * t ** 2 / 2
    return np.asarray(R_matrix(s)) @ np.asarray(H_matrix(params["xi1_deg"], params["xi2_deg"]))


@pytest.mark.parametrize("xi", [(179.34024808, -0.62584465), (12.5, 33.0)])
def test_aem_strict_read_attitude_epochs_and_interpolation(tmp_path, xi, capsys):
    """Orekit reads the default AEM (TAI, HERMITE 7, 0.05 s): OBJECT_ID, keys, body axes at the samples
    equal R(s) H to 1e-9 rad, epochs equal ERFA's TAI of the UTC epoch + t to 1 us, and Orekit's own
    interpolation (rotations, 8 samples) is within 3e-3 deg of the model at the midpoints."""
    from org.hipparchus.geometry.euclidean.threed import Vector3D
    from org.orekit.utils import ConstantPVCoordinatesProvider

    doc = _solution(*xi)
    write_solution(tmp_path / "s.json", doc)
    assert main(["export", str(tmp_path / "s.json"), "--aem", str(tmp_path / "s.aem"), "--duration", "6"]) == 0
    assert "warning" not in capsys.readouterr().err
    seg = R.parse("Aem", tmp_path / "s.aem").getSegments().get(0)
    md = seg.getMetadata()
    assert (str(md.getObjectID()), str(md.getTimeSystem()), str(md.getAttitudeType())) == ("1967-111A", "TAI", "SPIN")
    assert (str(md.getInterpolationMethod()), int(md.getInterpolationDegree())) == ("HERMITE", 7)
    acs = list(seg.getAngularCoordinates())
    t = np.arange(len(acs)) * 0.05
    assert len(acs) == 121
    params = doc["parameters"]
    worst = 0.0
    for a, x in zip(acs, t):
        rot = a.getRotation()
        M = _body(params, x)
        for k, axis in enumerate((Vector3D.PLUS_I, Vector3D.PLUS_J, Vector3D.PLUS_K)):
            worst = max(worst, float(np.linalg.norm(np.cross(_vec(rot.applyInverseTo(axis)), M[k]))))
    assert worst < 1e-9, f"body axes read by Orekit differ from R(s) H by {worst:.2e} rad"
    t0 = _erfa_tai_seconds(doc["epoch"])
    gap = max(abs(R.tai_seconds(a.getDate()) - (t0 + x)) for a, x in zip(acs, t))
    assert gap < 1e-6, f"AEM epochs {gap:.2e} s from ERFA's TAI"
    prov, frame = seg.getAttitudeProvider(), seg.getReferenceFrame()
    pv = ConstantPVCoordinatesProvider(Vector3D.ZERO, frame)
    d0 = acs[0].getDate()
    mid = 0.0
    for x in t[4:-5] + 0.025:
        bx = _vec(prov.getAttitude(pv, d0.shiftedBy(float(x)), frame).getRotation().applyInverseTo(Vector3D.PLUS_I))
        mid = max(mid, math.degrees(float(np.linalg.norm(np.cross(bx, _body(params, x)[0])))))
    assert mid < 3e-3, f"Orekit's interpolation at the midpoints is {mid:.2e} deg off the model"


def test_aem_interpolating_the_angle_with_its_rate_is_exact(tmp_path):
    """A reader that follows the keys on the angles (cubic Hermite of SPIN_ANGLE with SPIN_ANGLE_VEL between
    neighbours, the turns unwrapped from the rate) gets the model's phase at the midpoints to 1e-9 deg:
    the written numbers, parsed here with a plain split, against the model at t + step/2."""
    doc = _solution()
    export.write_aem(tmp_path / "s.aem", doc, export.sample_times(0.0, 5.0, export.AEM_STEP_S))
    text = (tmp_path / "s.aem").read_text()
    rows = np.array([[float(v) for v in line.split()[1:]] for line in
                     text.split("DATA_START\n")[1].split("DATA_STOP")[0].strip().splitlines()])
    h = export.AEM_STEP_S
    a0, a1, r0, r1 = rows[:-1, 2], rows[1:, 2], rows[:-1, 3], rows[1:, 3]
    a1 = a0 + (a1 - a0 - 0.5 * (r0 + r1) * h + 180.0) % 360.0 - 180.0 + 0.5 * (r0 + r1) * h   # unwrap by the rate
    mid = 0.5 * (a0 + a1) + h * (r0 - r1) / 8.0           # cubic Hermite at s = 1/2
    t = np.arange(rows.shape[0] - 1) * h + h / 2
    want = export.spin_states(doc["parameters"], t)[:, 2]
    err = np.abs((mid - want + 180.0) % 360.0 - 180.0)
    assert err.max() < 1e-9, f"Hermite midpoint phase {err.max():.2e} deg off"


def test_orekit_rejects_what_the_writer_library_accepted(tmp_path):
    """The reader is strict where ccsds-ndm-py was not (issue 18): no OBJECT_ID, or a SPIN line of three
    values, and Orekit refuses the message."""
    export.write_aem(tmp_path / "ok.aem", _solution(), export.sample_times(0.0, 1.0, 0.05))
    text = (tmp_path / "ok.aem").read_text()
    R.parse("Aem", tmp_path / "ok.aem")
    for name, bad in [("no OBJECT_ID", re.sub(r"OBJECT_ID.*\n", "", text)),
                      ("3-value SPIN", re.sub(r"(DATA_START\n\S+ \S+ \S+ \S+) \S+\n", r"\1\n", text))]:
        assert bad != text, name
        (tmp_path / "bad.aem").write_text(bad)
        with pytest.raises(Exception):
            R.parse("Aem", tmp_path / "bad.aem")


# ------------------------------------------------------------------ OEM
def _stumpff(z):
    if z > 1e-8:
        sz = math.sqrt(z)
        return (1 - math.cos(sz)) / z, (sz - math.sin(sz)) / sz ** 3
    if z < -1e-8:
        sz = math.sqrt(-z)
        return (math.cosh(sz) - 1) / -z, (math.sinh(sz) - sz) / sz ** 3
    return 0.5, 1.0 / 6.0


def kepler(x0, dt, mu=GM_EARTH_KM3_S2):
    """Two-body state after ``dt`` s by universal variables and Lagrange f, g (Curtis, Alg. 3.4)."""
    r0, v0 = np.asarray(x0[:3], float), np.asarray(x0[3:], float)
    rn, vr = np.linalg.norm(r0), r0 @ v0 / np.linalg.norm(r0)
    alpha = 2 / rn - v0 @ v0 / mu
    chi = math.sqrt(mu) * abs(alpha) * dt
    for _ in range(60):
        z = alpha * chi ** 2
        C, S = _stumpff(z)
        F = rn * vr / math.sqrt(mu) * chi ** 2 * C + (1 - alpha * rn) * chi ** 3 * S + rn * chi - math.sqrt(mu) * dt
        dF = rn * vr / math.sqrt(mu) * chi * (1 - z * S) + (1 - alpha * rn) * chi ** 2 * C + rn
        step = F / dF
        chi -= step
        if abs(step) < 1e-13 * max(1.0, abs(chi)):
            break
    z = alpha * chi ** 2
    C, S = _stumpff(z)
    f, g = 1 - chi ** 2 / rn * C, dt - chi ** 3 / math.sqrt(mu) * S
    r = f * r0 + g * v0
    rr = np.linalg.norm(r)
    fd, gd = math.sqrt(mu) / (rr * rn) * (alpha * chi ** 3 * S - chi), 1 - chi ** 2 / rr * C
    return np.concatenate([r, fd * r0 + gd * v0])


def _fd_stm(x0, dt):
    steps = np.array([1e-3] * 3 + [1e-7] * 3)
    cols = []
    for i in range(6):
        e = np.zeros(6)
        e[i] = steps[i]
        cols.append((kepler(x0 + e, dt) - kepler(x0 - e, dt)) / (2 * steps[i]))
    return np.array(cols).T


def _two_body_orbit(tmp_path, **extra):
    orbit, x, P = _orbit()
    orbit["force"] = {"degree": 0, "sun": False, "moon": False, "area_to_mass_m2_kg": 0.0}
    orbit.update(extra)
    (tmp_path / "orbit.json").write_text(json.dumps(orbit))
    return orbit, x, P


def test_oem_sampled_two_body_states_and_stm_covariance(tmp_path):
    """J2 and third bodies off, the OEM read by Orekit holds, every 600 s over the orbit's arc (-1800 s to
    5 h), the analytic two-body state to 1 mm, the covariance Phi P0 Phi^T with a finite-difference
    transition matrix of the analytic solution to 1e-6 of its largest entry, the LAGRANGE 7 keys, and
    Orekit's own interpolation at the midpoints is within 1 mm of the analytic state."""
    from org.orekit.utils import TimeStampedPVCoordinates  # noqa: F401  (the class Orekit returns)

    orbit, x, P = _two_body_orbit(tmp_path, arc_tdb_s=[-1800.0, 18000.0])
    assert main(["export", str(tmp_path / "orbit.json"), "--oem", str(tmp_path / "o.oem"), "--step", "600",
                 "--time-system", "TDB"]) == 0
    seg = R.parse("Oem", tmp_path / "o.oem").getSegments().get(0)
    md = seg.getMetadata()
    assert (str(md.getObjectID()), str(md.getTimeSystem()), str(md.getInterpolationMethod()),
            int(md.getInterpolationDegree())) == ("1967-111A", "TDB", "LAGRANGE", 7)
    lines = list(seg.getData().getEphemeridesDataLines())
    covs = list(seg.getData().getCovarianceMatrices())
    tau = -1800.0 + 600.0 * np.arange(len(lines))
    assert len(lines) == len(covs) == 34
    d_pos = d_cov = 0.0
    for pv, cv, dt in zip(lines, covs, tau):
        want = kepler(x, dt)
        got = np.concatenate([_vec(pv.getPosition()), _vec(pv.getVelocity())]) / 1e3
        d_pos = max(d_pos, float(np.max(np.abs(got[:3] - want[:3]))))
        assert np.max(np.abs(got[3:] - want[3:])) < 1e-9
        assert abs(float(cv.getEpoch().durationFrom(pv.getDate()))) < 1e-9
        phi = _fd_stm(x, dt)
        ref = phi @ P @ phi.T
        C = np.array([[cv.getCovarianceMatrix().getEntry(i, j) for j in range(6)] for i in range(6)]) / 1e6
        d_cov = max(d_cov, float(np.max(np.abs(C - ref)) / np.max(np.abs(ref))))
    assert d_pos < 1e-6, f"sampled positions {d_pos * 1e6:.3f} mm from the analytic two-body orbit"
    assert d_cov < 1e-6, f"covariance {d_cov:.2e} (relative) from the finite-difference STM"
    # the epochs: TDB seconds after the orbit epoch, read by Orekit, against ERFA (TDB - TAI ~ 32.18 s)
    first = R.tai_seconds(lines[0].getDate()) - _erfa_tai_seconds(orbit["epoch"])
    assert abs(first - (-1800.0)) < 50e-6, f"first epoch {first:.6f} s after the orbit epoch, expected -1800"
    prop = seg.getPropagator()
    worst = 0.0
    for k in range(4, len(lines) - 4):
        date = lines[k].getDate().shiftedBy(300.0)
        got = _vec(prop.propagate(date).getPVCoordinates(seg.getFrame()).getPosition()) / 1e3
        worst = max(worst, float(np.max(np.abs(got - kepler(x, tau[k] + 300.0)[:3]))))
    assert worst < 1e-6, f"Orekit's Lagrange interpolation {worst * 1e6:.3f} mm off at the midpoints"


@pytest.mark.parametrize("system", ["TAI", "TT", "TDB", "UTC"])
def test_time_system_epochs_and_pre_1972_utc_warning(tmp_path, capsys, system):
    """``--time-system``: Orekit reads the OEM's and OPM's first epoch as the same instant, ERFA's, to 1 us
    (50 us for TDB: series differences); UTC before 1972 warns on stderr and adds a COMMENT to both."""
    orbit, _, _ = _two_body_orbit(tmp_path)
    assert main(["export", str(tmp_path / "orbit.json"), "--oem", str(tmp_path / "o.oem"), "--opm",
                 str(tmp_path / "o.opm"), "--duration", "600", "--time-system", system]) == 0
    err = capsys.readouterr().err
    oem = R.parse("Oem", tmp_path / "o.oem").getSegments().get(0)
    opm = R.parse("Opm", tmp_path / "o.opm")
    want = _erfa_tai_seconds(orbit["epoch"])
    tol = 50e-6 if system == "TDB" else 1e-6
    for kind, date in (("OEM", oem.getData().getEphemeridesDataLines().get(0).getDate()),
                       ("OPM", opm.getData().getStateVectorBlock().getEpoch())):
        assert abs(R.tai_seconds(date) - want) < tol, f"{kind} epoch {R.tai_seconds(date) - want:.2e} s off"
    assert str(oem.getMetadata().getTimeSystem()) == system
    for name in ("o.oem", "o.opm"):
        text = (tmp_path / name).read_text()
        assert f"TIME_SYSTEM          = {system}" in text
        assert ("rubber-second" in text) == (system == "UTC"), name
    assert ("warning" in err and "before 1972" in err) == (system == "UTC"), err


def test_oem_full_force_model_against_solve_ivp(tmp_path):
    """With J2, the Sun, the Moon and radiation pressure on (the orbit file's ``force``), the OEM's states read
    by Orekit are scipy's DOP853 (adaptive, rtol 1e-13) integration of the same force model to 3 cm over 6 h
    (measured 1.4 cm: the arc crosses an equinox eclipse, whose shadow edges cost the fixed 300 s step
    1.6 cm, integrate.py). The settings are followed: a reflectivity of 1.3 instead of 1.2 alone moves the
    orbit by more than 0.5 m in 6 h."""
    from scipy.integrate import solve_ivp

    from spintrack.models.jaxconfig import jax, jnp
    from spintrack.models.orbit.forces import build_force_model
    from spintrack.models.timescales import time_from_utc

    force = {"degree": 2, "order": 0, "sun": True, "moon": True, "area_to_mass_m2_kg": 0.02, "reflectivity": 1.2}
    orbit, x, _ = _two_body_orbit(tmp_path, force=force, arc_tdb_s=[0.0, 21600.0])
    assert main(["export", str(tmp_path / "orbit.json"), "--oem", str(tmp_path / "o.oem"), "--step", "1800"]) == 0
    lines = list(R.parse("Oem", tmp_path / "o.oem").getSegments().get(0).getData().getEphemeridesDataLines())
    assert len(lines) == 13
    tau = 1800.0 * np.arange(13)

    def reference(reflectivity):
        model = build_force_model(time_from_utc(orbit["epoch"]), -600.0, 22200.0, degree=2, order=0, sun=True,
                                  moon=True, area_to_mass_m2_kg=0.02, reflectivity=reflectivity)
        acc = jax.jit(lambda t, r: model(t, r))

        def rhs(t, y):
            return np.concatenate([y[3:], np.asarray(acc(jnp.float64(t), jnp.asarray(y[:3])))])

        return solve_ivp(rhs, (0.0, tau[-1]), x, method="DOP853", t_eval=tau, rtol=1e-13, atol=1e-12).y.T

    got = np.array([np.concatenate([_vec(pv.getPosition()), _vec(pv.getVelocity())]) / 1e3 for pv in lines])
    d = float(np.max(np.abs(got[:, :3] - reference(1.2)[:, :3])))
    assert d < 3e-5, f"OEM states {d * 1e6:.3f} mm from solve_ivp of the same force model"
    other = float(np.max(np.abs(got[:, :3] - reference(1.3)[:, :3])))
    assert other > 0.5e-3, f"reflectivity 1.3 instead of 1.2 moves the orbit only {other * 1e3:.2f} m"
    two_body = np.array([kepler(x, t) for t in tau])
    assert np.max(np.abs(got[:, :3] - two_body[:, :3])) > 1e-3     # the perturbations are in the states (> 1 m)
