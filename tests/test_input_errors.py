"""Issue 16, items 8 and 9: a path taken from a tape is followed only inside the tape's folder or
the bundled data, and never echoes what it finds; every input that cannot be read (a directory,
no permission, not UTF-8) is one error, exit 2, "FILE: cannot read: reason"."""
import os
from pathlib import Path

import pytest

from spintrack.filters.cli.command import main
from spintrack.filters.io.tape_reader import read_tape
from spintrack.models.paths import data_dir

SECRET = 'aws_secret_access_key = "AKIA-TOP-SECRET-4711"\npassword = "hunter2"\n'
BUNDLED_LINE = "# config: sensors/ats3-scns.toml"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A simulated one-set tape, its truth and a solution solved with the truth's labels."""
    d = tmp_path_factory.mktemp("inputs")
    tape, truth, sol = d / "t.csv", d / "truth.json", d / "sol.json"
    assert main(["simulate", "ats3-day269", "--seed", "2", "--sets", "1", "--quiet", "--out", str(tape),
                 "--truth", str(truth)]) == 0
    assert main(["solve", str(tape), "--config", "ats3-scns", "--truth", str(truth), "--out", str(sol), "--quiet"]) == 0
    assert BUNDLED_LINE in tape.read_text().splitlines()
    return {"tape": tape, "truth": truth, "sol": sol}


