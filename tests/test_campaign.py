"""``spintrack campaign`` (issue 19): a simulated campaign on a real 2-worker Dask LocalCluster, end to end.

References: the simulation truth of ``ats3-day269`` (the spin axis at the tape epoch in ICRF, the same for
every seed, printed by docs/api.md section 1: xi1 179.340251, xi2 -0.626449 deg), the campaign's own task
list (one row per tape and per set), and the files a first run left (a re-run must not recompute them).
One cluster serves the module, so its workers stay warm across tests as they would across tasks.
"""
from __future__ import annotations

import shutil
import textwrap

import distributed                  # dependencies of spintrack (pyproject): a missing one fails, never skips
import pyarrow.parquet as pq
import pytest

from spintrack.filters.campaign.runner import PINNED, run_campaign
from spintrack.filters.campaign.spec import read_campaign
from spintrack.filters.cli.command import main

TRUTH = {"xi1_deg": 179.340251, "xi2_deg": -0.626449}      # docs/api.md, 6 decimals (sigma ~ 3e-3 deg)
FREE = '["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]'
SEEDS = (1, 2, 3, 4)


@pytest.fixture(scope="module")
def cluster():
    import logging

    cl = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=logging.ERROR, env=dict(PINNED))
    yield cl
    cl.close()


def _write(path, text):
    path.write_text(textwrap.dedent(text).lstrip())
    return path


@pytest.fixture(scope="module")
def simulated(tmp_path_factory, cluster):
    """The 4-tape campaign (ats3-day269, one set each, seeds 1-4), run once on the cluster."""
    folder = tmp_path_factory.mktemp("campaign")
    toml = _write(folder / "day269.toml", f"""
        [campaign]
        config = "ats3-scns"
        scenarios = ["ats3-day269"]
        seeds = {{start = {SEEDS[0]}, count = {len(SEEDS)}}}
        sets = 1
        free = {FREE}
        """)
    campaign = read_campaign(toml)
    report = run_campaign(campaign, folder / "out", scheduler=cluster.scheduler_address, quiet=True)
    return campaign, folder / "out", report


def test_simulated_campaign_recovers_the_spin_axis(simulated):
    campaign, out, report = simulated
    assert (report.tasks, report.computed, report.ok, report.failed) == (4, 4, 4, 0)
    rows = pq.read_table(out / "campaign.parquet").to_pylist()
    keys = [(r["level"], r["tape"], r["set"]) for r in rows]
    expected = [(lvl, f"ats3-day269 seed {s}", sid) for s in SEEDS for lvl, sid in (("tape", None), ("set", 1))]
    assert sorted(keys, key=str) == sorted(expected, key=str) and len(set(keys)) == len(keys)
    for r in rows:
        assert r["status"] == "ok", r["reason"]
        stages = ("solve", "track") if r["level"] == "tape" else ("solve",)
        for stage in stages:
            for name, truth in TRUTH.items():
                error = (r[f"{stage}_{name}"] - truth) / r[f"{stage}_{name}_sigma"]
                assert abs(error) < 4.0, (r["tape"], r["level"], stage, name, error)
                assert r[f"{stage}_{name}_err_sigma"] == pytest.approx(error, abs=1e-3)
        assert r["n_pulses"] > 500 and r["solve_n_used"] > 300
    tape_rows = [r for r in rows if r["level"] == "tape"]
    for r in tape_rows:
        assert r["track_nis_low"] < r["track_nis_high"] and r["track_n_used"] > 300
        assert 0.5 < r["track_nis_mean"] < 2.0
    csv = (out / "campaign.csv").read_text().splitlines()
    assert len(csv) == 1 + len(rows)
    for task in campaign.tasks:                           # the per-tape outputs, keyed
        assert {"solution.json", "track.json", "ids.csv", "tape.csv", "truth.json", "result.json"} <= {
            p.name for p in (out / "tapes" / task.key).iterdir()}


def test_rerun_skips_every_finished_task_and_gives_the_same_table(simulated, tmp_path):
    campaign, out, _ = simulated
    before = pq.read_table(out / "campaign.parquet")
    csv_before = (out / "campaign.csv").read_bytes()
    again = run_campaign(campaign, out, quiet=True)       # the embedded default: never started, nothing to do
    assert (again.computed, again.skipped, again.ok) == (0, 4, 4)
    after = pq.read_table(out / "campaign.parquet")
    assert after.equals(before) and after.schema == before.schema
    assert (out / "campaign.csv").read_bytes() == csv_before


