"""The campaign on Dask: finished tasks skipped, the others run as one Dask task per tape, the table rebuilt.

:func:`run_campaign` looks up every task's key under ``DIR/tapes/``: a folder with ``result.json`` is a
finished task (ok, or failed for a reason of its input: the same input would fail again) and is not
run again. The others are submitted to a Dask cluster: by default an embedded
``dask.distributed.LocalCluster`` of ``min(2, cpus)`` worker processes with one thread each, started
with the BLAS thread pools pinned to one thread (:data:`PINNED`); with ``scheduler`` the cluster at
that address (``Client(ADDRESS)``). A worker keeps its imports and jax's compiled kernels from one
task to the next. Each result comes back to this process, which writes the task's folder atomically
(staged, then renamed into place: :meth:`spintrack.models.atomic.OutputSet.directory`), so an
interrupted campaign leaves only whole task folders. A task lost with its worker is rescheduled by
Dask on another worker (its result still arrives once); one that cannot be run at all (Dask gives up:
``KilledWorker``) is a failed row that is not saved, so the next run tries it again. The table
(:mod:`.table`) is then rebuilt whole from every task's saved result, one row per tape and per set.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

PINNED = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
          "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
RESULT = "result.json"


@dataclass
class Report:
    """What a run did: ``computed`` tasks run now, ``skipped`` found finished, counts of ``ok``/``failed``
    over the whole campaign, times in seconds, the table's paths."""

    tasks: int = 0
    skipped: int = 0
    computed: int = 0
    ok: int = 0
    failed: int = 0
    lost: int = 0                     # failed without a result (the worker died every time): not saved
    workers: int = 0
    dashboard: str | None = None
    start_s: float = 0.0              # cluster start and connection
    compute_s: float = 0.0            # from the first submission to the last result
    wall_s: float = 0.0
    task_seconds: list = field(default_factory=list)     # each computed task's own time on its worker
    table: tuple = ()

    def per_task_overhead_s(self) -> float | None:
        """Mean worker-seconds per computed task not spent inside a task: (compute_s x workers - sum of the
        tasks' own times) / tasks (scheduling, serialisation, result transfer, idle workers at the end)."""
        if not self.computed:
            return None
        return (self.compute_s * max(self.workers, 1) - sum(self.task_seconds)) / self.computed


def _saved(folder: Path):
    path = folder / RESULT
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):       # a damaged result: the task is run again
        return None


def save_result(tapes: Path, result: dict) -> None:
    """Write a task's files and ``result.json`` (last) into ``tapes/KEY/``, staged and renamed together."""
    from spintrack.models.atomic import OutputSet

    outputs = OutputSet()
    try:
        stage = outputs.directory(tapes / result["key"])
        for name, text in sorted(result.get("files", {}).items()):
            outputs.write_text(stage / name, text)
        kept = {k: v for k, v in result.items() if k != "files"}
        outputs.write_text(stage / RESULT, json.dumps(kept, indent=1, allow_nan=False, default=str) + "\n")
    except BaseException:
        outputs.discard()
        raise
    outputs.commit()


def _lost(task, exc) -> dict:
    from spintrack.filters.campaign.table import failed_rows

    reason = f"not run: {type(exc).__name__}: {exc}"
    return {"key": task.key, "name": task.name, "status": "failed", "reason": reason, "lost": True,
            "rows": failed_rows(task, None, reason)}


