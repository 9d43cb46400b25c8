"""Transcribed seed tables (data/tables, models/seed_tables.py).

The references are the seed itself: its printed totals, summary rows, cross
references between tables and the geometry of chapter 3. A wrong digit in a
transcription breaks at least one of these. Rows the seed itself prints
inconsistently are excluded by name, with the reason (data/tables/README.md),
and each test checks that an excluded row still misfits (no stale exclusions).
"""
from __future__ import annotations

import csv
import re
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest

from spintrack.models.errors import InputError
from spintrack.models import seed_tables
from spintrack.models.seed_tables import load_rows, load_table, table_metadata, table_path

MINE = ["table_2-I", "table_2-II", "table_3-III", "table_3-IV", "table_3-V", "table_3-V_sigma",
        "table_3-VI", "table_3-VII", "table_3-VIII", "table_4-II", "table_4-III", "figure_4-5",
        "figure_4-5_summary", "table_D-I"]
SEED = Path(__file__).resolve().parents[2] / "shared" / "seeds" / "001_bf28f4c9a2b9c5a7.txt"
ARCSEC = 3600.0


# --------------------------------------------------------------- provenance

def _seed_numbers(a: int, b: int) -> set[Decimal]:
    text = "\n".join(SEED.read_text(encoding="utf-8").split("\n")[a - 1:b])
    return {Decimal(tok) for tok in re.findall(r"(?<![\d.])-?\d*\.?\d+", text.replace("*", " "))}


# columns stored scaled: value = printed * 10**exp (README, "Scaling")
SCALED = {("table_3-VI", "sddot_deg_s2"): -3, ("table_3-VI", "sdddot_deg_s3"): -8,
          ("table_3-VII", "sddot_deg_s2"): -4, ("table_3-VII", "sdddot_deg_s3"): -8}
# label columns that name the printed layout (the slit a summary cell sits under)
LABELS = {("figure_4-5_summary", "slit")}


@pytest.mark.skipif(not SEED.is_file(), reason="shared/seeds not beside the repository")
@pytest.mark.parametrize("name", MINE)
def test_every_number_is_printed_in_the_cited_seed_lines(name):
    """Each numeric cell, undone of its stated scaling, occurs as a printed
    number within the `# source:` line range (independent raw csv read)."""
    path = table_path(name)
    lines = path.read_text(encoding="utf-8").split("\n")
    src = next(l for l in lines if l.startswith("# source:"))
    a, b = map(int, re.search(r"lines (\d+)-(\d+)", src).groups())
    printed = _seed_numbers(a, b)
    body = [l for l in lines if not l.startswith("#")]
    missing = []
    for row in csv.DictReader(body):
        for col, cell in row.items():
            if (name, col) in LABELS or cell in ("", "true", "false") or not re.fullmatch(r"-?\d*\.?\d+(E-?\d+)?", cell):
                continue
            value = Decimal(cell).scaleb(-SCALED.get((name, col), 0))
            if value not in printed:
                missing.append((col, cell))
    assert not missing, f"{name}: not printed in seed lines {a}-{b}: {missing[:10]}"


@pytest.mark.parametrize("name", MINE)
def test_header_lines_and_loader_agree_with_plain_csv(name):
    meta = table_metadata(name)
    assert {"table", "source", "units"} <= set(meta), meta
    assert meta["source"].startswith("seeds/001_bf28f4c9a2b9c5a7.txt lines ")
    raw = [l for l in table_path(name).read_text(encoding="utf-8").split("\n") if not l.startswith("#")]
    rows = list(csv.DictReader(raw))
    table = load_table(name)
    assert len(table) == len(rows) and list(table.dtype.names) == list(rows[0])
    for rec, row in zip(load_rows(name), rows):
        for col, cell in row.items():
            got = rec[col]
            if isinstance(got, float):
                assert (np.isnan(got) and cell == "") or got == float(cell), (name, col, cell, got)
            elif isinstance(got, bool):
                assert got == (cell == "true"), (name, col, cell)
            else:
                assert str(got) == cell, (name, col, cell, got)


# --------------------------------------------------------------- Table 4-II

