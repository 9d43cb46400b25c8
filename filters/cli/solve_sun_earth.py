"""``spintrack solve`` on a sun/earth tape (Explorer XI, Moore 1960 Appendix IV).

``spintrack solve TAPE --config data/sensors/explorer11.toml --out SOL.json``
dispatches here when the configuration's ``[sensor] type`` is
``"sun-earth"`` (:func:`run`). The initial approximation is the direct
solution (Appendix III, :func:`spintrack.filters.explorer.observations.initial_approximation`),
the solution the batch least squares of :mod:`spintrack.filters.estimation.batch` with the
:class:`spintrack.models.attitude_explorer.ExplorerSpin` model and the horizon/terminator
decision iterated to a fixed point (:func:`spintrack.filters.explorer.observations.solve_tape`).

Writes ``spintrack-solution/1`` with ``model = "explorer-spin"``: every
parameter of the model (and of the sensor problem) in ``parameters`` with
``ra_deg``/``dec_deg`` of the angular momentum at the epoch (derived from
``xi1_deg``, ``xi2_deg``) and the remaining section-4 keys (``sddot_deg_s2`` =
``sdddot_deg_s3`` = 0, the azimuth being linear; the configuration's nominal
slit angles, unused by the model), the model's own values again in
``model_parameters`` (as the sun-earth filter writes them), ``sigma`` for
the free ones, ``rms_residual_us`` over the time rows, ``identified`` =
counts of Sun / Earth horizon / Earth terminator rows used, and the extra
keys ``rms_by_kind`` (time rows in ms, amplitudes in cosine units),
``earth_edges`` (horizon/terminator counts, classification passes,
stability), ``initial_approximation`` and the batch extensions
(covariance, correlation, rank, warnings). ``--aem`` also writes the CCSDS
AEM of the spin attitude over the tape's span (:mod:`spintrack.filters.io.ccsds`).
"""
from __future__ import annotations

import sys

from spintrack.filters.cli.common import EXIT_OK, UsageError


def solution_document_sun_earth(result, epoch: str, extra=None, slit=None) -> dict:
    """The JSON document of a :class:`spintrack.filters.explorer.observations.SunEarthSolution`. Every key of
    formats.md section 4 is in ``parameters``: the spin accelerations the model lacks are 0 and the slit angles
    ``slit`` (the configuration's nominal ones, :meth:`spintrack.filters.io.config.Config.slit_parameters`), as the
    sun-earth filter writes them."""
    from spintrack.filters.io.solution import SOLUTION_FORMAT, _finite_or_none, _matrix
    from spintrack.models.frames import axis_to_ra_dec, spin_axis

    sol = result.solution
    params = {k: float(v) for k, v in sol.parameters.items()}
    params["s0_deg"] = params["s0_deg"] % 360.0
    ra, dec = axis_to_ra_dec(spin_axis(params["xi1_deg"], params["xi2_deg"]))
    params["ra_deg"], params["dec_deg"] = float(ra), float(dec)
    model_params = {k: v for k, v in params.items() if k not in ("ra_deg", "dec_deg")}
    # the section-4 keys every solution carries (formats.md): the azimuth of explorer-spin is linear
    # (sddot = sdddot = 0 exactly); the slit angles do not enter this model and carry the configuration's
    # nominal values, as the sun-earth filter's solution does
    params.setdefault("sddot_deg_s2", 0.0)
    params.setdefault("sdddot_deg_s3", 0.0)
    for k, v in (slit or {}).items():
        params.setdefault(k, float(v))
    rank = dict(sol.rank)
    rank["condition_number"] = _finite_or_none(rank["condition_number"])
    doc = {
        "format": SOLUTION_FORMAT, "epoch": epoch, "frame": sol.frame, "method": "batch", "model": sol.model,
        "parameters": params, "sigma": {k: v for k, v in sol.sigma.items() if k in sol.free}, "free": list(sol.free),
        "rms_residual_us": _finite_or_none(sol.rms_residual_us), "n_used": int(sol.n_used),
        "n_pulses": int(sol.n_pulses), "identified": [dict(d) for d in sol.identified], "consistency": {},
        "rms_by_kind": sol.rms_by_kind,
        "earth_edges": {"horizon": result.n_horizon, "terminator": result.n_terminator,
                        "classification_passes": result.classification_passes,
                        "changed_per_pass": list(result.changed_per_pass), "stable": result.stable,
                        "grazing": int(result.n_grazing), "ambiguous": int(result.n_ambiguous)},
        "initial_approximation": {k: float(v) for k, v in result.initial.items()},
        "sigma_apriori": {k: v for k, v in sol.sigma_apriori.items() if k in sol.free},
        "variance_factor": _finite_or_none(sol.variance_factor), "iterations": sol.iterations,
        "converged": sol.converged, "termination": sol.termination,
        "covariance": _matrix(sol.labels, sol.covariance), "covariance_apriori": _matrix(sol.labels, sol.covariance_apriori),
        "correlation": _matrix(sol.labels, sol.correlation), "rank": rank, "warnings": list(sol.warnings),
        "rejected": [dict(e) for e in sol.rejected], "model_parameters": model_params,
    }
    if extra:
        doc.update(extra)
    return doc


