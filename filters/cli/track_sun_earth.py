"""``spintrack track`` on a sun/earth tape (Explorer XI, seed 000): EKF or UKF row by row.

::

    spintrack track TAPE --config data/sensors/explorer11.toml --filter ekf|ukf --out SOL.json
                    [--smooth] [--truth TRUTH.json] [--free a,b,c] [--axis-noise ARCSEC_PER_SQRT_H]
                    [--inflate K] [--stream]

:func:`run` is reached from :func:`spintrack.filters.cli.track.cmd_track` when the
configuration's ``[sensor] type`` is ``"sun-earth"``. Steps:

1. the tape's geometry per row (:func:`spintrack.filters.explorer.observations.read_sun_earth_tape`:
   DE421 Sun seen from the spacecraft, the ``[orbit]`` Earth vector);
2. initialisation as the slit tracker does it: a batch solve of the rows in
   the first :data:`INIT_WINDOW_S` seconds (Appendix IV with the
   horizon/terminator decision, :func:`spintrack.filters.explorer.observations.solve_tape`,
   free = the configuration's ``[solve] free``), its covariance times
   ``--inflate`` (default 100) for those terms and :data:`PRIOR_SIGMA` for the
   other state terms (precession rates +-10 deg/day: Explorer IV's rate);
   if that solve fails, Moore's direct solution
   (:func:`spintrack.filters.explorer.observations.initial_approximation`) with
   :data:`DIRECT_SIGMA`;
3. the filter (:mod:`spintrack.filters.explorer.sun_earth_filter`) from the epoch over every
   row, earth edges classified (horizon / terminator) at each prior;
4. ``spintrack-solution/1`` with method ``ekf`` / ``ukf`` (``+rts`` when
   smoothed), model ``explorer-spin``, the final estimate referred to the
   tape epoch, ``consistency`` (NIS over the used rows, per kind, whiteness;
   NEES with ``--truth``).

Default state: ``[solve] free`` plus the precession rates ``xi1dot_deg_day``,
``xi2dot_deg_day`` (so that precession is tracked), restricted to the
trackable terms (:data:`spintrack.filters.explorer.sun_earth_model.STATE_ORDER`). Process noise:
:class:`spintrack.filters.explorer.sun_earth_model.SunEarthProcessNoise` defaults, ``--axis-noise``
overrides the axis random walk; ``args.rate_noise`` ((deg/day)/sqrt(day)) and
``args.terminator_sigma_ms`` are honoured when the parser provides them.

The solution's ``parameters`` block carries the section-4 keys; the slit
angles (``gamma_deg``, ``sigma_deg``, ``epsilon_deg``), which Explorer XI
does not have, carry the configuration's nominal values as fixed keys;
``model_parameters`` holds every ExplorerSpin and calibration term.
"""
from __future__ import annotations

import json
import math
import sys

import numpy as np

from spintrack.filters.cli.common import EXIT_OK, UsageError, read_truth

INIT_WINDOW_S = 3000.0        # as the direct solution's window (sun_earth_observations.DIRECT_WINDOW_S)
PRIOR_SIGMA = {"xi1_deg": 2.0, "xi2_deg": 2.0, "xi1dot_deg_day": 10.0, "xi2dot_deg_day": 10.0, "s0_deg": 2.0,
               "sdot_deg_s": 0.01, "sun_gain": 0.1, "sun_gain_drift_per_day": 0.1, "earth_field_radius_deg": 0.5}
DIRECT_SIGMA = dict(PRIOR_SIGMA, xi1_deg=3.0, xi2_deg=3.0, s0_deg=3.0)


def _window(data, t_end: float):
    """The rows of a SunEarthTape up to ``t_end``."""
    from dataclasses import replace

    s = data.t_sun <= t_end
    e = data.t_earth <= t_end
    return replace(data, t_sun=data.t_sun[s], amplitude=data.amplitude[s], sun_at_spike=data.sun_at_spike[s],
                   row_sun=data.row_sun[s], set_sun=data.set_sun[s], t_earth=data.t_earth[e],
                   earth_kind=data.earth_kind[e], earth_vector=data.earth_vector[e], sun_at_edge=data.sun_at_edge[e],
                   row_earth=data.row_earth[e], set_earth=data.set_earth[e])