def _snapshot(folder):
    return {p.relative_to(folder): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


# ----------------------------------------------------------------- item 8: the tape's # config: line
def _tape_naming(run, folder, name):
    folder.mkdir(parents=True, exist_ok=True)
    text = run["tape"].read_text().replace(BUNDLED_LINE, f"# config: {name}")
    tape = folder / "t.csv"
    tape.write_text(text)
    return tape, text.splitlines().index(f"# config: {name}") + 1


@pytest.mark.parametrize("where", ["absolute", "dotdot", "notes.txt", "in-folder-not-a-config", "symlink-out"])
def test_report_refuses_a_config_path_the_tape_should_not_name(run, tmp_path, capsys, where):
    outside = tmp_path / "private"
    outside.mkdir()
    (outside / "secret.toml").write_text(SECRET)
    folder = tmp_path / "pass"
    folder.mkdir()
    name = {"absolute": str(outside / "secret.toml"), "dotdot": "../private/secret.toml", "notes.txt": "notes.txt",
            "in-folder-not-a-config": "secret.toml", "symlink-out": "link.toml"}[where]
    if where == "notes.txt":
        (folder / "notes.txt").write_text(SECRET)
    if where == "in-folder-not-a-config":
        (folder / "secret.toml").write_text(SECRET)
    if where == "symlink-out":
        (folder / "link.toml").symlink_to(outside / "secret.toml")
    tape, line = _tape_naming(run, folder, name)
    before = _snapshot(tmp_path)
    capsys.readouterr()
    rc = main(["report", str(run["sol"]), "--tape", str(tape), "--truth", str(run["truth"]),
               "--plots", str(folder / "plots"), "--quiet"])
    out, err = capsys.readouterr()
    assert rc == 2, err
    assert err.startswith(f"spintrack: error: {tape}:{line}: ") and "# config:" in err and "--config" in err
    for word in ("aws_secret", "AKIA", "hunter2", "password"):
        assert word not in err and word not in out
    assert _snapshot(tmp_path) == before        # nothing written, no plots folder


def test_tape_config_path_resolves_in_the_tape_folder_then_the_bundled_data(run, tmp_path):
    from spintrack.filters.report.inputs import config_for

    folder = tmp_path / "pass"
    (folder / "cfg").mkdir(parents=True)
    own = (data_dir() / "sensors" / "ats3-scns.toml").read_text().replace("gamma_deg = -11.102", "gamma_deg = -11.25")
    (folder / "cfg" / "mine.toml").write_text(own)
    tape, _ = _tape_naming(run, folder, "cfg/mine.toml")
    assert config_for(read_tape(tape), tape_path=tape).sensor.gamma_deg == -11.25
    # a simulated tape names the bundled file relative to data/
    bundled = config_for(read_tape(run["tape"]), tape_path=run["tape"])
    assert bundled.sensor.gamma_deg == -11.102 and bundled.search.period_min_s == 0.5648
    # ".." that stays inside the tape's folder is fine
    tape, _ = _tape_naming(run, folder, "cfg/../cfg/mine.toml")
    assert config_for(read_tape(tape), tape_path=tape).sensor.gamma_deg == -11.25


def test_explorer_scenario_config_outside_the_bundled_data_refused(tmp_path, capsys):
    text = (data_dir() / "scenarios" / "explorer11.toml").read_text()
    secret = tmp_path / "secret.toml"
    secret.write_text(SECRET)
    for name in (str(secret), "../../../../../../../../" + str(secret).lstrip("/")):
        path = tmp_path / "s.toml"
        body = text.replace('config = "sensors/explorer11.toml"', f'config = "{name}"')
        body = "\n".join(line for line in body.splitlines() if not line.startswith("[orbit]"))
        path.write_text(body)
        line = body.splitlines().index(f'config = "{name}"') + 1
        capsys.readouterr()
        assert main(["simulate", str(path), "--seed", "1", "--out", str(tmp_path / "t.csv")]) == 2
        err = capsys.readouterr().err
        assert f"{path}:{line}: [scenario] config" in err and "bundled data" in err
        assert "AKIA" not in err and "aws_secret" not in err
        assert not (tmp_path / "t.csv").exists()


# ----------------------------------------------------------------- item 9: one rule for unreadable inputs
def _commands(run, bad, out):
    return {
        "config": ["identify", str(run["tape"]), "--config", str(bad), "--out", str(out)],
        "tape": ["identify", str(bad), "--config", "ats3-scns", "--out", str(out)],
        "labels": ["solve", str(run["tape"]), "--config", "ats3-scns", "--labels", str(bad), "--out", str(out)],
        "truth": ["solve", str(run["tape"]), "--config", "ats3-scns", "--truth", str(bad), "--out", str(out)],
        "export": ["export", str(bad), "--aem", str(out)],
        "report": ["report", str(bad), "--tape", str(run["tape"]), "--truth", str(run["truth"]), "--plots", str(out)],
        "scenario": ["simulate", str(bad), "--seed", "1", "--out", str(out)],
    }


def _deny_reading(monkeypatch, folder):
    """Opening a file of ``folder`` for reading raises the OS's PermissionError, as chmod 000 does for a user
    who is not root (the suite may run as root, whom chmod does not stop)."""
    import builtins
    import io
    import pathlib

    def denied(path):
        try:
            return pathlib.Path(path).resolve().parent == pathlib.Path(folder).resolve()
        except (TypeError, ValueError, OSError):
            return False

    real_open, real_read_bytes, real_read_text = builtins.open, pathlib.Path.read_bytes, pathlib.Path.read_text

    def open_(file, mode="r", *args, **kwargs):
        if not isinstance(file, int) and "r" in mode and denied(file):
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, mode, *args, **kwargs)

    def read_bytes(self):
        if denied(self):
            raise PermissionError(13, "Permission denied", str(self))
        return real_read_bytes(self)

    def read_text(self, *args, **kwargs):
        if denied(self):
            raise PermissionError(13, "Permission denied", str(self))
        return real_read_text(self, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", open_)
    monkeypatch.setattr(io, "open", open_)
    monkeypatch.setattr(pathlib.Path, "read_bytes", read_bytes)
    monkeypatch.setattr(pathlib.Path, "read_text", read_text)


def _make_bad(path, how):
    if how == "directory":
        path.mkdir()
        (path / "inside.txt").write_text("x\n")
        return "cannot read: is a directory"
    if how == "not-utf8":
        path.write_bytes(b"# format: spintrack-tape/1\n# epoch: 1968\xff-09-25\n")
        return "cannot read: not UTF-8 text (byte 0xFF at column 14)"
    path.write_text("# not readable\n")
    path.chmod(0)
    return "cannot read: permission denied"


@pytest.mark.parametrize("how", ["directory", "not-utf8", "no-permission"])
@pytest.mark.parametrize("what", ["config", "tape", "labels", "truth", "export", "report", "scenario"])
def test_unreadable_input_exit_2_cannot_read(run, tmp_path, capsys, monkeypatch, what, how):
    if how == "no-permission" and os.geteuid() == 0:
        _deny_reading(monkeypatch, tmp_path)    # root reads a chmod-000 file: the OS refusal is simulated
    bad = tmp_path / ("in.toml" if what in ("config", "scenario") else "in.json" if what in ("truth", "export",
                      "report") else "in.csv")
    expected = _make_bad(bad, how)
    out = tmp_path / ("plots" if what == "report" else "out.file")
    before = _snapshot(tmp_path) if how != "no-permission" else None
    capsys.readouterr()
    try:
        rc = main(_commands(run, bad, out)[what])
    finally:
        if how == "no-permission":
            bad.chmod(0o644)
    err = capsys.readouterr().err
    line = ":2" if how == "not-utf8" else ""
    assert rc == 2, err
    assert f"spintrack: error: {bad}{line}: {expected}" in err, err
    assert "internal error" not in err
    assert not out.exists()
    if before is not None:
        assert _snapshot(tmp_path) == before


def test_missing_input_same_rule(run, tmp_path, capsys):
    for what in ("config", "tape", "labels", "export"):
        bad = tmp_path / "sub" / "nosuch.x"
        capsys.readouterr()
        assert main(_commands(run, bad, tmp_path / "out.file")[what]) == 2
        err = capsys.readouterr().err
        assert f"spintrack: error: {bad}: cannot read: no such file" in err, (what, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_read_helpers_directly(tmp_path):
    from spintrack.models.errors import InputError, read_input_text

    (tmp_path / "ok.txt").write_bytes("caf\u00e9\n".encode())
    assert read_input_text(tmp_path / "ok.txt") == "caf\u00e9\n"
    (tmp_path / "bad.txt").write_bytes(b"line one\nab\xe9cd\n")
    with pytest.raises(InputError) as info:
        read_input_text(tmp_path / "bad.txt")
    assert info.value.line == 2 and info.value.reason == "cannot read: not UTF-8 text (byte 0xE9 at column 3)"
