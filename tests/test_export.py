"""CCSDS messages (issue 8): what ``spintrack.filters.io.ccsds`` writes re-reads, with
``ccsds-ndm-py``'s own parser, to the same numbers; the SPIN angles agree
with an independent construction (the CCSDS 3-1-3 frame rotation built with
scipy against the body frame R(s) H(xi1, xi2) of spintrack.models.frames); the
covariance companion matches analytic propagation."""
import json
from datetime import datetime
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

ccsds_ndm = pytest.importorskip("ccsds_ndm")

from spintrack.filters.io import ccsds as export  # noqa: E402
from spintrack.filters.cli.command import main  # noqa: E402
from spintrack.filters.io.solution import minimal_document, write_solution  # noqa: E402
from spintrack.models.frames import H_matrix, R_matrix, axis_to_ra_dec, spin_axis  # noqa: E402

EPOCH = "1968-09-25T02:55:26.000000Z"


def _solution(xi1=179.34024808, xi2=-0.62584465, s0=263.37606321, sdot=636.94318466, sddot=1.3415e-4, cov=None):
    params = dict(xi1_deg=xi1, xi2_deg=xi2, s0_deg=s0, sdot_deg_s=sdot, sddot_deg_s2=sddot,
                  gamma_deg=-11.102, sigma_deg=84.20295848, epsilon_deg=0.37437128)
    free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2"]
    doc = minimal_document(EPOCH, params, sigma={k: 1e-3 for k in free}, free=free, n_used=100, n_pulses=120)
    if cov is not None:
        doc["covariance"] = {"labels": free, "matrix": np.asarray(cov).tolist()}
    return doc


@pytest.mark.parametrize("xi", [(179.34024808, -0.62584465), (12.5, 33.0), (181.0, -70.0)])
def test_aem_reads_back_same_axis_and_angles(tmp_path, xi):
    doc = _solution(*xi)
    t = export.sample_times(0.0, 600.0, 0.37)
    path = tmp_path / "pass.aem"
    export.write_aem(path, doc, t, time_system="UTC")
    epochs, states = export.read_aem(path)
    assert len(epochs) == t.size and epochs[0].startswith("1968-09-25T02:55:26.000000")
    ra, dec = (float(v) for v in axis_to_ra_dec(spin_axis(*xi)))
    d_ra = float(np.max(np.abs((states[:, 0] - ra + 180) % 360 - 180)))
    d_dec = float(np.max(np.abs(states[:, 1] - dec)))
    assert d_ra < 1e-9 and d_dec < 1e-9, f"spin axis read back {d_ra:.2e} / {d_dec:.2e} deg from the solution"
    assert abs(doc["parameters"]["ra_deg"] - states[0, 0]) < 1e-9 and abs(doc["parameters"]["dec_deg"] - states[0, 1]) < 1e-9
    written = export.spin_states(doc["parameters"], t)
    assert np.array_equal(states, written), f"max difference {np.max(np.abs(states - written)):.3e}"
    # independent: the CCSDS SPIN 3-1-3 frame rotation Z(alpha+90) X(90-delta) Z(phi) gives
    # body axes (columns of the active matrix) equal to the rows of R(s) H of spintrack.models.frames
    p = doc["parameters"]
    s = p["s0_deg"] + p["sdot_deg_s"] * t + p["sddot_deg_s2"] * t ** 2 / 2
    body = np.einsum("nij,jk->nik", np.asarray(R_matrix(s)), np.asarray(H_matrix(*xi)))
    A = Rotation.from_euler("ZXZ", np.column_stack([states[:, 0] + 90, 90 - states[:, 1], states[:, 2]]),
                            degrees=True).as_matrix()
    gap = np.linalg.norm(np.transpose(A, (0, 2, 1)) - body, axis=2)   # column i of A vs row i of R H (rad)
    worst = float(np.degrees(gap.max()))
    assert worst < 1e-9, f"CCSDS body axes differ from R(s) H by up to {worst:.2e} deg"
    assert np.allclose(states[:, 3], p["sdot_deg_s"] + p["sddot_deg_s2"] * t, rtol=0, atol=1e-12)