def initialise(data, config, layout, inflate: float):
    """(epoch parameters, covariance over layout.free at t = 0, info)."""
    from spintrack.filters.explorer import observations as seo

    t_first = float(min(data.t_sun.min(), data.t_earth.min() if data.t_earth.size else np.inf))
    sub = _window(data, t_first + INIT_WINDOW_S)
    free = [k for k in config.solve.free if k in layout.free]
    cov = np.diag([PRIOR_SIGMA[k] ** 2 for k in layout.free])
    try:
        approx = seo.initial_approximation(sub, config)
        sol = seo.solve_tape(sub, config, params0=approx.params, free=free)
        b = sol.solution
        if not b.converged or b.rank["deficient"]:
            raise RuntimeError(f"batch solve failed: {b.termination}")
        params = dict(b.parameters)
        idx = [b.labels.index(k) for k in free]
        C = np.asarray(b.covariance_apriori)[np.ix_(idx, idx)] * inflate
        pos = [layout.index[k] for k in free]
        cov[np.ix_(pos, pos)] = C
        info = {"how": f"batch solve of the first {INIT_WINDOW_S:.0f} s ({b.n_used} rows) x {inflate:g}",
                "batch_rms_residual_us": float(b.rms_residual_us)}
    except Exception as exc:  # noqa: BLE001 -- any failure of the batch start falls back to Moore's direct solution
        approx = seo.initial_approximation(data, config)
        params = dict(approx.params)
        cov = np.diag([DIRECT_SIGMA[k] ** 2 for k in layout.free])
        info = {"how": f"direct solution ({approx.n_rotations} rotations); batch start failed: {exc}"}
    params.update({k: v for k, v in seo.sensor_parameters(config).items() if k not in params})
    return params, cov, info


def rows_of(data):
    """:class:`~spintrack.filters.explorer.sun_earth_model.SunEarthRows` from a SunEarthTape: a time row per spike, an amplitude row where
    present, an earth row per edge (channel decided by the filter)."""
    from spintrack.filters.explorer.sun_earth_model import KIND_AMPLITUDE, KIND_EARTH, KIND_SUN, SunEarthRows

    ok = np.isfinite(data.amplitude)
    ns, na, ne = data.t_sun.size, int(ok.sum()), data.t_earth.size
    return SunEarthRows(
        t=np.concatenate([data.t_sun, data.t_sun[ok], data.t_earth]),
        kind=np.concatenate([np.full(ns, KIND_SUN), np.full(na, KIND_AMPLITUDE), np.full(ne, KIND_EARTH)]),
        channel=np.concatenate([np.zeros(ns + na, dtype=np.int64), np.full(ne, -1)]),
        sun_unit=np.concatenate([data.sun_at_spike, data.sun_at_spike[ok], data.sun_at_edge]),
        earth_vector_er=np.concatenate([np.zeros((ns + na, 3)), data.earth_vector]),
        amplitude=np.concatenate([np.full(ns, np.nan), data.amplitude[ok], np.full(ne, np.nan)]),
        row=np.concatenate([data.row_sun, data.row_sun[ok], data.row_earth]))


def _layout(args, config):
    """The state layout of ``--free`` (default: ``[solve] free`` plus the precession rates)."""
    from spintrack.filters.explorer.sun_earth_model import SunEarthLayout

    if args.free:
        wanted = [f.strip() for f in args.free.split(",") if f.strip()]
    else:
        wanted = list(dict.fromkeys(list(config.solve.free) + ["xi1dot_deg_day", "xi2dot_deg_day"]))
    try:
        return SunEarthLayout(wanted)
    except (KeyError, ValueError) as exc:
        raise UsageError(f"--free: {exc}") from None


