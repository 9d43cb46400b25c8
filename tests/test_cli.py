"""The spintrack command: contract of spec/cli.md (outputs, exit codes, no partial files)."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from spintrack.filters.cli.command import main
from spintrack.filters.io.config import load_config, parse_config
from spintrack.models.errors import InputError
from spintrack.filters.io.tape_reader import read_tape
from spintrack.models.paths import data_dir

ROOT = Path(__file__).resolve().parent.parent


def test_help_is_fast_and_does_not_import_jax():
    code = ("import sys, time; t = time.perf_counter(); from spintrack.filters.cli.command import main; "
            "import contextlib, io\n"
            "with contextlib.redirect_stdout(io.StringIO()): rc = main(['--help'])\n"
            "print(rc, 'jax' in sys.modules, 'skyfield' in sys.modules, time.perf_counter() - t)")
    started = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    wall = time.perf_counter() - started
    rc, jax_loaded, skyfield_loaded, _ = out.stdout.split()
    assert rc == "0" and jax_loaded == "False" and skyfield_loaded == "False"
    assert wall < 1.5, f"spintrack --help took {wall:.2f} s (limit 1.5 s)"


def test_simulate_writes_tape_and_truth(tmp_path, capsys):
    tape, truth = tmp_path / "t.csv", tmp_path / "t.json"
    rc = main(["simulate", "ats3-day269", "--seed", "3", "--sets", "2", "--out", str(tape), "--truth", str(truth)])
    assert rc == 0
    read = read_tape(tape)
    doc = json.loads(truth.read_text())
    assert doc["format"] == "spintrack-truth/1" and doc["frame"] == "ICRF"
    assert len(doc["rows"]) == len(read)
    assert set(np.unique(read.set_id)) == {1, 2}
    for key in ("xi1_deg", "xi2_deg", "ra_deg", "dec_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2",
                "sdddot_deg_s3", "gamma_deg", "sigma_deg", "epsilon_deg"):
        assert key in doc["parameters"]
    assert 0 <= doc["parameters"]["s0_deg"] < 360
    # rows labelled as the tape says: sun rows are "Sun", noise rows null
    kinds = read.kind
    assert all(r["source"] == "Sun" for r, k in zip(doc["rows"], kinds) if k == "sun")
    assert "regularly detected" in capsys.readouterr().err


def test_unknown_scenario_exit_2_and_no_output(tmp_path, capsys):
    out = tmp_path / "x.csv"
    rc = main(["simulate", "no-such-scenario", "--seed", "1", "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no-such-scenario" in err and "unknown scenario" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_usage_errors_exit_2(tmp_path, capsys):
    assert main(["simulate", "ats3-day269", "--out", str(tmp_path / "x.csv")]) == 2  # --seed missing
    assert main(["simulate", "ats3-day269", "--seed", "1", "--sets", "0", "--out", str(tmp_path / "x.csv")]) == 2
    assert main(["frobnicate"]) == 2
    assert list(tmp_path.iterdir()) == []


def test_bad_scenario_file_names_line(tmp_path, capsys):
    text = (data_dir() / "scenarios" / "ats3-day269.toml").read_text()
    lines = text.splitlines()
    index = next(i for i, l in enumerate(lines) if l.startswith("xi2_deg"))
    lines.insert(index + 1, "xi3_deg = 1.0")
    bad = tmp_path / "bad.toml"
    bad.write_text("\n".join(lines) + "\n")
    rc = main(["simulate", str(bad), "--seed", "1", "--out", str(tmp_path / "x.csv")])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"{bad}:{index + 2}:" in err and "xi3_deg" in err


def test_config_bundled_files_load():
    for path in sorted((data_dir() / "sensors").glob("*.toml")):
        config = load_config(path)
        if config.sensor.type == "sun-earth":  # Explorer XI: 10 rpm = 6 s (seed 000)
            assert config.search.period_min_s < 6.0 < config.search.period_max_s
            assert config.orbit.orbit().a_km == 7008.0  # 220 x 1040 km above r0 = 6378 km
            continue
        config = load_config(path)
        assert config.sensor.gamma_deg == -11.102  # Appendix D
        assert config.search.period_min_s < config.search.period_max_s


def test_version_prints_the_installed_distribution_version(capsys):
    """The reference: the installed distribution's metadata (pip's record of pyproject's version)."""
    from importlib.metadata import version

    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"spintrack {version('spintrack')}\n"
    out = subprocess.run([sys.executable, "-m", "spintrack", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout == f"spintrack {version('spintrack')}\n"


def test_bundled_configuration_names_work_from_any_directory(tmp_path, monkeypatch, capsys):
    """--config ats3-scns is data/sensors/ats3-scns.toml (the reference: that file, read by path)."""
    monkeypatch.chdir(tmp_path)
    names = sorted(p.stem for p in (ROOT / "data" / "sensors").glob("*.toml"))
    assert {"ats3-scns", "explorer11"} <= set(names)
    for name in names:
        by_path = load_config(ROOT / "data" / "sensors" / f"{name}.toml")
        for spelled in (name, f"{name}.toml"):
            by_name = load_config(spelled)
            assert Path(by_name.path).resolve() == (ROOT / "data" / "sensors" / f"{name}.toml").resolve()
            assert by_name.sensor == by_path.sensor and by_name.search == by_path.search
    # a file of that name in the current directory wins over the bundled one
    Path("ats3-scns.toml").write_text('[sensor]\ntype = "slit-scanner"\ngamma_deg = -11.0\n')
    assert load_config("ats3-scns.toml").sensor.gamma_deg == -11.0
    assert load_config("ats3-scns").sensor.gamma_deg == -11.102
    # a command: identify a simulated tape with the bundled name, from the temporary directory
    assert main(["simulate", "ats3-day269", "--seed", "1", "--sets", "1", "--quiet", "--out", "t.csv"]) == 0
    assert main(["identify", "t.csv", "--config", "ats3-scns", "--out", "ids.csv"]) == 0
    assert Path("ids.csv").is_file()
    # an unknown name: exit 2, the bundled names listed, nothing written
    capsys.readouterr()
    assert main(["identify", "t.csv", "--config", "ats3-scnz", "--out", "bad.csv"]) == 2
    err = capsys.readouterr().err
    assert "ats3-scnz" in err and all(name in err for name in names)
    assert not Path("bad.csv").exists()
    # a path with a folder is never looked up among the bundled ones
    with pytest.raises(InputError, match="no such file"):
        load_config(Path("sub") / "ats3-scns.toml")


def test_config_spec_example_accepted():
    spec = (ROOT.parent / "shared" / "spec" / "formats.md")
    if not spec.exists():
        pytest.skip("../shared/spec not beside the checkout")
    text = spec.read_text()
    toml = text.split("```toml", 1)[1].split("```", 1)[0]
    config = parse_config(toml, "formats.md")
    assert config.sensor.sigma_deg == 84.437 and config.apriori.spin_axis_dec_deg == -89.5
    assert config.solve.free == ("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s")


@pytest.mark.parametrize("text,line,needle", [
    ('[sensor]\ngamma_deg = -11.1\nsigma_dge = 84.4\n', 3, "sigma_dge"),
    ('[sensr]\ngamma_deg = -11.1\n', 1, "sensr"),
    ('[sensor]\ngamma_deg = "x"\n', 2, "number"),
    ('[solve]\nfree = ["xi1_deg", "zeta"]\n', 2, "zeta"),
    ('[search]\nperiod_min_s = 0.6\nperiod_max_s = 0.5\n', 2, "period"),
    ('[apriori]\nspin_axis_ra_deg = 1.0\n', 1, "spin_axis_dec_deg"),
    ('frame = "B1950"\n', 1, "frame"),
    ('[sensor\n', 1, "TOML"),
])
def test_config_errors_name_file_and_line(text, line, needle):
    with pytest.raises(InputError) as info:
        parse_config(text, "cfg.toml")
    assert info.value.line == line and needle in str(info.value) and "cfg.toml" in str(info.value)


def test_outputs_are_readable_by_others(tmp_path):
    out = tmp_path / "t.csv"
    old = os.umask(0o022)
    try:
        assert main(["simulate", "ats3-day269", "--seed", "1", "--sets", "1", "--quiet", "--out", str(out)]) == 0
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644


def test_quiet_prints_nothing(tmp_path, capsys):
    assert main(["simulate", "ats3-day269", "--seed", "1", "--sets", "1", "--quiet", "--out", str(tmp_path / "t.csv")]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("entry,needle", [
    ('source = "HIP 32349"\nslit = "x"\nshift_us = 40.0', "slit must be 1, 2 or 3"),
    ('source = "HIP 32349"\nslit = 4\nshift_us = 40.0', "slit must be 1, 2 or 3"),
    ('source = 5\nslit = 3\nshift_us = 40.0', "source must be a string"),
    ('source = "HIP 32349"\nslit = 3', "needs exactly"),
])
def test_bad_timing_bias_exit_2_with_line(tmp_path, capsys, entry, needle):
    text = (data_dir() / "scenarios" / "ats3-day269.toml").read_text()
    n = len(text.splitlines())
    bad = tmp_path / "bias.toml"
    bad.write_text(text + "\n[[timing_bias]]\n" + entry + "\n")
    assert main(["simulate", str(bad), "--seed", "1", "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert needle in err and f"{bad}:{n + 2}:" in err, err
    assert not (tmp_path / "x.csv").exists()


def test_demo_runs_every_stage_and_checks_truth(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--seed", "7", "--sets", "2"]) == 0
    out = capsys.readouterr().out
    for name in ("tape.csv", "truth.json", "tape.scat", "summary.md", "plots/report.md", "plots-filter/nis.png"):
        assert (tmp_path / name).exists(), name
    assert "identical: True" in out
    for name in ("read back", "identify", "solve", "track", "report", "report (filter)"):
        assert f"\n{name}: PASS" in "\n" + out, (name, out)
    assert "demo: 6 of 6 checks PASS" in out
    # the batch report marks the truth and draws the axis set by set (solved by the report: the
    # solution has no per-set solutions), with the identification's labels (issue 18)
    md = (tmp_path / "plots" / "report.md").read_text()
    assert "Labels from labels ids.csv" in md and "Against the simulation truth" in md, md
    assert "spin axis of 2 data sets" in md, md
    doc = json.loads((tmp_path / "solution.json").read_text())
    truth = json.loads((tmp_path / "truth.json").read_text())["parameters"]
    # the verdict is the solution's: every free parameter within 4 sigma of the truth
    for key, sig in doc["sigma"].items():
        diff = doc["parameters"][key] - truth[key]
        diff = (diff + 180.0) % 360.0 - 180.0 if key == "s0_deg" else diff
        assert abs(diff) <= 4 * sig, key


def test_demo_truth_check_fails_beyond_four_sigma(tmp_path):
    """The demo's verdict: 3.9 sigma off passes, 4.1 fails; a filter's NIS outside its gated bounds fails."""
    from types import SimpleNamespace

    from spintrack.filters.cli.demo import _truth_check
    from spintrack.filters.io.solution import minimal_document, write_solution

    base = dict(xi1_deg=10.0, xi2_deg=-0.6, s0_deg=0.0, sdot_deg_s=636.9, gamma_deg=-11.1, sigma_deg=84.2,
                epsilon_deg=0.4)
    sim = SimpleNamespace(truth={"parameters": {**base, "s0_deg": 359.9}})
    path = tmp_path / "s.json"
    for z, ok in ((3.9, True), (4.1, False)):
        doc = minimal_document("1968-09-25T02:55:26.000000Z", {**base, "xi1_deg": 10.0 + z * 0.01},
                               sigma={"xi1_deg": 0.01, "s0_deg": 0.1}, free=["xi1_deg", "s0_deg"])
        write_solution(path, doc)
        assert _truth_check(path, sim)[1] is ok, z            # s0 0.0 vs 359.9: 1 sigma across the wrap
    doc = minimal_document("1968-09-25T02:55:26.000000Z", base, sigma={"xi1_deg": 0.01}, free=["xi1_deg"])
    doc["consistency"] = {"nis_mean": 1.2, "nis_gated_bounds95": [0.9, 1.1]}
    write_solution(path, doc)
    assert _truth_check(path, sim)[1] is False


@pytest.mark.parametrize("argv,victim", [
    (["solve", "T.csv", "--config", "C.toml", "--out", "T.csv"], "T.csv"),
    (["identify", "T.csv", "--config", "C.toml", "--out", "T.csv"], "T.csv"),
    (["solve", "T.csv", "--config", "C.toml", "--out", "C.toml"], "C.toml"),
    (["track", "T.csv", "--config", "C.toml", "--out", "./sub/../T.csv"], "T.csv"),
    (["export", "S.json", "--aem", "S.json"], "S.json"),
    (["simulate", "ats3-day269", "--seed", "1", "--sets", "1", "--out", "X.csv", "--truth", "X.csv"], None),
    (["solve", "T.csv", "--config", "C.toml", "--out", "O.json", "--aem", "O.json"], None),
])
def test_an_output_never_overwrites_an_input_or_another_output(argv, victim, tmp_path, monkeypatch, capsys):
    """Issue 16 item 3: an output path that resolves to an input (or to another output of the same call) is
    refused with exit 2 before anything is read or written. Reference: the files' bytes before the call."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    files = {"T.csv": "# format: spintrack-tape/1\n# epoch: 1968-09-25T02:55:26Z\nset,t,kind\n1,0.5,pulse\n",
             "C.toml": (data_dir() / "sensors" / "ats3-scns.toml").read_text(), "S.json": "{}\n"}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "refusing to overwrite" in err, err
    for name, text in files.items():
        assert (tmp_path / name).read_text() == text, f"{name} changed"
    assert not (tmp_path / "X.csv").exists() and not (tmp_path / "O.json").exists()
    if victim:
        assert victim in err
