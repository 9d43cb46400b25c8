"""``spintrack report`` of an orbit solution (``spintrack-orbit/1``; issue 18).

The orbit files are built here, seeded and cheaply (no navigation run): a true geostationary state
(the seed-3 ``simulate-nav`` truth of 25 Sept 1968), its ``spintrack-truth/1`` orbit block as
``simulate-nav`` writes it, and two estimates of it:

* ``new.json``: the truth plus a seeded offset, a seeded full covariance and seeded egress residuals
  on two nights and three slits (the optional ``egress_residuals`` block navigate writes);
* ``old.json``: a file as navigate wrote it before the block existed, with the truth plus an offset
  ``d`` and the covariance ``d d^T`` (plus a negligible diagonal): its propagated 1-sigma envelope
  must then equal the size of the propagated error in each RSW component at every time, which
  compares the report's transition-matrix covariance with its own two non-linear propagations.

References are computed here with numpy from the files alone (the RSW basis, the eigenvalues of the
rotated covariance, |x - x_true|, per-night means and RMS).
"""
import json
import re

import numpy as np
import pytest

from spintrack.filters.cli.command import main

EPOCH = "1968-09-25T00:00:00Z"
X_TRUE = np.array([30975.686604515977, -28606.978476281016, 95.35610740711783,
                   2.086044343573654, 2.2587933893801724, 0.00627167697970652])
NAMES = ["x_km", "y_km", "z_km", "vx_km_s", "vy_km_s", "vz_km_s"]
ARC_S = 6 * 3600.0
FORCE = {"degree": 4, "order": 4, "sun": True, "moon": True, "area_to_mass_m2_kg": 0.01, "reflectivity": 1.3}


def _orbit(x, cov, **extra):
    sig = np.sqrt(np.diag(cov))
    return {"format": "spintrack-orbit/1", "epoch": EPOCH, "time_scale": "TDB", "frame": "GCRS",
            "method": "batch-differential-correction",
            "state": {"r_km": x[:3].tolist(), "v_km_s": x[3:].tolist()},
            "sigma": {"r_km": sig[:3].tolist(), "v_km_s": sig[3:].tolist()},
            "parameters": NAMES, "values": x.tolist(), "covariance": cov.tolist(), "variance_factor": 1.21,
            "corrections_us": [], "rms_residual_us": 5.5, "n_used": 60, "iterations": 4, "converged": True,
            "reason": "converged", "force": FORCE, "arc_tdb_s": [0.0, ARC_S], **extra}