def test_attitude_covariance_companion_analytic(tmp_path):
    sig_xi, sig_sdot, sig_sddot = 2e-3, 3e-4, 2e-5
    cov = np.diag([sig_xi ** 2, sig_xi ** 2, 1e-6, sig_sdot ** 2, sig_sddot ** 2])
    doc = _solution(cov=cov)
    t = export.sample_times(0.0, 300.0, 30.0)
    export.write_aem(tmp_path / "a.aem", doc, t, covariance_path=tmp_path / "a.json")
    comp = json.loads((tmp_path / "a.json").read_text())
    assert comp["format"] == "spintrack-attitude-covariance/1" and len(comp["samples"]) == t.size
    # an isotropic xi covariance moves the axis isotropically by sigma (|dk3/dxi2| = 1, |dk3/dxi1| = cos xi2)
    expect = sig_xi * 3600 * max(1.0, math.cos(math.radians(-0.62584465)))
    got = comp["spin_axis"]["sigma_axis_arcsec"]
    assert abs(got / expect - 1) < 1e-4, f"axis sigma {got:.5f} arcsec, expected {expect:.5f}"
    vel = np.array([s["sigma_spin_angle_vel_deg_s"] for s in comp["samples"]])
    analytic = np.sqrt(sig_sdot ** 2 + (t * sig_sddot) ** 2)
    assert np.allclose(vel, analytic, rtol=1e-5), f"rate sigma {vel[-1]:.4e} vs {analytic[-1]:.4e}"


def _orbit(seed=11):
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(8, 8)) * np.array([9, 1.4, 32, 1e-3, 2e-4, 2e-3, 3, 3])
    P = L @ L.T
    x = [30964.405073310554, -28608.016868885265, 152.14128136531835, 2.0871789974544566, 2.25848858153808,
         0.002900779975197998]
    names = ["x_km", "y_km", "z_km", "vx_km_s", "vy_km_s", "vz_km_s", "c_1968-09-25_slit1_us", "c_1968-09-25_slit2_us"]
    return {"format": "spintrack-orbit/1", "epoch": "1968-09-25T00:00:00Z", "time_scale": "TDB", "frame": "GCRS",
            "method": "batch-differential-correction", "parameters": names, "values": x + [1.0, -2.0],
            "covariance": P.tolist(), "variance_factor": 0.98, "n_used": 1715, "rms_residual_us": 4.94,
            "force_model": "test"}, np.array(x), P[:6, :6]


def test_oem_and_opm_read_back_equal(tmp_path):
    orbit, x, P = _orbit()
    (tmp_path / "orbit.json").write_text(json.dumps(orbit))
    rc = main(["export", str(tmp_path / "orbit.json"), "--oem", str(tmp_path / "o.oem"), "--opm", str(tmp_path / "o.opm"),
               "--duration", "1200"])
    assert rc == 0
    oem = ccsds_ndm.Oem.from_file(str(tmp_path / "o.oem"))
    seg = oem.segments[0]
    assert seg.metadata.ref_frame == "GCRF" and seg.metadata.time_system == "TAI" and seg.metadata.center_name == "EARTH"
    assert len(seg.data.state_vector) == 5        # 0 to 1200 s every 300 s; the first is the file's state
    sv = np.asarray(seg.data.state_vector_numpy)[0]
    cov = np.asarray(seg.data.covariance_matrix_numpy)[0]
    assert np.array_equal(sv[:6], x), f"OEM state differs by {np.max(np.abs(sv[:6] - x)):.3e}"
    assert np.array_equal(cov, P), f"OEM covariance differs by {np.max(np.abs(cov - P)):.3e}"
    opm = ccsds_ndm.Opm.from_file(str(tmp_path / "o.opm"))
    st = opm.segment.data.state_vector
    got = np.array([st.x, st.y, st.z, st.x_dot, st.y_dot, st.z_dot])
    assert np.array_equal(got, x)
    c = opm.segment.data.covariance_matrix
    names = ["x", "y", "z", "x_dot", "y_dot", "z_dot"]
    back = np.array([[getattr(c, f"c{names[max(i, j)]}_{names[min(i, j)]}") for j in range(6)] for i in range(6)])
    assert np.array_equal(back, P), f"OPM covariance differs by {np.max(np.abs(back - P)):.3e}"


def _erfa_tdb_of_utc(iso: str) -> datetime:
    """TDB of a UTC instant by ERFA alone (independent of skyfield and of spintrack's time scales): UTC -> TAI
    (iauUtctai, the 1960s rubber-second table included) -> TT (iauTaitt) -> TDB (TT + iauDtdb at the geocentre)."""
    import erfa

    y, mo, rest = int(iso[:4]), int(iso[5:7]), iso[8:].rstrip("Z")
    d, hms = int(rest[:2]), rest[3:]
    h, mi, sec = int(hms[:2]), int(hms[3:5]), float(hms[6:])
    u1, u2 = erfa.dtf2d("UTC", y, mo, d, h, mi, sec)
    a1, a2 = erfa.utctai(u1, u2)
    t1, t2 = erfa.taitt(a1, a2)
    dtr = erfa.dtdb(t1, t2, 0.0, 0.0, 0.0, 0.0)
    b1, b2 = t1, t2 + dtr / 86400.0
    yy, mm, dd, ihmsf = erfa.d2dtf("TDB", 6, b1, b2)
    h_, m_, s_, f_ = (int(v) for v in ihmsf)
    return datetime(int(yy), int(mm), int(dd), h_, m_, s_, f_)