def test_an_unreadable_tape_is_a_failed_row_and_the_others_finish(simulated, cluster, tmp_path, capsys):
    campaign, out, _ = simulated
    good = tmp_path / "tapes" / "good.csv"
    good.parent.mkdir()
    shutil.copy(out / "tapes" / campaign.tasks[0].key / "tape.csv", good)
    (tmp_path / "tapes" / "broken.csv").write_bytes(b"\xff\xfe not a tape\n")
    toml = _write(tmp_path / "files.toml", """
        [campaign]
        config = "ats3-scns"
        tapes = ["tapes/*.csv"]
        stages = ["identify", "solve"]
        free = ["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]
        """)
    rc = main(["campaign", str(toml), "--out", str(tmp_path / "out"), "--scheduler", cluster.scheduler_address])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "2 tape(s): 1 ok, 1 failed" in err
    rows = pq.read_table(tmp_path / "out" / "campaign.parquet").to_pylist()
    by_tape = {}
    for r in rows:
        by_tape.setdefault(r["tape"].rsplit("/", 1)[-1], []).append(r)
    (bad,) = by_tape["broken.csv"]
    assert bad["status"] == "failed" and "broken.csv" in bad["reason"] and "UTF-8" in bad["reason"]
    assert [r["level"] for r in by_tape["good.csv"]] == ["tape", "set"]
    assert all(r["status"] == "ok" for r in by_tape["good.csv"])
    for name, truth in TRUTH.items():
        r = by_tape["good.csv"][0]
        assert abs(r[f"solve_{name}"] - truth) < 4 * r[f"solve_{name}_sigma"]


def test_a_campaign_whose_every_tape_fails_exits_1_with_its_table(cluster, tmp_path, capsys):
    (tmp_path / "empty.csv").write_text("# format: spintrack-tape/1\n")
    toml = _write(tmp_path / "all-bad.toml", """
        [campaign]
        config = "ats3-scns"
        tapes = ["empty.csv"]
        """)
    rc = main(["campaign", str(toml), "--out", str(tmp_path / "out"), "--scheduler", cluster.scheduler_address])
    err = capsys.readouterr().err
    assert rc == 1, err
    assert "1 tape(s): 0 ok, 1 failed" in err
    (row,) = pq.read_table(tmp_path / "out" / "campaign.parquet").to_pylist()
    assert row["status"] == "failed" and row["reason"].startswith(str(tmp_path / "empty.csv"))


def test_a_worker_killed_mid_task_loses_nothing_and_duplicates_nothing(cluster, tmp_path):
    """SIGKILL the worker process running a task: Dask reruns the task on another worker process, its result
    is saved once, and the table has each tape exactly once (two tapes, so that the warm worker is free to
    take the lost task while the nanny restarts the killed one)."""
    import os
    import signal
    import threading
    import time

    toml = _write(tmp_path / "kill.toml", """
        [campaign]
        config = "ats3-scns"
        scenarios = ["ats3-day269"]
        seeds = [21, 22]
        sets = 1
        stages = ["identify"]
        """)
    campaign = read_campaign(toml)
    keys = {f"spintrack-campaign-{t.key}" for t in campaign.tasks}
    done = {}
    runner = threading.Thread(target=lambda: done.update(report=run_campaign(
        campaign, tmp_path / "out", scheduler=cluster.scheduler_address, quiet=True)))
    with distributed.Client(cluster.scheduler_address) as client:
        runner.start()
        killed = None
        deadline = time.monotonic() + 120
        while killed is None and time.monotonic() < deadline and runner.is_alive():
            for worker, running in client.processing().items():
                if keys & set(running):
                    pid = client.run(os.getpid, workers=[worker])[worker]
                    victim = next(iter(keys & set(running)))
                    os.kill(pid, signal.SIGKILL)
                    killed = (pid, victim.removeprefix("spintrack-campaign-"))
                    break
            time.sleep(0.02)
        runner.join(timeout=300)
    assert killed is not None and not runner.is_alive()
    report = done["report"]
    assert (report.computed, report.ok, report.failed, report.lost) == (2, 2, 0, 0)
    rows = pq.read_table(tmp_path / "out" / "campaign.parquet").to_pylist()
    keys = [(r["level"], r["tape"], r["set"]) for r in rows]
    assert len(keys) == len(set(keys)) == 4 and all(r["status"] == "ok" for r in rows)
    import json

    saved = json.loads((tmp_path / "out" / "tapes" / killed[1] / "result.json").read_text())
    assert saved["status"] == "ok" and saved["pid"] != killed[0]      # run again, by another process


@pytest.mark.parametrize("line, key", [
    ('seeds = "many"', "seeds"),
    ("seeds = [1, 1]", "seeds"),
    ('stages = ["identify", "smooth"]', "stages"),
    ("sets = 0", "sets"),
    ("workers = 1.5", "workers"),
    ("seed = 3", "seed"),
])
def test_a_bad_campaign_file_exits_2_naming_the_key(tmp_path, capsys, line, key):
    lines = ["[campaign]", 'config = "ats3-scns"', 'scenarios = ["ats3-day269"]', "seeds = [1]", "sets = 1"]
    name = line.split(" =")[0]
    lines = [x for x in lines if not x.startswith(name + " =")] + [line]
    toml = tmp_path / "bad.toml"
    toml.write_text("\n".join(lines) + "\n")
    rc = main(["campaign", str(toml), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"bad.toml:{len(lines)}: [campaign] " in err, err           # the file and the key's line
    assert f"[campaign] {key}: " in err or f"unknown key {key!r}" in err, err
    assert not (tmp_path / "out").exists()
