"""A call's outputs are written together or not at all (issue 16, items 4 and 7).

References: the files on disk byte for byte before and after a failing call (no output, no temporary file,
every existing file unchanged), exit status 2 and the message naming the option or file and the reason for
bad input, exit status 1 for a full disk or a signal; the AEM sample counts against the arithmetic of the
cap (``floor(duration / step) + 1``).
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from spintrack.filters.cli.command import main
from spintrack.models import atomic
from spintrack.models.atomic import OutputError, OutputPathError, OutputSet
from spintrack.models.paths import data_dir

CONFIG = str(data_dir() / "sensors" / "ats3-scns.toml")
EPOCH = "1968-09-25T02:55:26.000000Z"


def _snapshot(folder: Path) -> dict:
    """Every file and folder under ``folder`` with its bytes (None for a folder)."""
    return {p.relative_to(folder).as_posix(): (None if p.is_dir() else p.read_bytes())
            for p in sorted(folder.rglob("*"))}


def _temps(folder: Path) -> list:
    return [p.name for p in folder.rglob("*") if p.name.endswith(".tmp") or p.name.endswith(".bak")]


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """A one-set tape, its truth and its batch solution (labels from the truth)."""
    d = tmp_path_factory.mktemp("outputs")
    tape, truth, sol = d / "t.csv", d / "t.json", d / "s.json"
    assert main(["simulate", "ats3-day269", "--seed", "5", "--sets", "1", "--quiet", "--out", str(tape),
                 "--truth", str(truth)]) == 0
    assert main(["solve", str(tape), "--config", CONFIG, "--truth", str(truth), "--out", str(sol), "--quiet"]) == 0
    return d, tape, truth, sol


def _solution_doc():
    from spintrack.filters.io.solution import minimal_document

    params = dict(xi1_deg=179.34, xi2_deg=-0.63, s0_deg=263.38, sdot_deg_s=636.94, sddot_deg_s2=1.3e-4,
                  gamma_deg=-11.1, sigma_deg=84.2, epsilon_deg=0.37)
    free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"]
    return minimal_document(EPOCH, params, sigma={k: 1e-3 for k in free}, free=free, n_used=100, n_pulses=120)


# ------------------------------------------------------------------ the mechanism (spintrack.models.atomic)
def test_set_is_all_or_nothing_on_an_exception(tmp_path):
    (tmp_path / "a.txt").write_text("old a")
    before = _snapshot(tmp_path)
    with pytest.raises(ZeroDivisionError):
        with OutputSet() as outputs:
            outputs.write_text(tmp_path / "a.txt", "new a")
            outputs.write_text(tmp_path / "b.txt", "new b")
            stage = outputs.directory(tmp_path / "plots")
            (stage / "x.png").write_bytes(b"png")
            assert len(_temps(tmp_path)) == 3          # staged beside their destinations, nothing renamed yet
            assert (tmp_path / "a.txt").read_text() == "old a"
            1 / 0
    assert _snapshot(tmp_path) == before
    with OutputSet() as outputs:
        outputs.write_text(tmp_path / "a.txt", "new a")
        outputs.write_text(tmp_path / "b.txt", "new b")
        (outputs.directory(tmp_path / "plots") / "x.png").write_bytes(b"png")
        outputs.reserve(tmp_path / "never.txt")        # declared, never written: left absent
    assert _snapshot(tmp_path) == {"a.txt": b"new a", "b.txt": b"new b", "plots": None, "plots/x.png": b"png"}
    with pytest.raises(OutputPathError, match="no/x.txt: the folder .*no does not exist"):
        atomic.write_text(tmp_path / "no" / "x.txt", "x")      # outside a command too: no folder is made
    assert not (tmp_path / "no").exists()


def test_existing_output_folder_is_merged_and_a_failed_rename_rolls_back(tmp_path, monkeypatch):
    (tmp_path / "plots").mkdir()
    (tmp_path / "plots" / "old.png").write_bytes(b"old")
    (tmp_path / "plots" / "x.png").write_bytes(b"old x")
    (tmp_path / "a.txt").write_text("old a")
    with OutputSet() as outputs:
        (outputs.directory(tmp_path / "plots") / "x.png").write_bytes(b"new x")
    assert _snapshot(tmp_path / "plots") == {"old.png": b"old", "x.png": b"new x"}
    before = _snapshot(tmp_path)
    real = os.replace
    calls = []

    def failing(src, dst):
        calls.append(Path(dst).name)
        if Path(dst).name == "b.txt":
            raise OSError(5, "Input/output error")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", failing)
    with pytest.raises(OutputError, match="b.txt: cannot write: Input/output error"):
        with OutputSet() as outputs:
            outputs.write_text(tmp_path / "a.txt", "new a")
            outputs.write_text(tmp_path / "b.txt", "new b")
    monkeypatch.setattr(os, "replace", real)
    assert calls[:2] == ["a.txt", "b.txt"]            # a.txt had been renamed: it got its old bytes back
    assert _snapshot(tmp_path) == before


def test_full_disk_is_exit_1_and_writes_nothing(tmp_path, monkeypatch, capsys):
    """A write that fails (ENOSPC) in the second output: exit 1, the file named, neither output written."""
    sol = tmp_path / "s.json"
    sol.write_text(json.dumps(_solution_doc()))
    before = _snapshot(tmp_path)
    real = os.fsync
    seen = []

    def fsync(fd):
        seen.append(fd)
        if len(seen) == 2:
            raise OSError(28, "No space left on device")
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    rc = main(["export", str(sol), "--aem", str(tmp_path / "p.aem"), "--covariance", str(tmp_path / "p.json"),
               "--duration", "10"])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "p.json: cannot write: No space left on device" in err and "internal error" not in err, err
    assert _snapshot(tmp_path) == before


def test_signal_discards_the_staged_outputs(tmp_path):
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(atomic.Aborted):
        with atomic.handle_signals(), OutputSet() as outputs:
            outputs.write_text(tmp_path / "a.txt", "a")
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
    assert _snapshot(tmp_path) == {}
    assert signal.getsignal(signal.SIGTERM) is previous        # the handler is the caller's again


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_signal_swallowed_on_the_way_up_still_stops_the_call(tmp_path, capsys, monkeypatch):
    """A signal whose Aborted is lost (raised in a finaliser, where Python only prints it; seen on 3.10):
    the next write to the discarded set raises Aborted again, and the CLI says "interrupted", exit 1."""
    class Finalised:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)        # the handler runs here; its Aborted cannot leave __del__

    def command(args):
        args.outputs.write_text(tmp_path / "a.txt", "a")
        Finalised()              # collected at once: the signal arrives inside __del__
        args.outputs.write_text(tmp_path / "b.txt", "b")
        return 0

    import spintrack.filters.cli.command as command_module

    parser = command_module._parser()
    real_parse = parser.parse_args

    def parse(argv):
        args = real_parse(["scenarios"])
        args.func = command
        return args

    parser.parse_args = parse
    monkeypatch.setattr(command_module, "_parser", lambda: parser)
    assert main(["scenarios"]) == 1
    err = capsys.readouterr().err
    assert "interrupted (SIGINT); no output written" in err, err
    assert _snapshot(tmp_path) == {}


def test_stale_temporary_files_are_removed_by_the_next_run(tmp_path, capsys):
    """A killed run's staged file (its process gone) and an older version's ``.NAME.XXXXXXXX.tmp`` are removed
    when the same output is written again; a live process's staged file and other files stay."""
    sol = tmp_path / "s.json"
    sol.write_text(json.dumps(_solution_doc()))
    dead, live = _dead_pid(), os.getppid()
    stale = [f".p.aem.spintrack-{dead}-0123abcd.tmp", ".p.aem.k2x9_q7z.tmp", f".plots.spintrack-{dead}-00ff00ff.tmp"]
    keep = [f".p.aem.spintrack-{live}-0123abcd.tmp", ".other.aem.k2x9_q7z.tmp", "notes.tmp"]
    for name in stale + keep:
        (tmp_path / name).write_text("partial")
    (tmp_path / stale[2]).unlink()
    (tmp_path / stale[2]).mkdir()
    (tmp_path / stale[2] / "residuals.png").write_bytes(b"partial")
    assert main(["export", str(sol), "--aem", str(tmp_path / "p.aem"), "--duration", "2"]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert not names & set(stale[:2]), names
    assert set(keep) <= names and "p.aem" in names
    with OutputSet() as outputs:
        outputs.directory(tmp_path / "plots")
    assert stale[2] not in {p.name for p in tmp_path.iterdir()}


# ------------------------------------------------------------------ the findings
def test_solve_aem_step_0_leaves_no_solution(solved, tmp_path, capsys):
    d, tape, truth, _ = solved
    out, aem = tmp_path / "o.json", tmp_path / "o.aem"
    rc = main(["solve", str(tape), "--config", CONFIG, "--truth", str(truth), "--out", str(out), "--aem", str(aem),
               "--aem-step", "0", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "--aem-step must be > 0, got 0.0" in err, err
    assert _snapshot(tmp_path) == {}


def _bad_covariance(src: Path, dst: Path):
    doc = json.loads(src.read_text())
    labels = doc["covariance"]["labels"]
    doc["covariance"] = {"labels": labels, "matrix": [[1e-6]]}      # one entry for a 9 x 9 block
    dst.write_text(json.dumps(doc))


def test_export_with_a_bad_covariance_leaves_no_aem(solved, tmp_path, capsys):
    d, tape, truth, sol = solved
    bad = tmp_path / "bad.json"
    _bad_covariance(sol, bad)
    before = _snapshot(tmp_path)
    rc = main(["export", str(bad), "--aem", str(tmp_path / "x.aem"), "--covariance", str(tmp_path / "x.cov.json"),
               "--tape", str(tape)])
    capsys.readouterr()
    assert rc in (1, 2)          # 2 once the solution's covariance is validated when read (issue 16, item 1)
    assert _snapshot(tmp_path) == before


def test_report_with_a_bad_covariance_leaves_no_png_and_no_report(solved, tmp_path, capsys):
    d, tape, truth, sol = solved
    bad = tmp_path / "bad.json"
    _bad_covariance(sol, bad)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "residuals.png").write_bytes(b"the last run's figure")
    before = _snapshot(tmp_path)
    for plots in ("new", "old"):
        rc = main(["report", str(bad), "--tape", str(tape), "--truth", str(truth), "--plots", str(tmp_path / plots),
                   "--config", CONFIG, "--quiet"])
        capsys.readouterr()
        assert rc in (1, 2)
        assert _snapshot(tmp_path) == before, plots


def test_report_writes_every_figure_and_the_summary_together(solved, tmp_path, capsys):
    d, tape, truth, sol = solved
    assert main(["report", str(sol), "--tape", str(tape), "--truth", str(truth), "--plots", str(tmp_path / "r"),
                 "--config", CONFIG, "--quiet"]) == 0
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == sorted(
        ["report.md", "residuals.png", "residual_means.png", "pulse_map.png", "sky_track.png"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


_DEFAULT_SIGINT_THEN_CLI = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
                            "sys.argv[0] = 'spintrack'; runpy.run_module('spintrack.filters.cli', run_name='__main__')")


def _export_script(sol, out, n):
    return [sys.executable, "-m", "spintrack.filters.cli", "export", str(sol), "--aem", str(out / "big.aem"),
            "--covariance", str(out / "big.cov.json"), "--duration", str(n), "--step", "1"]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_killed_run_leaves_no_output_and_no_temporary_file(tmp_path, signum):
    """SIGTERM / SIGINT to ``spintrack export`` while it computes (its outputs are staged before that):
    exit 1, no AEM, no companion, no temporary file."""
    sol = tmp_path / "s.json"
    sol.write_text(json.dumps(_solution_doc()))
    out = tmp_path / "out"
    out.mkdir()
    # 400,000 epochs (the AEM cap is 1e6): minutes of work even idle, so the signal always comes while it computes
    # a run started in the background by a non-interactive shell inherits SIGINT ignored (and then keeps it
    # ignored, as nohup asks): the child sets the default disposition first, as from a terminal
    # (a preexec_fn would fork the multithreaded test process)
    cmd = _export_script(sol, out, 400_000)
    proc = subprocess.Popen([cmd[0], "-c", _DEFAULT_SIGINT_THEN_CLI] + cmd[3:], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not _temps(out) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert _temps(out), "the outputs were not staged before the work"
    time.sleep(0.5)
    assert proc.poll() is None, "the export ended before the signal"
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    assert "no output written" in err, err
    assert _snapshot(out) == {}


def test_a_sigkilled_runs_temporary_files_go_with_the_next_run(tmp_path):
    sol = tmp_path / "s.json"
    sol.write_text(json.dumps(_solution_doc()))
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen(_export_script(sol, out, 400_000), stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while len(_temps(out)) < 2 and time.time() < deadline:
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    left = _temps(out)
    assert len(left) == 2 and all(f".spintrack-{proc.pid}-" in n for n in left), left
    assert main(_export_script(sol, out, 3)[3:]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["big.aem", "big.cov.json"]


def test_missing_output_folder_is_refused_before_any_work(tmp_path, capsys):
    started = time.perf_counter()
    rc = main(["simulate", "ats3-day269", "--seed", "1", "--out", str(tmp_path / "x.csv"), "--truth",
               str(tmp_path / "no" / "such" / "x.json")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"--truth {tmp_path}/no/such/x.json: the folder {tmp_path}/no/such does not exist" in err, err
    assert "simulating" not in err and time.perf_counter() - started < 5     # refused before the simulation
    rc = main(["report", "s.json", "--tape", "t.csv", "--plots", str(tmp_path / "no" / "plots")])
    err = capsys.readouterr().err
    assert rc == 2 and f"--plots {tmp_path}/no/plots: the folder {tmp_path}/no does not exist" in err, err
    (tmp_path / "afolder").mkdir()
    rc = main(["simulate", "ats3-day269", "--seed", "1", "--out", str(tmp_path / "afolder")])
    err = capsys.readouterr().err
    assert rc == 2 and f"--out {tmp_path}/afolder: is a folder, not a file" in err, err
    assert _snapshot(tmp_path) == {"afolder": None}


# ------------------------------------------------------------------ the caps (item 7)
def test_sample_count_cap_arithmetic():
    from spintrack.filters.io import ccsds

    assert ccsds.check_sampling(0.0, 999_999.0, 1.0) == 1_000_000 == ccsds.MAX_SAMPLES
    assert ccsds.sample_times(5.0, 10.0, 2.5).tolist() == [5.0, 7.5, 10.0, 12.5, 15.0]
    for bad in [(0.0, 1_000_000.0, 1.0), (0.0, 1e12, 1e-3), (0.0, float("inf"), 1.0), (0.0, float("nan"), 1.0),
                (float("inf"), 1.0, 1.0), (0.0, 1.0, 0.0), (0.0, 1.0, float("nan")), (0.0, 1.0, 1e-320),
                (4e9, 0.0, 1.0)]:
        with pytest.raises(ccsds.SamplingError):
            ccsds.check_sampling(*bad)


@pytest.mark.parametrize("options,needle", [
    (["--duration", "1e12", "--step", "1e-3"], "--duration 1e+12 s every --step 0.001 s is 1e+15 epochs, over the "
                                               "cap of 1,000,000"),
    (["--duration", "inf"], "--duration must be a finite number of seconds, got inf"),
    (["--duration", "nan"], "--duration must be a finite number of seconds, got nan"),
    (["--duration", "10", "--step", "0"], "--step must be > 0, got 0.0"),
    (["--duration", "10", "--start=-inf"], "--start must be a finite number of seconds, got -inf"),
    (["--duration", "1", "--start", "1e10"], "the cap is 3.16e+09 s (100 years)"),
])
def test_export_sampling_is_capped(tmp_path, capsys, options, needle):
    sol = tmp_path / "s.json"
    sol.write_text(json.dumps(_solution_doc()))
    before = _snapshot(tmp_path)
    started = time.perf_counter()
    rc = main(["export", str(sol), "--aem", str(tmp_path / "x.aem"), *options])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err, err
    assert time.perf_counter() - started < 10
    assert _snapshot(tmp_path) == before


def _far_tape(path: Path):
    path.write_text(f"# format: spintrack-tape/1\n# epoch: {EPOCH}\nset,t,kind\n1,0.5,pulse\n1,1e12,pulse\n")


def test_a_tape_row_at_1e12_s_is_refused_through_tape(tmp_path, capsys):
    sol, tape = tmp_path / "s.json", tmp_path / "far.csv"
    sol.write_text(json.dumps(_solution_doc()))
    _far_tape(tape)
    before = _snapshot(tmp_path)
    rc = main(["export", str(sol), "--aem", str(tmp_path / "x.aem"), "--tape", str(tape)])
    err = capsys.readouterr().err
    assert rc == 2 and f"{tape}: the tape's span after --start 1e+12 s every --step 0.05 s" in err, err
    rc = main(["solve", str(tape), "--config", CONFIG, "--out", str(tmp_path / "o.json"), "--aem",
               str(tmp_path / "o.aem")])
    err = capsys.readouterr().err
    assert rc == 2 and f"{tape}: --aem: the span 1e+12 s every --aem-step 0.05 s" in err, err
    assert _snapshot(tmp_path) == before


def test_a_demo_whose_stage_fails_writes_nothing(tmp_path, monkeypatch, capsys):
    """Every product of ``demo`` lands together: a failing stage (identification made to fail) leaves the
    output folder as it was, and no staging folder."""
    from spintrack.filters.identify import pipeline
    from spintrack.models.errors import InputError

    def fail(tape, config, **kw):
        raise InputError("tape.csv", None, "identification made to fail by the test")

    monkeypatch.setattr(pipeline, "identify_tape", fail)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "summary.md").write_text("the last demo")
    before = _snapshot(tmp_path)
    for out in ("new", "old"):
        rc = main(["demo", "--out", str(tmp_path / out), "--seed", "3", "--sets", "1"])
        text = capsys.readouterr().out
        assert rc == 1 and "identify: FAIL: exit status 2" in text, text
        assert _snapshot(tmp_path) == before, out


def test_an_ignored_signal_stays_ignored():
    """Under ``nohup`` (SIGHUP ignored) a hang-up must not stop the call; SIGTERM is still handled."""
    old = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with atomic.handle_signals():
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_IGN, signal.SIG_DFL)
    finally:
        signal.signal(signal.SIGHUP, old)


@pytest.mark.parametrize("step", ["0", "-1", "nan", "inf"])
def test_track_aem_step_is_checked_before_the_tape_is_read(tmp_path, capsys, step):
    rc = main(["track", str(tmp_path / "none.csv"), "--config", CONFIG, "--out", str(tmp_path / "k.json"),
               "--aem", str(tmp_path / "k.aem"), f"--aem-step={step}"])
    err = capsys.readouterr().err
    assert rc == 2 and "--aem-step must be" in err and "none.csv" not in err, err
    assert _snapshot(tmp_path) == {}


def test_track_refuses_a_tape_span_over_the_cap_before_tracking(tmp_path, capsys):
    tape = tmp_path / "far.csv"
    _far_tape(tape)
    before = _snapshot(tmp_path)
    rc = main(["track", str(tape), "--config", CONFIG, "--out", str(tmp_path / "k.json"), "--aem",
               str(tmp_path / "k.aem")])
    err = capsys.readouterr().err
    assert rc == 2 and f"{tape}: --aem: the span 1e+12 s every --aem-step 0.05 s is 2e+13 epochs" in err, err
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("start", ["1,2,3", "4e4,0,0,0,3,nan", "a,b,c,d,e,f"])
def test_navigate_start_is_checked_before_the_tapes_are_read(tmp_path, capsys, start):
    rc = main(["navigate", str(tmp_path / "none.csv"), "--config", CONFIG, "--out", str(tmp_path / "o.json"),
               f"--start={start}"])
    err = capsys.readouterr().err
    assert rc == 2 and "--start needs six" in err and "none.csv" not in err, err
    assert _snapshot(tmp_path) == {}