def test_table_4_II_row_and_column_totals():
    t = load_table("4-II")
    data, totals = t[t["kind"] == "data"], t[t["kind"] == "totals"]
    row_sum = data["slit1"] + data["slit2"] + data["slit3"]
    bad = [(int(r["day"]), r["time_from"]) for r, s in zip(data, row_sum) if s != r["total"]]
    assert not bad, f"rows whose total != slit1+slit2+slit3: {bad}"
    kept = data[~data["filtered"]]
    assert len(totals) == 1 and data["filtered"].sum() == 1
    for col, printed in zip(("slit1", "slit2", "slit3", "total"), (4303, 7483, 7486, 19272)):
        assert totals[col][0] == printed
        assert kept[col].sum() == printed, f"{col}: sum of unstarred rows {kept[col].sum()} != {printed}"


def test_table_4_II_data_sets_are_contiguous_each_day():
    t = load_table("4-II")
    t = t[t["kind"] == "data"]
    for day in np.unique(t["day"]):
        r = t[t["day"] == day]
        assert r["set_first"][0] == 1, day
        assert np.all(r["set_first"][1:] == r["set_last"][:-1] + 1), (day, r["set_first"], r["set_last"])


# --------------------------------------------------------------- Figure 4-5

def _summary():
    s = load_table("figure_4-5_summary")
    return {(r["statistic"], r["quantity"], r["slit"]): float(r["value"]) for r in s}


def test_figure_4_5_summary_rows_match_the_listing():
    f = load_table("figure_4-5")
    s = _summary()
    assert np.array_equal(f["scan"], np.arange(-1, 29))
    averages = {}
    for k in "123":
        time, width = f[f"slit{k}_time_s"], f[f"slit{k}_width_us"]
        ok = ~np.isnan(time)
        assert np.array_equal(ok, ~np.isnan(width)), f"slit {k}: time and width not missing together"
        time, width = time[ok], width[ok]
        assert s[("Transits", "count", k)] == len(time)
        # times printed to 1 us; the program averaged and spread the unrounded
        # values and truncated: allow one printed unit.
        dt = s[("Average", "time", k)] - time.mean()
        assert abs(dt) < 1e-6 + 1e-12, f"slit {k} average time off by {dt * 1e6:.3f} us"
        dw = s[("Average", "width", k)] - width.mean()
        assert -1 < dw <= 0, f"slit {k} average width {s[('Average', 'width', k)]} vs mean {width.mean():.2f}"
        assert s[("Smallest", "time", k)] == time.min() and s[("Largest", "time", k)] == time.max()
        assert s[("Smallest", "width", k)] == width.min() and s[("Largest", "width", k)] == width.max()
        assert s[("Spread", "width", k)] == width.max() - width.min()
        ds = s[("Spread", "time", k)] - (time.max() - time.min())
        assert abs(ds) < 1e-6 + 1e-12, f"slit {k} time spread off by {ds * 1e6:.3f} us"
        averages[k] = s[("Average", "time", k)]
        # Midpoint = pulse centre = trailing edge - width/2
        dm = s[("Midpoint", "time", k)] - (averages[k] - s[("Average", "width", k)] * 1e-6 / 2)
        assert abs(dm) < 1e-6, f"slit {k} midpoint off by {dm * 1e6:.3f} us"
    d1, d2 = averages["2"] - averages["1"], averages["3"] - averages["2"]
    assert s[("Difference", "time", "2-1")] == pytest.approx(d1, abs=1e-10)
    assert s[("Difference", "time", "3-2")] == pytest.approx(d2, abs=1e-10)
    assert s[("Difference", "time", "(3-2)-(2-1)")] == pytest.approx(d2 - d1, abs=1e-10)
    assert table_metadata("figure_4-5")["period_s"] == "0.565060"


# --------------------------------------------------------------- Tables 3-VI / 3-VII

