"""``spintrack export``: CCSDS messages from a solution or an orbit (issue 8, issue 18 item 2).

::

    spintrack export SOLUTION.json --aem FILE [--covariance FILE.json]
                     [--tape TAPE | --duration S] [--start S] [--step S] [--time-system TAI|TT|TDB|UTC]
    spintrack export ORBIT.json [--oem FILE] [--opm FILE] [--start S] [--duration S] [--step S]
                     [--time-system TAI|TT|TDB|UTC]

A ``spintrack-solution/1`` gives an AEM (KVN, ``ATTITUDE_TYPE = SPIN``,
``INTERPOLATION_METHOD = HERMITE``) sampled every ``--step`` seconds
(default 0.05: 32 deg of ATS-3 spin between samples) from ``--start``
(default 0, seconds after the solution epoch) over ``--duration`` seconds
(default: the span of ``--tape``), and with ``--covariance`` the companion
``spintrack-attitude-covariance/1`` JSON (AEM carries no covariance). A
``spintrack-orbit/1`` gives an OEM sampled along the arc by the force model
(default every 300 s over the orbit's ``arc_tdb_s``, or one day), a
covariance block per sample propagated by the transition matrix, and/or an
OPM at the epoch (:mod:`spintrack.filters.io.ccsds`). Epochs are written in
``--time-system`` (default TAI); UTC before 1972 draws a warning and a
COMMENT. Importing this module does not import jax or ccsds_ndm.
"""
from __future__ import annotations

import math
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
    p.add_argument("--start", type=float, help="first sample, seconds after the epoch (default: 0 for an AEM, the "
                                            "orbit's arc start for an OEM)")
    p.add_argument("--duration", type=float, help="sampled span in seconds (default: the tape's span for an AEM, "
                                                  "the orbit's arc or one day for an OEM)")
    p.add_argument("--step", type=float, help="sample spacing in seconds (default 0.05 for an AEM, 300 for an OEM)")
    p.add_argument("--time-system", choices=("TAI", "TT", "TDB", "UTC"), default="TAI",
                   help="TIME_SYSTEM of the messages' epochs (default TAI; UTC before 1972 is the rubber-second "
                        "UTC: warned)")
    p.add_argument("--oem", help="output OEM (KVN) sampled along the arc with covariance, from an orbit")
    p.add_argument("--opm", help="output OPM (KVN) with covariance, from an orbit")
    p.set_defaults(func=cmd_export, paths=(("input", "tape"), ("aem", "covariance", "oem", "opm")))


