"""``spintrack solve``: identification, then batch least squares (issue 4).

::

    spintrack solve TAPE --config CFG --out SOLUTION.json [--free a,b,c]
                    [--per-set] [--joint] [--model fixed-axis|precessional]
                    [--labels IDS.csv | --truth TRUTH.json] [--reject-k 2] [--quiet]

Labels (which source and slit made each pulse) come from, in order:
``--labels`` (CSV with columns ``source`` and ``slit``, one row per tape
row, other columns ignored, ``#`` lines skipped), ``--truth`` (a
``spintrack-truth/1`` file's ``rows``), else identification
(:func:`spintrack.filters.identify.pipeline.identify_tape`). Starting values: the
identification's attitude where there is one, else the configuration's
a-priori axis with the azimuth origin and rate from a periodogram of the
labelled transits; fixed parameters keep their configured values.

Writes ``spintrack-solution/1`` (formats.md section 4) atomically; the
summary (parameters with 1-sigma in arcsec and us, RMS residual, sources
used, rejected transits) goes to standard error. Importing this module does
not import jax.
"""
from __future__ import annotations

import sys

from spintrack.filters.cli.common import EXIT_OK, UsageError, aem_sampling


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "solve", help="batch least squares attitude (SCAT/SCOOT) from a tape",
        description="Identify the transits of a tape (or take labels), solve the attitude and slit "
                    "parameters by weighted least squares on transit times, write spintrack-solution/1.")
    p.add_argument("tape", help="transit tape (spintrack-tape/1)")
    p.add_argument("--config", required=True, help="configuration (TOML), or a bundled one by name (ats3-scns, ...)")
    p.add_argument("--out", required=True, help="output solution (JSON, spintrack-solution/1)")
    p.add_argument("--free", help="comma-separated free parameters (overrides [solve] free)")
    p.add_argument("--per-set", action="store_true", help="also solve each data set alone (Tables 3-VI, 4-III)")
    p.add_argument("--joint", action="store_true",
                   help="one solution with per-set azimuth terms and shared axis/slit terms")
    p.add_argument("--model", default="fixed-axis", choices=("fixed-axis", "precessional"),
                   help="attitude model (default fixed-axis)")
    p.add_argument("--labels", help="per-row labels: CSV with columns source,slit (one row per tape row)")
    p.add_argument("--truth", help="take the labels from a simulation truth (spintrack-truth/1)")
    p.add_argument("--reject-k", type=float, default=2.0,
                   help="reject transits beyond this multiple of the RMS and re-solve (default 2, as SCAT; 0: none)")
    p.add_argument("--aem", help="also write a CCSDS AEM (KVN, SPIN) sampled over the tape's span")
    p.add_argument("--aem-step", type=float, default=0.05,
                   help="AEM sample step in seconds (default 0.05: 32 deg of ATS-3 spin)")
    p.add_argument("--quiet", action="store_true", help="no summary on standard error")
    p.set_defaults(func=cmd_solve, paths=(("tape", "config", "labels", "truth"), ("out", "aem")))