# (day, column) pairs where Table 3-VII is NOT the rounded mean of the day's
# Table 3-VI rows (data/tables/README.md, "3-VII against 3-VI").
NOT_THE_MEAN = {
    (269, "sddot_deg_s2"): "printed 1.0e-4, mean 1.167e-4",
    (269, "sdddot_deg_s3"): "printed -1.2e-8, mean -1.253e-8",
    (270, "sdddot_deg_s3"): "printed 1.6e-8, mean 0.29e-8",
    (271, "xi1_deg"): "printed 179.324, mean 179.32495",
    (271, "sdot_deg_s"): "printed 637.7599, mean 636.9499: misprint?",
    (271, "sddot_deg_s2"): "printed 1.1e-4, mean 1.415e-4",
    (271, "sdddot_deg_s3"): "printed -3.7e-8, mean -4.62e-8",
    (271, "epsilon_deg"): "printed 0.410, mean 0.41275",
    (272, "sigma_deg"): "printed 84.173, mean 84.17381",
    (273, "xi1_deg"): "printed 179.306, mean 179.30782",
    (273, "xi2_deg"): "printed -0.806, mean -0.80702",
    (276, "sdot_deg_s"): "printed 636.9226, mean 636.89996",
    (276, "sddot_deg_s2"): "printed 1.1e-4, mean 1.473e-4",
    (276, "sdddot_deg_s3"): "printed -4.4e-8, mean -2.88e-8",
    (276, "sigma_deg"): "printed 84.178, mean 84.17991",
    (277, "sddot_deg_s2"): "printed 1.2e-4, mean 1.284e-4",
}
# half a unit of 3-VII's last printed digit
HALF_UNIT = {"xi1_deg": 5e-4, "xi2_deg": 5e-4, "sdot_deg_s": 5e-5, "sddot_deg_s2": 5e-6,
             "sdddot_deg_s3": 5e-10, "epsilon_deg": 5e-4, "sigma_deg": 5e-4}


def _day(table, day):
    return table[table["day"] == day]


def test_table_3_VII_day_249_sdddot_is_mean_of_3_VI_rows():
    vi, vii = load_table("3-VI"), load_table("3-VII")
    rows = _day(vi, 249)["sdddot_deg_s3"]
    assert np.allclose(rows * 1e8, [-7.28640, -5.42379, -2.99884], atol=0, rtol=1e-12)
    printed = _day(vii, 249)["sdddot_deg_s3"][0]
    assert printed == pytest.approx(-5.2e-8, rel=1e-12)
    assert abs(rows.mean() - printed) <= 0.05e-8, f"mean {rows.mean():.4e} vs printed {printed:.1e}"


def test_table_3_VII_day_269_xi1_is_mean_of_3_VI_rows():
    vi, vii = load_table("3-VI"), load_table("3-VII")
    mean = _day(vi, 269)["xi1_deg"].mean()
    printed = _day(vii, 269)["xi1_deg"][0]
    assert abs(mean - printed) <= 0.001, f"mean {mean:.5f} vs printed {printed}"


def test_table_3_VII_is_rounded_mean_of_3_VI_except_documented_pairs():
    vi, vii = load_table("3-VI"), load_table("3-VII")
    misfits = {}
    for day in np.unique(vi["day"]):
        rows, printed = _day(vi, day), _day(vii, day)[0]
        assert not printed["gamma_fixed"] or printed["gamma_deg"] == -11.102
        for col, half in HALF_UNIT.items():
            diff = rows[col].mean() - printed[col]
            if abs(diff) > half * (1 + 1e-9):
                misfits[(int(day), col)] = diff / half
    unexpected = {k: v for k, v in misfits.items() if k not in NOT_THE_MEAN}
    stale = set(NOT_THE_MEAN) - set(misfits)
    assert not unexpected, f"new misfits (mean - printed, in half units): {unexpected}"
    assert not stale, f"documented misfits that now fit: {stale}"


def test_table_3_VII_days_73_to_96_repeat_table_3_V():
    v, vii = load_table("3-V"), load_table("3-VII")
    for day in (73, 95, 96):
        a, b = _day(v, day)[0], _day(vii, day)[0]
        for col in ("xi1_deg", "xi2_deg", "sdot_deg_s", "sddot_deg_s2", "gamma_deg", "epsilon_deg",
                    "sigma_deg", "ra_deg", "dec_deg"):
            assert a[col] == pytest.approx(b[col], rel=1e-12, abs=1e-15), (day, col, a[col], b[col])
    r97 = _day(v, 97)
    assert abs(r97["dec_deg"].mean() - _day(vii, 97)["dec_deg"][0]) <= 5e-4
    # known misprint: 3-VII 97e alpha 79.283, the Day-97 rows average 79.183
    assert abs(r97["ra_deg"].mean() - 79.183) <= 5e-4
    assert _day(vii, 97)["ra_deg"][0] == 79.283