def _rsw(x):
    r, v = x[:3], x[3:]
    R = r / np.linalg.norm(r)
    W = np.cross(r, v) / np.linalg.norm(np.cross(r, v))
    return np.stack([R, np.cross(W, R), W])


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    out = tmp_path_factory.mktemp("orbit-report")
    rng = np.random.default_rng(20261222)
    truth = {"format": "spintrack-truth/1", "scenario": "moon-navigation-1968", "epoch": EPOCH, "rows": [],
             "orbit": {"epoch": EPOCH, "frame": "GCRS", "time_scale": "TDB", "r_km": X_TRUE[:3].tolist(),
                       "v_km_s": X_TRUE[3:].tolist()}}
    (out / "truth.json").write_text(json.dumps(truth))
    scale = np.array([40.0, 25.0, 30.0, 3e-3, 2e-3, 2.5e-3])
    L = rng.normal(size=(6, 6)) * scale[:, None]
    cov = L @ L.T
    x_new = X_TRUE + rng.normal(size=6) * np.sqrt(np.diag(cov))
    n = 60
    day = np.where(np.arange(n) < 36, "1968-09-25", "1968-09-26")
    slit = rng.integers(1, 4, n)
    res = {"sigma_us": 5.0, "tape": [0 if d.endswith("25") else 1 for d in day], "row": list(range(n)),
           "day": day.tolist(), "slit": slit.tolist(), "set": [1 + i // 6 for i in range(n)],
           "tau_tdb_s": np.sort(rng.uniform(600.0, ARC_S - 600.0, n)).tolist(),
           "residual_us": (rng.normal(0.0, 5.0, n) + np.where(slit == 2, 3.0, 0.0)).tolist()}
    new = _orbit(x_new, cov, egress_residuals=res)
    (out / "new.json").write_text(json.dumps(new))
    d = np.array([0.8, -0.5, 0.6, 4e-5, -6e-5, 5e-5])
    cov_old = np.outer(d, d) + 1e-14 * np.eye(6)
    old = _orbit(X_TRUE + d, cov_old)
    (out / "old.json").write_text(json.dumps(old))
    assert main(["report", str(out / "new.json"), "--plots", str(out / "new"), "--truth", str(out / "truth.json"),
                 "--quiet"]) == 0
    assert main(["report", str(out / "old.json"), "--plots", str(out / "old"), "--truth", str(out / "truth.json"),
                 "--quiet", "--vector", "pdf"]) == 0
    assert main(["report", str(out / "new.json"), "--plots", str(out / "bare"), "--quiet", "--vector", "svg"]) == 0
    return out, new, old


def _table(md, header):
    """Rows (lists of cells) of the Markdown table whose header line starts with ``header``."""
    lines = md.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(header))
    rows = []
    for line in lines[i + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_figures_and_report_exist_and_are_linked(reports):
    out, *_ = reports
    for name, figs in (("new", ("egress_residuals", "position_error", "covariance_ellipses")),
                       ("old", ("position_error", "covariance_ellipses"))):
        md = (out / name / "report.md").read_text()
        for f in figs:
            png = out / name / f"{f}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
            assert f"]({f}.png)" in md
        assert "1968-09-25T00:00:38.98" in md          # the epoch as a TDB reading (TDB - UTC = 38.98 s)
    assert not (out / "old" / "egress_residuals.png").exists()
    assert "no egress_residuals" in (out / "old" / "report.md").read_text()


def test_ellipse_semi_axes_are_the_rsw_eigenvalues(reports):
    """The 1-sigma semi-axes of each plane are the square roots of the eigenvalues of the 2x2 block of
    B P B^T, B the RSW basis of the epoch state (computed here from the file)."""
    out, new, _ = reports
    B = _rsw(np.array(new["values"]))
    C = B @ np.array(new["covariance"])[:3, :3] @ B.T
    rows = {r[0]: r for r in _table((out / "new" / "report.md").read_text(), "| plane |")}
    for plane, (i, j) in (("R-S", (0, 1)), ("R-W", (0, 2)), ("S-W", (1, 2))):
        w = np.linalg.eigvalsh(C[np.ix_([i, j], [i, j])])
        assert float(rows[plane][1]) == pytest.approx(np.sqrt(w[1]), rel=1e-3), plane
        assert float(rows[plane][2]) == pytest.approx(np.sqrt(w[0]), rel=1e-3), plane
    sig = re.search(r"RSW frame of the epoch state: R ([\d.e+-]+) km, S ([\d.e+-]+) km, W ([\d.e+-]+) km",
                    (out / "new" / "report.md").read_text())
    assert np.allclose([float(v) for v in sig.groups()], np.sqrt(np.diag(C)), rtol=1e-3)


def test_position_error_at_epoch_is_x_minus_truth(reports):
    out, new, _ = reports
    md = (out / "new" / "report.md").read_text()
    dr = np.array(new["values"][:3]) - X_TRUE[:3]
    m = re.search(r"\|dr\| = ([\d.e+-]+) km \(R ([\d.e+-]+), S ([\d.e+-]+), W ([\d.e+-]+) km", md)
    assert float(m.group(1)) == pytest.approx(np.linalg.norm(dr), rel=1e-3)
    assert np.allclose([float(v) for v in m.groups()[1:]], _rsw(np.array(new["values"])) @ dr, rtol=1e-3, atol=1e-3)
    first = _table(md, "| TDB s after the epoch |")[0]
    assert float(first[0]) == 0.0
    assert np.allclose([float(v) for v in first[4:7]], _rsw(np.array(new["values"])) @ dr, rtol=1e-5)


def test_envelope_of_a_rank_one_covariance_is_the_propagated_error(reports):
    """P0 = d d^T with the estimate = truth + d: at every tabulated time (the arc's first, middle and last
    sample) the STM-propagated 1-sigma of each RSW component equals the size of that component of the
    non-linearly propagated error (to second order in d: 1e-3 relative here), and the error grows
    away from the epoch (the comparison is not trivial)."""
    out, _, old = reports
    rows = _table((out / "old" / "report.md").read_text(), "| TDB s after the epoch |")
    assert [float(r[0]) for r in rows] == [0.0, 10800.0, ARC_S]
    for r in rows:
        sig = np.array([float(v) for v in r[1:4]])
        err = np.array([float(v) for v in r[4:7]])
        assert np.allclose(sig, np.abs(err), rtol=1e-3, atol=1e-3), r
    assert np.linalg.norm([float(v) for v in rows[-1][4:7]]) > 3 * np.linalg.norm(old["values"][:3] - X_TRUE[:3])


def test_without_truth_the_envelope_alone(reports):
    """Without --truth: the same 1-sigma along the arc as with it (the covariance does not depend on the
    truth), no error columns, no truth section; the figures are there."""
    out, *_ = reports
    md = (out / "bare" / "report.md").read_text()
    assert "Against the truth" not in md and "estimate minus the truth" not in md
    bare = _table(md, "| TDB s after the epoch |")
    full = _table((out / "new" / "report.md").read_text(), "| TDB s after the epoch |")
    assert [len(r) for r in bare] == [4] * 3
    assert [r[:4] for r in full] == bare
    for f in ("egress_residuals", "position_error", "covariance_ellipses"):
        assert (out / "bare" / f"{f}.png").stat().st_size > 10000


def test_residual_table_per_night_and_slit(reports):
    out, new, _ = reports
    res = new["egress_residuals"]
    rows = _table((out / "new" / "report.md").read_text(), "| night | slit |")
    day, slit, r = np.array(res["day"]), np.array(res["slit"]), np.array(res["residual_us"])
    assert len(rows) == 6 + 3
    for night, s, n, mean, rms in rows:
        on = (slit == int(s)) & ((day == night) if night != "all" else True)
        assert int(n) == on.sum()
        assert float(mean) == pytest.approx(r[on].mean(), abs=1e-3)
        assert float(rms) == pytest.approx(np.sqrt(np.mean(r[on] ** 2)), abs=1e-3)


def test_orbit_options_and_reader(reports, tmp_path, capsys):
    """--labels/--tape do not apply to an orbit; an attitude solution still needs --tape; a malformed
    egress_residuals block is refused by the reader (exit 2, the file and the key named)."""
    from spintrack.filters.io.orbit_solution import OrbitSolution
    from spintrack.models.errors import InputError

    out, new, _ = reports
    assert main(["report", str(out / "new.json"), "--plots", str(tmp_path / "a"), "--tape", "x.csv"]) == 2
    assert "--tape does not apply to an orbit" in capsys.readouterr().err
    sol = tmp_path / "sol.json"
    sol.write_text(json.dumps({"format": "spintrack-solution/1"}))
    assert main(["report", str(sol), "--plots", str(tmp_path / "b")]) == 2
    assert "--tape is required" in capsys.readouterr().err
    bad = json.loads(json.dumps(new))
    bad["egress_residuals"]["slit"] = bad["egress_residuals"]["slit"][:-1]
    with pytest.raises(InputError, match="egress_residuals.slit has 59 entries"):
        OrbitSolution.from_json(bad, path="bad.json")
    bad["egress_residuals"]["slit"] = [4] * 60
    with pytest.raises(InputError, match=r"egress_residuals.slit\[0\] must be 1, 2 or 3"):
        OrbitSolution.from_json(bad, path="bad.json")
    assert OrbitSolution.from_json(new).to_json() == new


def test_vector_copies_of_every_figure_on_request(reports):
    """``report --vector svg|pdf`` (issue 18, house style: SVG/PDF on request; the fixture's "bare" report
    asked for SVG, "old" for PDF): beside every PNG a vector file of the same figure, its page the PNG's
    size in points (pixels / 200 dpi x 72, read from the PNG with PIL and from the SVG's width/height or
    the PDF's MediaBox, not from matplotlib); without the option ("new") no vector file is written."""
    import re as _re

    from PIL import Image

    out, _, _ = reports
    for folder, fmt in (("bare", "svg"), ("old", "pdf")):
        plots = out / folder
        pngs = sorted(plots.glob("*.png"))
        assert len(pngs) >= 2 and sorted(plots.glob(f"*.{fmt}")) == [p.with_suffix(f".{fmt}") for p in pngs]
        for png in pngs:
            with Image.open(png) as img:
                w_pt, h_pt = (n / 200.0 * 72.0 for n in img.size)
            data = png.with_suffix(f".{fmt}").read_bytes()
            if fmt == "svg":
                m = _re.search(rb'<svg[^>]*\swidth="([\d.]+)pt"\s+height="([\d.]+)pt"', data)
            else:
                assert data.startswith(b"%PDF-")
                m = _re.search(rb"/MediaBox\s*\[\s*0\s+0\s+([\d.]+)\s+([\d.]+)\s*\]", data)
            assert m, png.name
            assert abs(float(m[1]) - w_pt) < 0.5 and abs(float(m[2]) - h_pt) < 0.5, (png.name, m[1], m[2], w_pt, h_pt)
    assert not list((out / "new").glob("*.svg")) and not list((out / "new").glob("*.pdf"))
