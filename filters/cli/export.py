"""``spintrack export``: CCSDS messages from a solution or an orbit (issue 8).

::

    spintrack export SOLUTION.json --aem FILE [--covariance FILE.json]
                     [--tape TAPE | --duration S] [--start S] [--step S]
    spintrack export ORBIT.json [--oem FILE] [--opm FILE]

A ``spintrack-solution/1`` gives an AEM (KVN, ``ATTITUDE_TYPE = SPIN``)
sampled every ``--step`` seconds (default 1) from ``--start`` (default 0,
seconds after the solution epoch) over ``--duration`` seconds (default: the
span of ``--tape``), and with ``--covariance`` the companion
``spintrack-attitude-covariance/1`` JSON (AEM carries no covariance). A
``spintrack-orbit/1`` gives an OEM with a covariance block and/or an OPM with
its covariance (:mod:`spintrack.filters.io.ccsds`). Importing this module does not
import jax or ccsds_ndm.
"""
from __future__ import annotations

import sys

from spintrack.filters.cli.common import EXIT_OK, UsageError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export", help="CCSDS AEM (SPIN) from a solution; OEM/OPM with covariance from an orbit",
        description="Write CCSDS Navigation Data Messages (KVN): an Attitude Ephemeris Message with "
                    "ATTITUDE_TYPE = SPIN sampled along the pass from a spintrack-solution/1, or an Orbit "
                    "Ephemeris Message and Orbit Parameter Message with covariance from a spintrack-orbit/1.")
    p.add_argument("input", help="spintrack-solution/1 or spintrack-orbit/1 (JSON)")
    p.add_argument("--aem", help="output AEM (KVN), from a solution")
    p.add_argument("--covariance", help="output attitude covariance companion (JSON), with --aem")
    p.add_argument("--tape", help="tape of the pass: its time span is the default --duration")
    p.add_argument("--start", type=float, default=0.0, help="first sample, seconds after the epoch (default 0)")
    p.add_argument("--duration", type=float, help="sampled span in seconds (default: the tape's span)")
    p.add_argument("--step", type=float, default=1.0, help="sample spacing in seconds (default 1)")
    p.add_argument("--oem", help="output OEM (KVN) with covariance, from an orbit")
    p.add_argument("--opm", help="output OPM (KVN) with covariance, from an orbit")
    p.set_defaults(func=cmd_export, paths=(("input", "tape"), ("aem", "covariance", "oem", "opm")))


def cmd_export(args) -> int:
    from pathlib import Path

    from spintrack.filters.io import ccsds as export
    from spintrack.models.errors import InputError, read_json

    path = Path(args.input)
    doc = read_json(path)
    fmt = doc.get("format") if isinstance(doc, dict) else None
    written = []
    if fmt == "spintrack-solution/1":
        from spintrack.filters.io.solution import read_solution

        if args.oem or args.opm:
            raise UsageError("--oem/--opm need a spintrack-orbit/1 input (spintrack navigate)")
        if not args.aem:
            raise UsageError("a solution exports to --aem FILE")
        solution = read_solution(path)
        duration = args.duration
        if duration is None:
            if not args.tape:
                raise UsageError("give --duration S or --tape TAPE (its span)")
            from spintrack.filters.io.tape_reader import read_tape

            tape = read_tape(args.tape)
            duration = float(tape.t.max()) - args.start if len(tape) else 0.0
        if not args.step > 0 or not duration >= 0:
            raise UsageError("--step must be > 0 and --duration >= 0")
        t = export.sample_times(args.start, duration, args.step)
        export.write_aem(args.aem, solution, t, covariance_path=args.covariance)
        written.append(f"{args.aem} ({t.size} SPIN samples)")
        if args.covariance:
            written.append(str(args.covariance))
    elif fmt == "spintrack-orbit/1":
        if args.aem or args.covariance:
            raise UsageError("--aem needs a spintrack-solution/1 input")
        if not (args.oem or args.opm):
            raise UsageError("an orbit exports to --oem FILE and/or --opm FILE")
        if args.oem:
            export.write_message(args.oem, export.oem_document(doc))
            written.append(args.oem)
        if args.opm:
            export.write_message(args.opm, export.opm_document(doc))
            written.append(args.opm)
    else:
        raise InputError(path, None, f"format {fmt!r}: expected spintrack-solution/1 or spintrack-orbit/1")
    print("spintrack: export: wrote " + ", ".join(written), file=sys.stderr)
    return EXIT_OK