def test_table_3_VII_flags_and_missing_rows():
    t = load_table("3-VII")
    assert list(t["day"][~t["solution"]]) == [132, 133, 134, 135]
    assert np.all(np.isnan(t["xi1_deg"][~t["solution"]]))
    assert np.isnan(_day(t, 131)["ra_deg"][0]) and np.isnan(_day(t, 131)["dec_deg"][0])
    # every eclipse day from 249 on solves sddot; sdddot is free except on 263
    late = t[t["day"] >= 249]
    assert np.all(late["eclipse"])
    assert list(late["day"][late["sdddot_fixed"]]) == [263, 278]
    # a fixed value is exactly the nominal slit set of its epoch
    fixed = t[t["gamma_fixed"]]
    assert set(np.round(fixed["gamma_deg"], 4)) == {-11.087, -11.102, -11.094}
    # 3-VII lists sddot positive and sdddot mostly negative (text lines 1431, 1466)
    free = t[t["solution"] & ~t["sddot_fixed"]]
    assert np.all(free["sddot_deg_s2"] > 0)


# --------------------------------------------------------------- spin axis on the sky

def _k3(xi1_deg, xi2_deg):
    """Spin axis = third row of H (formats.md section 1)."""
    x1, x2 = np.radians(xi1_deg), np.radians(xi2_deg)
    return np.stack([np.sin(x2), -np.sin(x1) * np.cos(x2), np.cos(x1) * np.cos(x2)], -1)


def _east_north_arcsec(table):
    """Offset of k3(xi) from the printed (alpha, delta), east and north, arcsec."""
    k = _k3(table["xi1_deg"], table["xi2_deg"])
    a, d = np.radians(table["ra_deg"]), np.radians(table["dec_deg"])
    east = np.stack([-np.sin(a), np.cos(a), 0 * a], -1)
    north = np.stack([-np.sin(d) * np.cos(a), -np.sin(d) * np.sin(a), np.cos(d)], -1)
    return (np.degrees((k * east).sum(-1)) * ARCSEC, np.degrees((k * north).sum(-1)) * ARCSEC)


# rounding xi to 0.001 deg: <= 0.0005*sqrt(2) deg = 2.55"; delta to 0.001: 1.8";
# alpha to 0.01 deg at |delta| >= 88.9: <= 0.005 deg * cos(88.9) = 0.35"
XI_ROUND, DEC_ROUND, RA_ROUND = 0.0005 * np.sqrt(2) * ARCSEC, 0.0005 * ARCSEC, 0.35
SKY_BOUND = XI_ROUND + DEC_ROUND + RA_ROUND


@pytest.mark.parametrize("name, excluded", [
    ("3-III", {5: "xi2 0.119 misprint (0.112 fits alpha/delta)"}),
    ("3-V", {}),
])
def test_spin_axis_xi_matches_alpha_delta(name, excluded):
    t = load_table(name)
    east, north = _east_north_arcsec(t)
    sep = np.hypot(east, north)
    key = t.dtype.names[0]
    bad = {int(r[key]): round(float(s), 1) for r, s in zip(t, sep) if s > SKY_BOUND}
    assert set(bad) == set(excluded), f"{name}: offsets > {SKY_BOUND:.1f}\" (arcsec): {bad}"
    worst = max(s for r, s in zip(t, sep) if int(r[key]) not in excluded)
    assert worst <= SKY_BOUND, f"{name} worst {worst:.1f}\""


def test_table_3_VII_spin_axis_on_the_sky():
    """Days < 151: within rounding. From Day 151 on the printed delta is
    0.0006-0.0016 deg less negative than H gives (shared/README): allow that in
    the north component only; the east component stays at rounding."""
    t = load_table("3-VII")
    t = t[~np.isnan(t["ra_deg"])]
    east, north = _east_north_arcsec(t)
    misprints = {97: "alpha 79.283", 270: "alpha 219.45"}
    bad = {}
    for r, e, n in zip(t, east, north):
        day = int(r["day"])
        if day < 151:
            ok = np.hypot(e, n) <= SKY_BOUND
        else:
            ok = abs(e) <= XI_ROUND + RA_ROUND and -(XI_ROUND + DEC_ROUND + 0.0016 * ARCSEC) <= n <= XI_ROUND + DEC_ROUND
        if not ok:
            bad[day] = (round(float(e), 1), round(float(n), 1))
    assert set(bad) == set(misprints), f"(east, north) arcsec off: {bad}"


