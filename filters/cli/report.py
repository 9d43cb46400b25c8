"""``spintrack report``: figures and a Markdown summary of a solution (issue 8).

::

    spintrack report SOLUTION.json --tape TAPE --plots DIR [--config CFG]
                     [--labels IDS.csv] [--truth TRUTH.json] [--no-filter-rerun]
                     [--vector svg|pdf]

Draws the PNG figures of :mod:`spintrack.filters.report.figures` into ``DIR`` with
``DIR/report.md`` linking them. The configuration defaults to the one the
tape names in its ``config`` metadata (simulated tapes do). Labels come from
``--labels``, else ``--truth``, else identification; ``--truth`` also adds the truth axis and
NEES (with ``--labels`` too: the labels from the file, the truth for the markers). A sun-earth (Explorer XI, ``explorer-spin``) solution gets the figures of
:mod:`spintrack.filters.report.sun_earth` instead (spike and earth-edge residuals, the axis on the
sky). An orbit (``spintrack-orbit/1``, ``spintrack navigate``) needs no tape::

    spintrack report ORBIT.json --plots DIR [--truth TRUTH.json]

and gets the figures of :mod:`spintrack.filters.report.orbit` (the Moon-egress residuals per slit and
night, the position error or the sigma envelope along the arc in R/S/W, the RSW covariance ellipses
at the epoch). Importing this module does not import jax or matplotlib.
"""
from __future__ import annotations

import sys

from spintrack.filters.cli.common import EXIT_OK, UsageError, output_folder


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report", help="residual, pulse-map, sky-track and consistency plots (PNG) with a Markdown summary",
        description="Draw the figures of a solution (residuals per slit, mean residual per source and slit, "
                    "folded pulse map, spin-axis track, and for filters NIS/NEES and whiteness) into a directory "
                    "with report.md linking them. An orbit (spintrack-orbit/1) needs no tape: Moon-egress "
                    "residuals per slit and night, position error or sigma envelope along the arc (R/S/W), RSW "
                    "covariance ellipses at the epoch.")
    p.add_argument("solution", help="solution (spintrack-solution/1 JSON), or an orbit (spintrack-orbit/1, "
                                    "from spintrack navigate)")
    p.add_argument("--tape", help="the tape the solution was computed from (spintrack-tape/1); required for "
                                  "an attitude solution, not given for an orbit")
    p.add_argument("--plots", required=True, help="output directory for the PNG figures and report.md")
    p.add_argument("--config", help="configuration (TOML, or a bundled name); default: the one named in the tape's metadata")
    p.add_argument("--labels", help="per-row labels CSV (columns source,slit); default: identification")
    p.add_argument("--truth", help="simulation truth (spintrack-truth/1): labels (unless --labels), truth axis and NEES; for an "
                                   "orbit, a simulate-nav truth (its orbit block): the position error along the arc")
    p.add_argument("--no-filter-rerun", action="store_true",
                   help="filter solutions: skip re-running the filter for the per-update NIS series")
    p.add_argument("--vector", choices=("svg", "pdf"),
                   help="also write every figure in this vector format beside its PNG (same name)")
    p.add_argument("--quiet", action="store_true", help="nothing on standard error but errors")
    p.set_defaults(func=cmd_report, paths=(("solution", "tape", "config", "labels", "truth"), ("plots",)),
                   out_dirs=("plots",))


def cmd_report(args) -> int:
    from spintrack.filters.report.figures import VECTOR_FORMAT

    token = VECTOR_FORMAT.set(getattr(args, "vector", None))
    try:
        return _cmd_report(args)
    finally:
        VECTOR_FORMAT.reset(token)