def _settings(args, config):
    """(process noise, filter settings): the defaults, ``--axis-noise`` and, when the parser gives
    them, ``args.rate_noise`` and ``args.terminator_sigma_ms``; measurement sigmas from the configuration."""
    from dataclasses import replace

    from spintrack.filters.explorer.sun_earth_filter import SunEarthSettings
    from spintrack.filters.explorer.sun_earth_model import SunEarthProcessNoise

    noise = SunEarthProcessNoise()
    changes = {}
    if args.axis_noise is not None:
        changes["axis_arcsec_per_sqrt_h"] = float(args.axis_noise)
    if getattr(args, "rate_noise", None) is not None:
        changes["rate_deg_day_per_sqrt_day"] = float(args.rate_noise)
    if changes:
        noise = replace(noise, **changes)
    term = getattr(args, "terminator_sigma_ms", None)
    extra = {} if term is None else {"terminator_sigma_s": float(term) * 1e-3}   # default: config's
    return noise, SunEarthSettings.from_config(config, kind=args.filter, process=noise, **extra)


STREAM_FORMAT = "spintrack-sun-earth-stream/1"   # docs/schemas/sun-earth-stream-line.schema.json


def _stream_updates(free):
    """``on_update(up, f)`` printing one ``spintrack-sun-earth-stream/1`` JSON line per used row on standard output
    (``--stream``; docs/formats.md, "Stream lines"): the row, its innovation and NIS, the state at the row's time
    ``t`` (the spin azimuth there as ``s_deg``, s(t) mod 360) and its 1-sigma, and ``s0_deg``, the azimuth at the
    tape epoch that the state implies."""
    from spintrack.filters.explorer.sun_earth_model import KIND_NAMES

    out = sys.stdout
    names = ["s_deg" if k == "s0_deg" else k for k in free]

    def on_update(up, f):
        if not up.used:
            return
        line = {"format": STREAM_FORMAT, "t": up.t, "row": up.row, "kind": KIND_NAMES[up.kind],
                "channel": up.channel, "innovation": up.innovation, "nis": up.nis,
                "state": {k: float(v) for k, v in zip(names, f.x)},
                "sigma": {k: float(math.sqrt(max(f.P[i, i], 0.0))) for i, k in enumerate(names)},
                "s0_deg": float(f.epoch_estimate()[0]["s0_deg"])}
        out.write(json.dumps(line) + "\n")
        out.flush()

    return on_update