def cmd_export(args) -> int:
    from pathlib import Path

    import numpy as np

    from spintrack.filters.io import ccsds as export
    from spintrack.filters.io.solution_checks import document
    from spintrack.models.errors import InputError, read_json

    for name in ("start", "duration", "step"):
        value = getattr(args, name)
        if value is not None and not math.isfinite(value):
            raise UsageError(f"--{name} must be a finite number of seconds, got {value!r}")
    path = Path(args.input)
    doc = document(read_json(path), path, "an export input")
    fmt = doc.get("format")
    written = []
    if fmt == "spintrack-solution/1":
        from spintrack.filters.io.solution import AttitudeSolution

        if args.oem or args.opm:
            raise UsageError("--oem/--opm need a spintrack-orbit/1 input (spintrack navigate)")
        if not args.aem:
            raise UsageError("a solution exports to --aem FILE")
        solution = AttitudeSolution.from_json(doc, path=path).to_json()
        start = 0.0 if args.start is None else args.start
        step = export.AEM_STEP_S if args.step is None else args.step
        duration = args.duration
        if duration is None and not args.tape:
            raise UsageError("give --duration S or --tape TAPE (its span)")
        try:       # the options alone first, then the tape's span: refused before anything is computed
            export.check_sampling(start, 0.0 if duration is None else duration, step,
                                  names=("--start", "--duration", "--step"))
        except export.SamplingError as exc:
            raise UsageError(str(exc)) from None
        if duration is None:
            from spintrack.filters.io.tape_reader import read_tape

            tape = read_tape(args.tape)
            duration = float(tape.t.max()) - start if len(tape) else 0.0
            try:
                export.check_sampling(start, duration, step,
                                      names=("--start", "the tape's span after --start", "--step"))
            except export.SamplingError as exc:
                raise InputError(args.tape, None, str(exc)) from None
        t = export.sample_times(start, duration, step)
        values, states_fn = export._spin_states_of(solution)
        with np.errstate(all="ignore"):
            finite = bool(np.all(np.isfinite(states_fn(values, t))))
        if not finite:                                                  # never a NaN into an AEM
            raise InputError(path, None, f"parameters: the spin angle is not finite over {start:g} + "
                                         f"{duration:g} s; nothing written")
        _warn_time_system(args.time_system, solution["epoch"])
        turn = export.spin_turn_per_step_deg(solution, t)
        if turn >= 180.0:
            print(f"spintrack: export: warning: the spin turns {turn:.0f} deg between samples (--step {step:g}); "
                  "readers that interpolate the rotation along the shortest arc get the phase wrong",
                  file=sys.stderr)
        export.write_aem(args.aem, solution, t, covariance_path=args.covariance, time_system=args.time_system)
        written.append(f"{args.aem} ({t.size} SPIN samples, TIME_SYSTEM {args.time_system})")
        if args.covariance:
            written.append(str(args.covariance))
    elif fmt == "spintrack-orbit/1":
        from spintrack.filters.io.orbit_solution import OrbitSolution

        if args.aem or args.covariance:
            raise UsageError("--aem needs a spintrack-solution/1 input")
        if not (args.oem or args.opm):
            raise UsageError("an orbit exports to --oem FILE and/or --opm FILE")
        doc = OrbitSolution.from_json(doc, path=path).to_json()
        if args.step is not None and not args.step > 0 or args.duration is not None and not args.duration >= 0:
            raise UsageError("--step must be > 0 and --duration >= 0")
        if args.oem and (args.start, args.duration, args.step) != (None, None, None):
            try:       # the options alone, before the force model runs
                export.check_sampling(args.start or 0.0, args.duration or 0.0, args.step or 300.0,
                                      names=("--start", "--duration", "--step"))
            except export.SamplingError as exc:
                raise UsageError(str(exc)) from None
        try:
            export.check_orbit_sampling(doc)
        except ValueError as exc:
            raise InputError(path, None, str(exc)) from None
        _warn_time_system(args.time_system, doc.get("epoch"))
        messages = []       # both computed before either is written (the call's outputs commit together)
        if args.oem:
            oem = export.oem_document(doc, time_system=args.time_system, start_s=args.start,
                                      duration_s=args.duration, step_s=args.step)
            messages.append((args.oem, oem, f"{args.oem} ({len(oem.segments[0].data.state_vector)} states with "
                                            f"covariance, TIME_SYSTEM {args.time_system})"))
        if args.opm:
            messages.append((args.opm, export.opm_document(doc, time_system=args.time_system), args.opm))
        for out, message, label in messages:
            export.write_message(out, message)
            written.append(label)
    else:
        raise InputError(path, None, f"format {fmt!r}: expected spintrack-solution/1 or spintrack-orbit/1")
    print("spintrack: export: wrote " + ", ".join(written), file=sys.stderr)
    return EXIT_OK


def _warn_time_system(time_system, epoch) -> None:
    from spintrack.filters.io import ccsds as export

    try:
        early = export.pre_1972_utc(time_system, epoch)
    except (TypeError, ValueError):
        return          # an unreadable epoch is reported by the reader
    if early:
        print(f"spintrack: export: warning: --time-system UTC with an epoch ({epoch}) before 1972-01-01: "
              "the rubber-second UTC, which many readers take as TAI - 10 s (3.2 s off in 1968); "
              "TAI is safer (a COMMENT in the message says so)", file=sys.stderr)