def _naive_iso(text: str) -> datetime:
    """``YYYY-MM-DDTHH:MM:SS[.f...][Z]`` as a naive datetime, the fraction cut to microseconds (Python 3.10's
    ``datetime.fromisoformat`` takes only 3 or 6 fraction digits, so strptime's ``%f``, 1 to 6 digits)."""
    text = text.rstrip("Z")[:26]
    return datetime.strptime(text, "%Y-%m-%dT%H:%M:%S.%f" if "." in text else "%Y-%m-%dT%H:%M:%S")


@pytest.mark.parametrize("epoch", ["1968-09-25T00:00:00Z", "1968-07-20T12:34:56.5Z", "1975-01-01T00:00:00Z"])
def test_oem_and_opm_epochs_are_tdb(tmp_path, epoch):
    """The OEM and OPM say TIME_SYSTEM = TDB, so their epoch is the orbit epoch's TDB reading: against ERFA's
    UTC -> TAI -> TT -> TDB chain within 50 us (skyfield's TDB - TT series vs ERFA's full one: ~10 us). In 1968
    TDB - UTC is ~38.98 s (issue 18: the UTC digits were written)."""
    orbit, _, _ = _orbit()
    orbit["epoch"] = epoch
    (tmp_path / "orbit.json").write_text(json.dumps(orbit))
    assert main(["export", str(tmp_path / "orbit.json"), "--oem", str(tmp_path / "o.oem"),
                 "--opm", str(tmp_path / "o.opm"), "--time-system", "TDB", "--duration", "0"]) == 0
    want = _erfa_tdb_of_utc(epoch)
    oem = ccsds_ndm.Oem.from_file(str(tmp_path / "o.oem"))
    opm = ccsds_ndm.Opm.from_file(str(tmp_path / "o.opm"))
    got = {"OEM": str(oem.segments[0].data.state_vector_epochs[0]) if hasattr(oem.segments[0].data, "state_vector_epochs")
           else str(oem.segments[0].metadata.start_time), "OPM": str(opm.segment.data.state_vector.epoch)}
    for kind, text in got.items():
        when = _naive_iso(text)
        assert abs((when - want).total_seconds()) < 50e-6, f"{kind} epoch {text}, ERFA's TDB {want.isoformat()}"
    utc = _naive_iso(epoch)
    assert 38.0 < (want - utc).total_seconds() < 47.0          # TDB - UTC: 38.98 s in 1968, 46.18 s in 1975


def test_export_cli_aem_and_errors(tmp_path, capsys):
    doc = _solution()
    write_solution(tmp_path / "s.json", doc)
    assert main(["export", str(tmp_path / "s.json"), "--aem", str(tmp_path / "s.aem"), "--duration", "10",
                 "--step", "2", "--time-system", "UTC"]) == 0
    epochs, states = export.read_aem(tmp_path / "s.aem")
    # 10 SI seconds after 02:55:26 UTC: the 1968 UTC second was longer by 3.0e-8 (0.002592 s/day), 0.3 us in 10 s
    assert len(epochs) == 6 and epochs[-1].startswith("1968-09-25T02:55:35.9999997"), epochs[-1]
    # no span given, orbit options on a solution: usage errors (exit 2), nothing written
    assert main(["export", str(tmp_path / "s.json"), "--aem", str(tmp_path / "t.aem")]) == 2
    assert main(["export", str(tmp_path / "s.json"), "--oem", str(tmp_path / "t.oem")]) == 2
    assert not (tmp_path / "t.aem").exists() and not (tmp_path / "t.oem").exists()
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    assert main(["export", str(tmp_path / "bad.json"), "--aem", str(tmp_path / "b.aem"), "--duration", "1"]) == 2


def test_solve_writes_aem_that_reads_back(tmp_path):
    """``spintrack solve --aem``: the AEM re-reads to the solution's spin axis and angle."""
    from spintrack.filters.io import ccsds as export
    from spintrack.filters.cli.command import main
    from spintrack.filters.io.tape_reader import read_tape
    from spintrack.models.paths import data_dir

    tape, truth = tmp_path / "t.csv", tmp_path / "t.json"
    assert main(["simulate", "ats3-day269", "--seed", "4", "--sets", "1", "--quiet", "--out", str(tape),
                 "--truth", str(truth)]) == 0
    sol, aem = tmp_path / "s.json", tmp_path / "s.aem"
    assert main(["solve", str(tape), "--config", str(data_dir() / "sensors" / "ats3-scns.toml"), "--truth",
                 str(truth), "--out", str(sol), "--aem", str(aem), "--aem-step", "2", "--quiet"]) == 0
    doc = json.loads(sol.read_text())
    epochs, states = export.read_aem(aem)
    t = export.sample_times(0.0, float(read_tape(tape).t.max()), 2.0)
    expected = export.spin_states(doc["parameters"], t)
    assert len(epochs) == t.size
    np.testing.assert_allclose(states[:, :2], expected[:, :2], atol=1e-9)
    np.testing.assert_allclose(states[:, 2], expected[:, 2], atol=1e-9)