def _client(scheduler, workers, quiet):
    """(client, cluster or None, workers): the cluster at ``scheduler``, or an embedded LocalCluster."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler, timeout="30s")
        return client, None, len(client.scheduler_info().get("workers", {}))
    os.environ.update(PINNED)             # inherited by the worker processes, before they import numpy
    n = workers or min(2, os.cpu_count() or 1)
    dashboard = ":0" if _has_dashboard() else None
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=dashboard,
                           silence_logs=logging.ERROR, env=dict(PINNED))
    return Client(cluster), cluster, n


def _has_dashboard() -> bool:
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


class _Progress:
    """Counts of done/failed on standard error: a rich bar on a terminal, else one line per task."""

    def __init__(self, total: int, quiet: bool):
        from rich.console import Console

        self.total, self.done, self.failed, self.quiet = total, 0, 0, quiet
        self.console = Console(file=sys.stderr)
        self.bar = None
        if not quiet and self.console.is_terminal and total:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TimeElapsedColumn(), console=self.console)
            self.bar.start()
            self.task = self.bar.add_task(self._text(), total=total)

    def _text(self) -> str:
        return f"campaign: {self.done} done, {self.failed} failed"

    def advance(self, result: dict) -> None:
        self.done += 1
        self.failed += result["status"] != "ok"
        if self.bar is not None:
            self.bar.update(self.task, advance=1, description=self._text())
        elif not self.quiet:
            what = "ok" if result["status"] == "ok" else f"failed: {result['reason']}"
            took = f" ({result['seconds']:.1f} s)" if "seconds" in result else ""
            self.console.print(f"campaign: [{self.done}/{self.total}] {result['name']}: {what}{took}",
                               highlight=False, markup=False, soft_wrap=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _compute(pending, tapes: Path, scheduler, workers, quiet, report: Report) -> dict:
    """Run the pending tasks on the cluster; their results by key (saved as they arrive)."""
    from distributed import as_completed

    from spintrack.filters.campaign.task import run_task

    started = time.perf_counter()
    client, cluster, report.workers = _client(scheduler, workers, quiet)
    results = {}
    progress = None
    try:
        report.dashboard = client.dashboard_link if (scheduler or _has_dashboard()) else None
        if not quiet:
            where = scheduler or f"a local cluster of {report.workers} worker processes, 1 thread each"
            board = report.dashboard or "not available (pip install bokeh to get it)"
            print(f"campaign: {len(pending)} task(s) on {where}; dashboard: {board}", file=sys.stderr, flush=True)
        report.start_s = time.perf_counter() - started
        t0 = time.perf_counter()
        futures = {client.submit(run_task, task, key=f"spintrack-campaign-{task.key}", pure=False): task
                   for task in pending}
        progress = _Progress(len(pending), quiet)
        for future in as_completed(futures):
            task = futures[future]
            try:
                result = future.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, a lost connection: this task only
                result = _lost(task, exc)
                report.lost += 1
            else:
                save_result(tapes, result)
                report.task_seconds.append(result["seconds"])
                result.pop("files", None)
            results[task.key] = result
            progress.advance(result)
            future.release()
        report.compute_s = time.perf_counter() - t0
    finally:
        if progress is not None:
            progress.close()
        client.close()
        if cluster is not None:
            cluster.close()
    return results


def run_campaign(campaign, out_dir, scheduler=None, workers=None, quiet=False) -> Report:
    """Run ``campaign`` (:class:`~spintrack.filters.campaign.spec.Campaign`) into folder ``out_dir`` (created if
    its parent exists); returns the :class:`Report`. The table is written even when every task failed."""
    from spintrack.filters.campaign.table import write_table

    started = time.perf_counter()
    out = Path(out_dir)
    tapes = out / "tapes"
    out.mkdir(exist_ok=True)
    tapes.mkdir(exist_ok=True)
    report = Report(tasks=len(campaign.tasks))
    results, pending = {}, []
    for task in campaign.tasks:
        saved = _saved(tapes / task.key)
        if saved is not None:
            results[task.key] = saved
        else:
            pending.append(task)
    report.skipped, report.computed = len(results), len(pending)
    if pending:
        results.update(_compute(pending, tapes, scheduler or campaign.scheduler, workers or campaign.workers,
                                quiet, report))
    rows = [row for task in campaign.tasks for row in results[task.key]["rows"]]
    report.ok = sum(results[t.key]["status"] == "ok" for t in campaign.tasks)
    report.failed = report.tasks - report.ok
    report.table = write_table(out, rows)
    report.wall_s = time.perf_counter() - started
    return report
