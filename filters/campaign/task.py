"""One campaign task: one tape through the stages (identify, solve, track), on a Dask worker.

:func:`run_task` takes a :class:`~spintrack.filters.campaign.spec.Task` and returns a plain dict: the
status (``ok`` or ``failed`` with its reason), the table rows (:mod:`.table`) and the per-tape output
files as text (``ids.csv``, ``solution.json``, ``track.json``, for a simulation ``tape.csv`` and
``truth.json``). The worker writes nothing: the client writes the files (atomically, under
``DIR/tapes/KEY/``), so a worker needs only the tapes and the configuration, not the output folder,
and a worker killed mid-task leaves nothing behind.

It calls the library functions the single commands call (docs/api.md): ``simulate``,
``identify_tape``, the batch solve of ``spintrack solve``
(:func:`~spintrack.filters.identify.tape_solution.solve_identified`: default free set widened), ``solve_per_set``,
``track_tape`` with ``track``'s initialiser, ``consistency_block``; the documents are those of
``solve --per-set`` and ``track``. Bad input (an unreadable tape, a failed identification, a filter
that never acquired) is a failed task with its reason, never an exception out of the task.
"""
from __future__ import annotations

import json
import os
import time
import traceback
from types import SimpleNamespace

REJECT_K = 2.0           # as spintrack solve's default (SCAT's rejection at twice the RMS)


def _tape(task, files):
    """The tape, its truth parameters (a simulation's, else None) and its truth labels."""
    if not task.simulated:
        from spintrack.filters.io.tape_reader import read_tape

        return read_tape(task.tape), None, None
    import dataclasses

    from spintrack.filters.io.scenarios import load_scenario
    from spintrack.filters.io.simulation import simulation_to_tape, truth_document
    from spintrack.filters.io.tape import format_tape
    from spintrack.models.simulator import simulate

    scenario = load_scenario(task.scenario)
    if task.sets is not None:
        scenario = dataclasses.replace(scenario, n_sets=task.sets)
    sim = simulate(scenario, task.seed)
    tape = simulation_to_tape(scenario, sim)
    files["tape.csv"] = format_tape(tape)
    files["truth.json"] = json.dumps(truth_document(sim), indent=1) + "\n"
    truth = {k: float(v) for k, v in sim.truth["parameters"].items()}
    return tape, truth, (list(sim.source), sim.slit)


def _rotation(config, tape):
    if config.frame != "mean-of-date":
        return None
    from spintrack.models.ephemeris import mean_of_date_rotation
    from spintrack.models.timescales import time_from_utc

    return mean_of_date_rotation(time_from_utc(tape.epoch))


class Failed(Exception):
    """A stage that cannot give an answer for this tape (the task's reason)."""


def _identify(tape, config, files):
    from spintrack.filters.identify.pipeline import identify_tape

    ident = identify_tape(tape, config)
    if not ident.identified:
        raise Failed(f"identification failed: {ident.reason or ident.status}")
    lines = ["source,slit"] + [f"{s},{int(sl)}" if s else "," for s, sl in zip(ident.source, ident.slit)]
    files["ids.csv"] = "\n".join(lines) + "\n"
    return ident


def _solve(task, tape, config, ident, labels, files):
    """``spintrack solve --per-set``: (the tape's solution, {set: solution}, its document)."""
    import numpy as np

    from spintrack.filters.estimation import batch, observations
    from spintrack.filters.identify.tape_solution import solve_identified
    from spintrack.filters.io.solution import solution_document, validate
    from spintrack.models.attitude import model_by_name

    model = model_by_name("fixed-axis")
    sources, slits = (ident.source, ident.slit) if ident is not None else labels
    rotation = _rotation(config, tape)
    obs = observations.observations_from_labels(tape, sources, slits, config, rotation=rotation, frame=config.frame)
    free = list(task.free or config.solve.free)
    if len(obs) < len(free) + 1:
        raise Failed(f"only {len(obs)} labelled star/planet transits for {len(free)} free parameters")
    sigma_us = config.sensor.transit_sigma_us

    sol, free, start = solve_identified(obs, config, model, ident, rotation, free, not task.free, sigma_us, REJECT_K)
    per = batch.solve_per_set(obs, {**start, **sol.parameters}, free, model=model, sigma_us=sigma_us,
                              reject_k=REJECT_K)
    extra = {"labels_from": "identification" if ident is not None else "truth", "skipped": dict(obs.skipped),
             "sets": []}
    for sid, s in per.items():
        s.n_pulses = int(np.count_nonzero((np.asarray(tape.kind) == "pulse") & (tape.set_id == sid)))
        d = solution_document(s, tape.epoch)
        extra["sets"].append({"set": int(sid), **{k: d[k] for k in ("parameters", "sigma", "rms_residual_us",
                                                                      "n_used", "n_pulses", "converged")}})
    doc = solution_document(sol, tape.epoch, extra=extra)
    files["solution.json"] = json.dumps(validate(doc), indent=1) + "\n"
    return sol, per, doc