def solution_document(res, cons, tape, data, config, layout, args, noise, settings, info) -> dict:
    """The ``spintrack-solution/1`` document of a :class:`spintrack.filters.explorer.sun_earth_filter.SunEarthResult`
    (smoothed with ``--smooth``; module docstring): parameters with the configuration's slit angles,
    every model parameter, covariance, final state, initialisation, process noise and measurement sigmas."""
    from spintrack.filters.explorer.sun_earth_model import KIND_AMPLITUDE, KIND_EARTH
    from spintrack.filters.io.solution import minimal_document

    use_smooth = args.smooth and res.smoothed_parameters is not None
    params = res.smoothed_parameters if use_smooth else res.parameters
    cov = res.smoothed_covariance if use_smooth else res.covariance
    sigma = res.sigma(smoothed=use_smooth)
    used = [u for u in res.updates if u.used]
    y_time = np.array([u.innovation for u in used if u.kind != KIND_AMPLITUDE])
    counts = {}
    for u in used:
        name = "Sun" if u.kind != KIND_EARTH else ("Earth terminator" if u.channel == 1 else "Earth horizon")
        name += " amplitude" if u.kind == KIND_AMPLITUDE else ""
        counts[name] = counts.get(name, 0) + 1
    doc_params = dict(params)
    doc_params.update(config.slit_parameters())
    doc = minimal_document(tape.epoch, doc_params, frame=config.frame,
                           method=args.filter + ("+rts" if use_smooth else ""), model="explorer-spin",
                           sigma=sigma, free=layout.free,
                           rms_residual_us=float(np.sqrt(np.mean(y_time ** 2))) * 1e6 if y_time.size else 0.0,
                           n_used=len(used), n_pulses=int(data.n_rows),
                           identified=[{"source": k, "slit": 0, "n": n} for k, n in
                                       sorted(counts.items(), key=lambda kv: -kv[1])],
                           consistency=cons)
    doc["model_parameters"] = {k: float(v) for k, v in params.items()}
    doc["covariance"] = {"labels": list(layout.free), "matrix": np.asarray(cov).tolist()}
    final = {k: float(v) for k, v in zip(layout.free, res.final_x)}
    final["t"] = float(res.final_t)
    doc["final_state"] = final
    doc["final_sigma"] = {k: float(math.sqrt(max(res.final_P[i, i], 0.0))) for i, k in enumerate(layout.free)}
    if use_smooth:
        doc["smoothed"] = True
    doc["initialisation"] = info
    doc["n_rejected"] = int(res.n_rejected)
    doc["seconds_per_update"] = float(res.seconds_per_update)
    doc["process_noise"] = {k: float(getattr(noise, k)) for k in ("axis_arcsec_per_sqrt_h", "rate_deg_day_per_sqrt_day",
                                                                  "spin_accel_deg_s_per_sqrt_s", "gain_per_sqrt_day",
                                                                  "field_radius_deg_per_sqrt_day")}
    doc["measurement_sigma"] = {"sun_s": settings.sun_sigma_s, "earth_s": settings.earth_sigma_s,
                                "terminator_s": settings.terminator_sigma(), "amplitude": settings.amplitude_sigma}
    return doc


def run(args, config, tape) -> int:
    """``spintrack track`` for a ``[sensor] type = "sun-earth"`` configuration (module docstring).
    ``tape``: a :class:`spintrack.filters.io.tape.Tape`, or None to read ``args.tape``."""
    from spintrack.filters.explorer import sun_earth_filter as sef
    from spintrack.filters.explorer import observations as seo
    from spintrack.filters.io.solution import write_solution

    if args.tape == "-" and tape is None:
        raise UsageError("track: a sun-earth tape is read from a file, not standard input")
    if getattr(args, "labels_from_truth", False):
        raise UsageError("--labels-from-truth applies to slit-scanner tapes (sun/earth rows carry no labels)")
    if tape is None:
        from spintrack.filters.io.tape_reader import read_tape

        tape = read_tape(args.tape)
    layout = _layout(args, config)
    truth = read_truth(args.truth) if args.truth else None
    noise, settings = _settings(args, config)

    data = seo.read_sun_earth_tape(tape, config)
    params0, cov0, info = initialise(data, config, layout, float(args.inflate))
    print(f"spintrack: track: start at the epoch from {info['how']}", file=sys.stderr, flush=True)
    rows = rows_of(data)
    res = sef.track_rows(rows, layout.free, params0, cov0, settings, t0=0.0, smooth=args.smooth,
                         on_update=_stream_updates(layout.free) if args.stream else None)

    errors = covs = None
    if truth is not None:
        errors, covs = sef.state_errors(res, sef.truth_from_params(layout, truth["parameters"]))
    cons = sef.consistency(res, errors, covs)
    doc = solution_document(res, cons, tape, data, config, layout, args, noise, settings, info)
    write_solution(args.out, doc)
    print(f"spintrack: track: {doc['n_used']} updates of {len(rows)} rows ({res.n_rejected} gated), NIS mean "
          f"{cons['nis_mean']:.3f} (95 % {cons['nis_bounds95'][0]:.3f}-{cons['nis_bounds95'][1]:.3f})"
          + (f", NEES mean {cons['nees_mean']:.2f} (dim {cons['nees_dim']})" if "nees_mean" in cons else ""),
          file=sys.stderr)
    return EXIT_OK