def run(args, config, tape) -> int:
    """``spintrack solve`` for ``[sensor] type = "sun-earth"`` (the parsed ``args``
    of :mod:`spintrack.filters.cli.solve`, the loaded configuration and tape)."""
    from spintrack.filters.estimation import batch, parameters
    from spintrack.models.attitude_explorer import ExplorerSpin
    from spintrack.filters.explorer import observations as seo
    from spintrack.filters.io.solution import write_solution
    from spintrack.models.errors import InputError

    if getattr(args, "model", "fixed-axis") not in ("fixed-axis", "explorer-spin"):
        raise UsageError("a sun-earth tape is solved with the explorer-spin model")
    for opt in ("labels", "truth"):
        if getattr(args, opt, None):
            raise UsageError(f"--{opt} does not apply to a sun-earth tape (the observations label themselves)")
    if getattr(args, "joint", False) or getattr(args, "per_set", False):
        raise UsageError("--joint and --per-set are not available for a sun-earth tape")
    if getattr(args, "aem", None) and not args.aem_step > 0:
        raise UsageError("--aem-step must be > 0")
    names = parameters.model_parameters(ExplorerSpin)
    free = [f.strip() for f in args.free.split(",") if f.strip()] if args.free else list(config.solve.free)
    unknown = [f for f in free if f not in names]
    if unknown:
        raise UsageError(f"--free: unknown parameter(s) {', '.join(unknown)}; known for explorer-spin: {', '.join(names)}")
    if not free:
        raise UsageError("no free parameters")
    data = seo.read_sun_earth_tape(tape, config)
    if data.t_sun.size + data.t_earth.size < len(free) + 1:
        raise InputError(args.tape, None, f"only {data.t_sun.size} sun and {data.t_earth.size} earth rows for "
                                          f"{len(free)} free parameters")
    init = seo.initial_approximation(data, config)
    reject_k = args.reject_k if args.reject_k and args.reject_k > 0 else None
    result = seo.solve_tape(data, config, init.params, free, reject_k=reject_k)
    extra = {"direct_solution": {"rotations": init.n_rotations, "support": int(init.direct.support),
                                 "scatter_deg": float(init.direct.scatter_deg), "reasons": list(init.direct.reasons)},
             "skipped": dict(data.skipped)}
    doc = solution_document_sun_earth(result, tape.epoch, extra, slit=config.slit_parameters())
    write_solution(args.out, doc)   # validated against section 4 before anything is written
    if getattr(args, "aem", None):   # as solve's write_aem_over_tape (not imported: solve imports this module)
        from spintrack.filters.io import ccsds

        span = float(tape.t.max()) if len(tape) else 0.0
        ccsds.write_aem(args.aem, doc, ccsds.sample_times(0.0, span, args.aem_step))
    if not args.quiet:
        print(batch.format_summary(result.solution, "sun-earth batch solution (Moore Appendix IV)"), file=sys.stderr)
        print(f"  earth edges: {result.n_horizon} horizon, {result.n_terminator} terminator "
              f"({result.classification_passes} classification pass(es), changes {result.changed_per_pass})",
              file=sys.stderr)
    return EXIT_OK