def _track(task, tape, config, truth, files):
    """``spintrack track`` (with ``--truth`` for a simulation): (the result, its consistency block)."""
    from spintrack.filters.estimation.consistency import consistency_block
    from spintrack.filters.io.solution import validate
    from spintrack.filters.scanner.results import truth_state_errors
    from spintrack.filters.scanner.scan_engine import track_tape
    from spintrack.filters.scanner.state import FilterSettings, Layout, ProcessNoise
    from spintrack.filters.scanner.track_document import solution_document
    from spintrack.filters.scanner.tracker import batch_initializer

    layout = Layout(list(task.free) if task.free else list(dict.fromkeys(list(config.solve.free) + ["sddot_deg_s2"])))
    noise = ProcessNoise.configured(config.track)
    settings = FilterSettings(kind=task.filter, sigma_us=config.sensor.transit_sigma_us, process=noise)
    rotation = _rotation(config, tape)
    init = batch_initializer(config, layout.free, labels=None, rotation=rotation, frame=config.frame)
    try:
        res = track_tape(tape, config, layout.free, settings, initializer=init, rotation=rotation, smooth=task.smooth)
    except RuntimeError as exc:          # the filter never acquired, as `track` reports it
        raise Failed(f"track: {exc}") from None
    errors = covs = None
    if truth is not None:
        errors, covs = truth_state_errors(res, truth, smoothed=task.smooth and res.smoothed_parameters is not None)
    cons = consistency_block(res.updates, errors, covs)
    doc = solution_document(res, cons, tape.epoch, config, layout, SimpleNamespace(smooth=task.smooth,
                                                                                   filter=task.filter), noise)
    files["track.json"] = json.dumps(validate(doc), indent=1) + "\n"
    return res, cons, doc


def run_task(task) -> dict:
    """Run one task (on a worker); never raises for bad input: a failed task is a result with its reason."""
    from spintrack.filters.campaign.table import failed_rows, task_rows
    from spintrack.filters.io.config import load_config
    from spintrack.models.errors import InputError

    started = time.perf_counter()
    files, timing = {}, {}
    out = {"key": task.key, "name": task.name, "pid": os.getpid(), "files": files, "timing": timing}
    tape = None
    try:
        config = load_config(task.config_path)
        tape, truth, labels = _tape(task, files)
        timing["read_s"] = time.perf_counter() - started
        ident = solved = tracked = None
        if "identify" in task.stages:
            t = time.perf_counter()
            ident = _identify(tape, config, files)
            timing["identify_s"] = time.perf_counter() - t
        if "solve" in task.stages:
            t = time.perf_counter()
            solved = _solve(task, tape, config, ident, labels, files)
            timing["solve_s"] = time.perf_counter() - t
        if "track" in task.stages:
            t = time.perf_counter()
            tracked = _track(task, tape, config, truth, files)
            timing["track_s"] = time.perf_counter() - t
        out.update(status="ok", reason="", rows=task_rows(task, tape, ident, solved, tracked, truth))
    except (InputError, Failed) as exc:
        out.update(status="failed", reason=str(exc), rows=failed_rows(task, tape, str(exc)))
    except Exception as exc:  # noqa: BLE001 - a bug on one tape must not stop the campaign
        reason = f"internal error: {type(exc).__name__}: {exc}"
        out.update(status="failed", reason=reason, rows=failed_rows(task, tape, reason),
                   traceback=traceback.format_exc())
    out["seconds"] = time.perf_counter() - started
    for row in out["rows"]:
        row["task_seconds"] = out["seconds"]
    return out