# --------------------------------------------------------------- Table 4-III

def test_table_4_III_period_is_360_over_spin_rate():
    t = load_table("4-III")
    expected = 360.0 / t["spin_rate_deg_s"]
    # period printed to 1e-6 s, spin rate to 1e-4 deg/s
    tol = 0.5e-6 + 360.0 / t["spin_rate_deg_s"] ** 2 * 0.5e-4
    diff = t["period_s"] - expected
    worst = int(np.argmax(np.abs(diff)))
    msg = (f"worst Day {t['day'][worst]} {t['time'][worst]}: {diff[worst] * 1e6:+.3f} us "
           f"(tolerance {tol[worst] * 1e6:.3f} us)")
    assert np.all(np.abs(diff) <= tol), msg
    assert np.all(np.abs(diff) <= 2e-6), msg
    assert all(re.fullmatch(r"(\d+|Venus)(;(\d+|Venus))*", s) for s in t["stars_used"])


# --------------------------------------------------------------- Tables 3-III / 3-IV

def test_table_3_III_cases_with_common_initial_time():
    """Cases 2, 4 and 3, 5 share the initial time (text line 1262); for small
    theta only psi0 + phi0 is defined, so it must agree; the variation of the
    angles is 'about one minute of arc' (line 1276): allow two."""
    iii, iv = load_table("3-III"), load_table("3-IV")
    for a, b in ((2, 4), (3, 5)):
        assert iv["t_begin_s"][a - 1] == iv["t_begin_s"][b - 1]
        sa = iii["psi0_deg"][a - 1] + iii["precession0_deg"][a - 1]
        sb = iii["psi0_deg"][b - 1] + iii["precession0_deg"][b - 1]
        d = (sa - sb + 180) % 360 - 180
        assert abs(d) <= 2 / 60, f"cases {a},{b}: psi0+phi0 differ by {d * 60:.2f} arcmin"
    assert list(iv["t_begin_s"]).count(iv["t_begin_s"][0]) == 1


def test_table_3_III_total_spin_rate_and_inertia_ratio():
    t = load_table("3-III")
    total = t["psidot_deg_s"] + t["precession_rate_deg_s"]
    # case 5: precession rate 594.451 looks misprinted (598.451 gives case 3's 576.006)
    spread = {int(c): round(float(s), 3) for c, s in zip(t["case"], total) if abs(s - np.median(total)) > 0.2}
    assert spread == {5: 572.006}, f"psidot + precession rate off the median: {spread}"
    theta = np.radians(t["theta_deg"])
    ratio = t["precession_rate_deg_s"] * np.cos(theta) / (t["psidot_deg_s"] + t["precession_rate_deg_s"] * np.cos(theta))
    # eq. (5) text: 1.023 <= A/C <= 1.040 "for each of the six cases"; case 1 gives 1.0195
    outside = {int(c): round(float(r), 4) for c, r in zip(t["case"], ratio) if not 1.0225 <= r <= 1.0405}
    assert outside == {1: 1.0195}, f"A/C outside the text's range: {outside}"


# --------------------------------------------------------------- Table 3-V text spreads

def test_table_3_V_day_97_spreads_printed_in_the_text():
    """Lines 1308-1312: max - min of the three Day-97 solutions, arcsec."""
    r = _day(load_table("3-V"), 97)

    def spread(col):
        return (r[col].max() - r[col].min()) * ARCSEC
    for col, printed in (("xi1_deg", 21.6), ("dec_deg", 21.6), ("xi2_deg", 14.4),
                         ("gamma_deg", 95.4), ("epsilon_deg", 36.0)):
        assert spread(col) == pytest.approx(printed, abs=0.05), (col, spread(col))
    assert spread("sddot_deg_s2") == pytest.approx(0.036, abs=1e-9)   # printed ".03"
    assert spread("sigma_deg") == pytest.approx(1584 / 10, abs=0.05)  # printed "1,584": decimal slip


