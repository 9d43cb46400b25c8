"""Campaign throughput on 1 and 2 warm workers of a LocalCluster (issue 19; run by hand, not by CI or run_all).

For each worker count a LocalCluster is started (processes, one thread each, BLAS pinned), every worker
is warmed by one task (its first task pays the imports and jax's tracing), then a campaign of ``N``
one-set ``ats3-day269`` tapes (identify, solve, track) runs on it. Reported: the warm-up, the wall time of
the ``N`` tapes from the first submission to the last result, pulses per second, the mean task time on
its worker and the per-task overhead (worker-seconds per task spent outside a task: scheduling,
serialisation, writing the results, idle workers at the end; :meth:`Report.per_task_overhead_s`).

    python -m tests.benchmarks.bench_campaign [N]
"""
from __future__ import annotations

import logging
import sys
import tempfile
from pathlib import Path

FREE = '["xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sigma_deg", "epsilon_deg"]'


def _campaign(folder: Path, seeds) -> Path:
    path = folder / f"c{seeds[0]}.toml"
    path.write_text(f'[campaign]\nconfig = "ats3-scns"\nscenarios = ["ats3-day269"]\nseeds = {list(seeds)}\n'
                    f"sets = 1\nfree = {FREE}\n")
    return path


def run(n: int = 8) -> list:
    import os
    import time

    import pyarrow.parquet as pq
    from distributed import LocalCluster

    from spintrack.filters.campaign.runner import PINNED, run_campaign
    from spintrack.filters.campaign.spec import read_campaign

    out = []
    for workers in (1, 2):
        folder = Path(tempfile.mkdtemp(prefix=f"bench-campaign-{workers}-"))
        os.environ.update(PINNED)
        started = time.perf_counter()
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                          silence_logs=logging.ERROR, env=dict(PINNED)) as cluster:
            warm = run_campaign(read_campaign(_campaign(folder, range(900, 900 + workers))), folder / "warm",
                                scheduler=cluster.scheduler_address, quiet=True)
            warm_s = time.perf_counter() - started
            rep = run_campaign(read_campaign(_campaign(folder, range(1, 1 + n))), folder / "out",
                               scheduler=cluster.scheduler_address, quiet=True)
        rows = pq.read_table(folder / "out" / "campaign.parquet").to_pylist()
        pulses = sum(r["n_pulses"] for r in rows if r["level"] == "tape")
        mean_task = sum(rep.task_seconds) / len(rep.task_seconds)
        out.append({"workers": workers, "warm_up_s": warm_s, "first_task_s": max(warm.task_seconds),
                    "tapes": n, "ok": rep.ok, "compute_s": rep.compute_s, "pulses_per_s": pulses / rep.compute_s,
                    "mean_task_s": mean_task, "overhead_s": rep.per_task_overhead_s(),
                    "overhead_share": rep.per_task_overhead_s() / mean_task})
        print(out[-1], flush=True)
    one, two = out
    print(f"2 workers / 1 worker: {two['pulses_per_s'] / one['pulses_per_s']:.2f}x pulses/s", flush=True)
    return out


if __name__ == "__main__":
    run(int(sys.argv[1]) if len(sys.argv) > 1 else 8)
