"""``spintrack campaign CAMPAIGN.toml --out DIR [--scheduler tcp://HOST:8786] [--workers N]`` (docs/campaigns.md).

Every tape of the campaign is one Dask task (:mod:`spintrack.filters.campaign`): identification, the
batch solution (with one per data set) and the sequential filter, as ``identify``, ``solve --per-set``
and ``track`` do them. The results land in ``DIR/campaign.parquet`` and ``DIR/campaign.csv`` (a row
per tape and per data set) and each tape's outputs in ``DIR/tapes/KEY/``. A re-run skips the tapes
already finished. Exit 0 when at least one tape succeeded (the failed ones are counted on standard
error), 1 when all failed, 2 for a bad campaign file (``file:line: [campaign] key: reason``).

``DIR`` is not one output of the call written at the end, as other commands' outputs are: each
task's folder is written atomically when its result arrives, so an interrupted campaign keeps what
it finished. Importing this module does not import jax or Dask.
"""
from __future__ import annotations

import sys

from spintrack.filters.cli.common import EXIT_FAILURE, EXIT_OK, UsageError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "campaign", help="many tapes (files, or scenarios x seeds) through identify/solve/track on Dask",
        description="Run a campaign file's tapes through the stages, one Dask task per tape (an embedded "
                    "LocalCluster by default), and write one table with a row per tape and per data set.")
    p.add_argument("campaign", help="campaign file (TOML, one [campaign] table: docs/campaigns.md)")
    p.add_argument("--out", required=True, help="output folder: campaign.parquet, campaign.csv, tapes/KEY/")
    p.add_argument("--scheduler", help="a Dask scheduler's address, tcp://HOST:8786 (overrides [campaign] "
                                       "scheduler; default: an embedded LocalCluster)")
    p.add_argument("--workers", type=int, help="worker processes of the embedded cluster (default "
                                               "[campaign] workers, else min(2, cpus))")
    p.add_argument("--quiet", action="store_true", help="nothing on standard error but errors")
    p.set_defaults(func=cmd_campaign, paths=(("campaign",), ()))


def cmd_campaign(args) -> int:
    from pathlib import Path

    from spintrack.filters.campaign.runner import run_campaign
    from spintrack.filters.campaign.spec import MAX_WORKERS, read_campaign

    if args.workers is not None and not 1 <= args.workers <= MAX_WORKERS:
        raise UsageError(f"--workers {args.workers}: must be in [1, {MAX_WORKERS}]")
    if args.scheduler is not None and "://" not in args.scheduler:
        raise UsageError(f"--scheduler {args.scheduler!r}: an address like tcp://HOST:8786")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {args.out}: not a folder")
    if not out.exists() and not out.parent.is_dir():
        raise UsageError(f"--out {args.out}: its folder {out.parent} does not exist")
    campaign = read_campaign(args.campaign)
    report = run_campaign(campaign, out, scheduler=args.scheduler, workers=args.workers, quiet=args.quiet)
    if not args.quiet:
        overhead = report.per_task_overhead_s()
        print(f"campaign: {report.tasks} tape(s): {report.ok} ok, {report.failed} failed; {report.computed} run now, "
              f"{report.skipped} already finished; {report.wall_s:.1f} s"
              + (f" (cluster start {report.start_s:.1f} s, overhead {overhead:.2f} worker-s per task)"
                 if overhead is not None else ""), file=sys.stderr)
        print(f"campaign: table {report.table[0]} and {report.table[1].name}", file=sys.stderr)
    return EXIT_OK if report.ok else EXIT_FAILURE