# --------------------------------------------------------------- Table D-I / 2-I / 2-II

def test_table_D_I_weighted_gamma():
    """Line 3028: mean 9-unknown Gamma, Day 263 weighted 5 to Day 96's 1: 11.0967 (sign dropped)."""
    t = load_table("D-I")
    nine = t[np.char.startswith(t["solution_type"], "9 unknown")]
    w = np.where(nine["day"] == 263, 5.0, 1.0)
    mean = (w * nine["gamma_deg"]).sum() / w.sum()
    assert abs(mean - (-11.0967)) <= 0.5e-4, f"weighted Gamma {mean:.5f}"
    assert np.all(t["n_solutions"][~np.isnan(t["xi1_spread_deg"])] == 5)


def test_table_2_I_slit_symmetry():
    """The centre slit bisects the outer slits (Fig. 3-3): its scan separation
    from the Moon is the mean of the outer ones, and the outer slits see a star
    at the same off-axis angle (equal instrument magnitude)."""
    t = load_table("2-I")
    assert np.all(np.diff(t["detection_frequency"]) < 0)  # printed in decreasing frequency
    for star in (16, 17, 81):
        r = {int(x["slit"]): x for x in t[t["star"] == star]}
        mid = (r[1]["scan_separation_from_moon_deg"] + r[3]["scan_separation_from_moon_deg"]) / 2
        assert abs(r[2]["scan_separation_from_moon_deg"] - mid) <= 0.05 + 1e-9, (star, mid)
        assert r[1]["instrument_magnitude"] == r[3]["instrument_magnitude"], star
    antares_2i = t[(t["star"] == 16) & (t["slit"] == 2)]["instrument_magnitude"][0]
    ii = load_table("2-II")
    assert ii[ii["star_name"] == "Antares"]["instrument_magnitude"][0] == round(antares_2i, 1)


# --------------------------------------------------------------- loader

def _write(folder: Path, name: str, text: str) -> None:
    (folder / "tables").mkdir(exist_ok=True)
    (folder / "tables" / name).write_text(text, encoding="utf-8")


def test_loader_names_types_and_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("SPINTRACK_DATA", str(tmp_path))
    head = "# table: C-I\n# source: seeds/x lines 1-2\n# units: mag\n#   continued units\n"
    _write(tmp_path, "table_C-I.csv", head + "# dtype: code=str\nstar,code,v,flag,name\n1,07,-1.46,true,a\n2,12,,false,b\n")
    for name in ("C-I", "table_C-I", "Table C-I", "table_C-I.csv"):
        assert seed_tables.table_path(name).name == "table_C-I.csv"
    t = seed_tables.load_table("C-I")
    assert t.dtype["star"] == np.int64 and t.dtype["v"] == np.float64 and t.dtype["flag"] == np.bool_
    assert list(t["code"]) == ["07", "12"] and np.isnan(t["v"][1]) and t["v"][0] == -1.46
    assert seed_tables.table_metadata("C-I")["units"] == "mag continued units"
    with pytest.raises(FileNotFoundError):
        seed_tables.load_table("C-IX")
    _write(tmp_path, "table_bad.csv", head + "a,b\n1,2\n3\n")
    with pytest.raises(InputError, match=r"table_bad\.csv:7"):
        seed_tables.load_table("bad")
    _write(tmp_path, "table_nohead.csv", "# table: x\n# units: y\na\n1\n")
    with pytest.raises(InputError, match="source"):
        seed_tables.load_table("nohead")
    _write(tmp_path, "table_nan.csv", head + "# dtype: a=float\na\nnan\n")
    with pytest.raises(InputError, match="not a float"):
        seed_tables.load_table("nan")


@pytest.mark.parametrize("name", ["C-I", "C-II"])
def test_loader_reads_appendix_c_tables_if_present(name):
    try:
        path = table_path(name)
    except FileNotFoundError:
        pytest.skip(f"{name} not transcribed yet")
    t = load_table(name)
    assert len(t) > 0 and table_metadata(name)["table"] == name, path