def cmd_solve(args) -> int:
    import numpy as np

    from spintrack.filters.estimation import batch, observations, parameters
    from spintrack.filters.io.config import load_config
    from spintrack.models.errors import InputError
    from spintrack.filters.io.solution import solution_document, write_solution
    from spintrack.filters.io.tape_reader import read_tape
    from spintrack.models.attitude import model_by_name

    if args.aem:
        aem_sampling(args.aem_step)
    tape = read_tape(args.tape)
    if args.aem:
        aem_sampling(args.aem_step, tape, args.tape)
    config = load_config(args.config)
    if config.sensor.type == "sun-earth":
        from spintrack.filters.cli.solve_sun_earth import run as run_sun_earth
        return run_sun_earth(args, config, tape)
    model = model_by_name(args.model)
    names = parameters.model_parameters(model)
    free = [f.strip() for f in args.free.split(",") if f.strip()] if args.free else list(config.solve.free)
    if model.name == "precessional" and not args.free:
        raise UsageError("--model precessional needs --free (e.g. xi1_deg,xi2_deg,theta_deg,psi0_deg,psidot_deg_s,"
                         "phi0_deg,phidot_deg_s)")
    unknown = [f for f in free if f not in names]
    if unknown:
        raise UsageError(f"--free: unknown parameter(s) {', '.join(unknown)}; known for {model.name}: {', '.join(names)}")
    if not free:
        raise UsageError("no free parameters")
    if args.labels and args.truth:
        raise UsageError("give --labels or --truth, not both")

    from spintrack.filters.io.labels import read_labels, read_truth_labels

    ident = None
    if args.labels:
        sources, slits = read_labels(args.labels, len(tape))
    elif args.truth:
        sources, slits = read_truth_labels(args.truth, len(tape))
    else:
        try:
            from spintrack.filters.identify.pipeline import identify_tape
        except ImportError:
            raise UsageError("identification (filters/identify/pipeline.py) is not available: give --labels IDS.csv or "
                             "--truth TRUTH.json") from None
        ident = identify_tape(tape, config)
        if not ident.identified:
            raise InputError(args.tape, None, f"identification failed: {ident.reason or ident.status}")
        sources, slits = ident.source, ident.slit

    rotation = None
    if config.frame == "mean-of-date":
        from spintrack.models.ephemeris import mean_of_date_rotation
        from spintrack.models.timescales import time_from_utc

        rotation = mean_of_date_rotation(time_from_utc(tape.epoch))
    obs = observations.observations_from_labels(tape, sources, slits, config, rotation=rotation, frame=config.frame)
    if len(obs) < len(free) + 1:
        raise InputError(args.tape, None, f"only {len(obs)} labelled star/planet transits for {len(free)} free parameters")

    reject_k = args.reject_k if args.reject_k and args.reject_k > 0 else None
    sigma_us = config.sensor.transit_sigma_us

    from spintrack.filters.identify.tape_solution import solve_identified

    widen = not args.free and model.name == "fixed-axis"    # the configuration's default free set (issue 14)
    sol, free, start = solve_identified(obs, config, model, ident, rotation, free, widen, sigma_us, reject_k,
                                        joint=args.joint)
    extra = {"labels_from": "labels" if args.labels else "truth" if args.truth else "identification",
             "skipped": dict(obs.skipped)}
    summaries = [batch.format_summary(sol, "joint solution" if args.joint else "batch solution")]
    if args.per_set:
        per = batch.solve_per_set(obs, {**start, **sol.parameters}, free, model=model, sigma_us=sigma_us,
                                  reject_k=reject_k)
        extra["sets"] = []
        for sid, s in per.items():
            # the set's own pulses (not the tape's), and the azimuth sigma at the set's own mid time: s0 refers
            # to the tape epoch, so its sigma grows with the set's distance from it (issue 18, small things)
            s.n_pulses = int(np.count_nonzero((np.asarray(tape.kind) == "pulse") & (tape.set_id == sid)))
            t_set = obs.t[obs.set_id == sid]
            own_epoch = 0.5 * (float(t_set.min()) + float(t_set.max()))
            d = solution_document(s, tape.epoch)
            keep = ("parameters", "sigma", "sigma_apriori", "rms_residual_us", "n_used", "n_pulses", "identified",
                    "rank", "warnings", "converged", "iterations", "rejected", "covariance")
            entry = {"set": int(sid), **{k: d[k] for k in keep}}
            own_sigma = batch.azimuth_sigma_at(s, own_epoch)
            if own_sigma is not None:
                entry["own_epoch"] = {"t_s": own_epoch, "sigma_s_deg": own_sigma}
            extra["sets"].append(entry)
            summaries.append(batch.format_summary(s, f"set {sid}", own_epoch_s=own_epoch,
                                                  pulses_of=f"pulses in set {sid}"))
    doc = solution_document(sol, tape.epoch, extra=extra)
    write_solution(args.out, doc)
    if args.aem:
        write_aem_over_tape(args.aem, doc, tape, args.aem_step)
    if not args.quiet:
        print("\n".join(summaries), file=sys.stderr)
    return EXIT_OK


def write_aem_over_tape(path, solution: dict, tape, step_s: float) -> None:
    """CCSDS AEM (SPIN) of ``solution`` every ``step_s`` seconds over the tape's span."""
    from spintrack.filters.io import ccsds as export

    aem_sampling(step_s, tape)
    span = float(tape.t.max()) if len(tape) else 0.0
    export.write_aem(path, solution, export.sample_times(0.0, span, step_s))