def _cmd_report(args) -> int:
    from pathlib import Path

    from spintrack.filters.report import inputs as report_inputs
    from spintrack.filters.report.summary import build_report
    from spintrack.filters.io.solution import read_solution
    from spintrack.filters.io.tape_reader import read_tape

    from spintrack.models.errors import read_json

    if args.solution != "-" and _format_of(read_json, args.solution) == "spintrack-orbit/1":
        return _report_orbit(args)
    if not args.tape:
        raise UsageError("--tape is required for an attitude solution (only an orbit is reported without one)")
    doc = read_solution(args.solution)
    tape = read_tape(args.tape)
    config = report_inputs.config_for(tape, args.config, tape_path=args.tape)
    from spintrack.filters.cli.progress import stage

    from spintrack.filters.report import sun_earth

    if sun_earth.is_sun_earth(doc, config):
        if args.labels:
            raise UsageError("--labels does not apply to a sun-earth solution (the observations label themselves)")
        with stage("report: sun-earth residuals", quiet=args.quiet):
            inputs = sun_earth.gather(doc, tape, config, Path(args.tape).name, truth_path=args.truth)
        with stage("report: figures", total=2, quiet=args.quiet) as advance:
            result = sun_earth.build_report(inputs, args.plots, progress=advance)
        if not args.quiet:
            names = ", ".join(p.name for p in result["figures"].values())
            print(f"spintrack: report: {len(result['figures'])} figures ({names}) and {result['summary']}",
                  file=sys.stderr)
        return EXIT_OK
    rerun = report_inputs.is_filter(doc) and not args.no_filter_rerun
    what = ("labels" if args.labels or args.truth else "identification") + (", filter re-run" if rerun else "")
    with stage(f"report: residuals ({what})", quiet=args.quiet):
        inputs = report_inputs.gather(doc, tape, config, Path(args.tape).name, labels_path=args.labels,
                                      truth_path=args.truth, filter_series=not args.no_filter_rerun)
    with stage("report: figures", total=6 if inputs.filter_series is not None else 4, quiet=args.quiet) as advance:
        # into the call's staging folder: DIR gets the figures and report.md together when the call succeeds
        result = build_report(inputs, output_folder(args, "plots"), progress=advance)
    if not args.quiet:
        names = ", ".join(p.name for p in result["figures"].values())
        print(f"spintrack: report: {len(result['figures'])} figures ({names}) and "
              f"{Path(args.plots) / result['summary'].name}", file=sys.stderr)
    return EXIT_OK


def _format_of(read_json, path):
    """The document's ``format`` (None when it is not a JSON object: the solution reader then says why)."""
    from pathlib import Path

    from spintrack.models.errors import InputError

    try:
        doc = read_json(Path(path))
    except InputError:
        return None
    return doc.get("format") if isinstance(doc, dict) else None


def _report_orbit(args) -> int:
    """``spintrack report ORBIT.json --plots DIR [--truth TRUTH]``: :mod:`spintrack.filters.report.orbit`."""
    from pathlib import Path

    from spintrack.filters.cli.progress import stage
    from spintrack.filters.io.orbit_solution import OrbitSolution
    from spintrack.filters.report import orbit as orbit_report

    for name in ("tape", "labels", "config"):
        if getattr(args, name):
            raise UsageError(f"--{name} does not apply to an orbit solution (spintrack-orbit/1)")
    doc = OrbitSolution.read(args.solution).to_json()
    with stage("report: orbit arc and covariance" + (" with the truth" if args.truth else ""), quiet=args.quiet):
        inputs = orbit_report.gather(doc, Path(args.solution).name, truth_path=args.truth, path=args.solution)
    with stage("report: figures", total=orbit_report.figure_count(doc), quiet=args.quiet) as advance:
        result = orbit_report.build_report(inputs, output_folder(args, "plots"), progress=advance)
    if not args.quiet:
        names = ", ".join(p.name for p in result["figures"].values())
        print(f"spintrack: report: {len(result['figures'])} figures ({names}) and "
              f"{Path(args.plots) / result['summary'].name}", file=sys.stderr)
    return EXIT_OK