def test_track_writes_aem_that_reads_back(tmp_path):
    """``spintrack track --aem``: the AEM re-reads to the filter's final estimate."""
    from spintrack.filters.io import ccsds as export
    from spintrack.filters.cli.command import main
    from spintrack.models.paths import data_dir

    tape = tmp_path / "t.csv"
    assert main(["simulate", "ats3-day269", "--seed", "3", "--sets", "2", "--quiet", "--out", str(tape)]) == 0
    sol, aem = tmp_path / "k.json", tmp_path / "k.aem"
    assert main(["track", str(tape), "--config", str(data_dir() / "sensors" / "ats3-scns.toml"), "--free",
                 "xi1_deg,xi2_deg,s0_deg,sdot_deg_s,sddot_deg_s2,sigma_deg,epsilon_deg",
                 "--out", str(sol), "--aem", str(aem)]) == 0
    doc = json.loads(sol.read_text())
    epochs, states = export.read_aem(aem)
    t = export.sample_times(0.0, (len(epochs) - 1) * 0.05, 0.05)
    np.testing.assert_allclose(states, export.spin_states(doc["parameters"], t), atol=1e-9)


def test_export_warns_for_half_a_turn_per_step_and_refuses_unknown_time_systems(tmp_path, capsys):
    """Issue 18 item 2: ``--step 1`` is 1.77 ATS-3 spin turns (637 deg) between samples, so export warns on
    stderr and says so in a COMMENT. An unknown ``--time-system`` is a usage error (exit 2), with nothing
    written."""
    write_solution(tmp_path / "s.json", _solution())
    assert main(["export", str(tmp_path / "s.json"), "--aem", str(tmp_path / "s.aem"), "--duration", "4",
                 "--step", "1"]) == 0
    err = capsys.readouterr().err
    assert "warning: the spin turns 637 deg between samples" in err, err
    assert "COMMENT the spin turns at most 636.9 deg between samples: more than half a turn" in \
        (tmp_path / "s.aem").read_text()
    assert main(["export", str(tmp_path / "s.json"), "--aem", str(tmp_path / "t.aem"), "--duration", "4"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert "COMMENT the spin turns at most 31.8 deg between samples\n" in (tmp_path / "t.aem").read_text()
    assert main(["export", str(tmp_path / "s.json"), "--aem", str(tmp_path / "u.aem"), "--duration", "4",
                 "--time-system", "GPS"]) == 2
    assert "--time-system" in capsys.readouterr().err and not (tmp_path / "u.aem").exists()


@pytest.mark.parametrize("bad", [{"force": {"degree": "four"}}, {"force": {"sun": 1}}, {"force": [4, 4]},
                                 {"arc_tdb_s": [100.0]}, {"arc_tdb_s": [100.0, 0.0]}, {"time_scale": "UTC"}])
def test_orbit_sampling_keys_that_cannot_be_used_exit_2(tmp_path, capsys, bad):
    """A malformed ``force`` or ``arc_tdb_s`` (or a non-TDB orbit) is bad input: exit 2 naming the file and
    the key, no message written."""
    orbit, _, _ = _orbit()
    orbit.update(bad)
    (tmp_path / "orbit.json").write_text(json.dumps(orbit))
    assert main(["export", str(tmp_path / "orbit.json"), "--oem", str(tmp_path / "o.oem")]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "orbit.json") in err and next(iter(bad)) in err, err
    assert not (tmp_path / "o.oem").exists()


@pytest.mark.parametrize("opt", [["--step", "inf"], ["--start", "nan"], ["--duration", "inf"], ["--step", "0"]])
def test_oem_sampling_options_must_be_finite(tmp_path, capsys, opt):
    """``--step inf`` or a NaN ``--start`` for an OEM is a usage error (exit 2), not an internal error."""
    orbit, _, _ = _orbit()
    (tmp_path / "orbit.json").write_text(json.dumps(orbit))
    assert main(["export", str(tmp_path / "orbit.json"), "--oem", str(tmp_path / "o.oem")] + opt) == 2
    assert opt[0] in capsys.readouterr().err and not (tmp_path / "o.oem").exists()


def test_aem_sampling_options_must_be_finite(tmp_path, capsys):
    write_solution(tmp_path / "s.json", _solution())
    assert main(["export", str(tmp_path / "s.json"), "--aem", str(tmp_path / "s.aem"), "--duration", "2",
                 "--start", "nan"]) == 2
    assert "--start" in capsys.readouterr().err and not (tmp_path / "s.aem").exists()
