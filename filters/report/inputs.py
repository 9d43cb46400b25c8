"""What a report is drawn from (issue 8): the solution, its tape and labels, the recomputed residuals.

:func:`gather` collects a :class:`ReportInputs` for a ``spintrack-solution/1`` document and its
tape: the labels (:func:`labels_for`: ``--labels``, ``--truth`` or identification), the post-fit
transit-time residuals recomputed with :func:`spintrack.filters.estimation.batch_problem.residual_function`
at the solution's parameters (:func:`post_fit_residuals`), the transit sigma scaled by the
solution's variance factor, and every star-scanner pulse with its label. A filter solution holds
only summaries of NIS; the per-update series is recomputed by running the same filter again
(:func:`rerun_filter`, the settings ``spintrack track`` wrote) and checked against the file's
``nis_mean``. The figures (:mod:`spintrack.filters.report.figures`) and the summary
(:mod:`spintrack.filters.report.summary`) read only the :class:`ReportInputs`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class ReportInputs:
    """What the figures are drawn from (all numbers in the units named)."""

    solution: dict
    tape_name: str
    epoch: str
    method: str
    t_s: np.ndarray                 # transit times of the labelled transits, s after epoch
    residual_us: np.ndarray
    source: list
    slit: np.ndarray
    set_id: np.ndarray
    rejected: np.ndarray            # bool per transit
    sigma_us: float
    pulse_t_s: np.ndarray           # every star-scanner pulse
    pulse_source: list              # its label or None
    pulse_slit: np.ndarray
    pulse_set: np.ndarray
    labels_from: str
    truth: dict | None = None
    filter_series: dict | None = None
    per_set: list | None = None     # per-set solutions the report computed (the solution file had none)
    notes: list = field(default_factory=list)
    metadata: dict = field(default_factory=dict)   # the tape's header (spacecraft, scenario: the figures' titles)


def config_for(tape, config_path=None, tape_path=None):
    """The configuration: ``config_path``, else the one the tape's ``# config:`` line names
    (:func:`tape_config_path`)."""
    from spintrack.filters.io.config import load_config
    from spintrack.models.errors import InputError

    if config_path:
        return load_config(config_path)
    where = str(tape_path) if tape_path not in (None, "-") else "<tape>"
    path, line = tape_config_path(tape, tape_path)
    try:
        return load_config(path)
    except InputError as exc:
        # the file was chosen by the tape, not by the user: say where, never what it holds
        raise InputError(where, line, f"the configuration its '# config:' line names, {path}, is not a valid "
                                      f"configuration (line {exc.line or '-'}); check it with --config {path}") from None


def tape_config_path(tape, tape_path=None):
    """``(path, line)``: the file the tape's ``# config:`` line names, and that line's number.

    A path taken from a file is trusted only inside the tape's folder or the bundled data
    (issue 16, item 8): the name must be relative, end in ``.toml`` and stay, once resolved
    (``..`` and links followed), inside the tape's folder (looked at first) or the bundled
    ``data/`` (where ``spintrack simulate`` points, ``sensors/ats3-scns.toml``). Anything else
    is an :class:`~spintrack.models.errors.InputError` naming the tape and the line; nothing of the named file is read."""
    from spintrack.models.errors import InputError
    from spintrack.models.paths import data_dir

    where = str(tape_path) if tape_path not in (None, "-") else "<tape>"
    line = _metadata_line(tape_path, "config")
    name = tape.metadata.get("config")
    if not name:
        raise InputError(where, None, "the tape names no configuration: give --config CFG")
    given = Path(name)
    if given.is_absolute() or given.drive or given.suffix != ".toml":
        raise InputError(where, line, f"its '# config:' line names {name!r}: only a relative .toml file in the "
                                      f"tape's folder or the bundled data is followed; give --config CFG")
    folders = ([Path(tape_path).resolve().parent] if where != "<tape>" else []) + [data_dir().resolve()]
    for folder in folders:
        candidate = (folder / given).resolve()
        if candidate.is_relative_to(folder) and candidate.is_file():
            return candidate, line
    raise InputError(where, line, f"its '# config:' line names {name!r}, which is not a file inside the tape's "
                                  f"folder or the bundled data; give --config CFG")


def _metadata_line(tape_path, key):
    """The line number of ``# key:`` in the tape's header (None if it cannot be found)."""
    if tape_path in (None, "-"):
        return None
    try:
        with open(tape_path, encoding="utf-8", errors="replace") as fh:
            for number, text in enumerate(fh, start=1):
                if not text.startswith("#"):
                    return None
                if text[1:].split(":", 1)[0].strip() == key:
                    return number
    except OSError:
        return None
    return None


def labels_for(tape, config, labels_path=None, truth_path=None):
    """``(sources, slits, where)``: --labels, --truth or identification."""
    from spintrack.filters.io.labels import read_labels, read_truth_labels
    from spintrack.models.errors import InputError

    if labels_path:
        s, sl = read_labels(labels_path, len(tape))
        return s, sl, f"labels {Path(labels_path).name}"
    if truth_path:
        s, sl = read_truth_labels(truth_path, len(tape))
        return s, sl, "simulation truth"
    from spintrack.filters.identify.pipeline import identify_tape

    ident = identify_tape(tape, config)
    if not ident.identified:
        raise InputError("<tape>", None, f"identification failed: {ident.reason or ident.status}")
    return ident.source, ident.slit, "identification"


def model_parameter_values(doc) -> tuple:
    """``(model, {name: value})`` the residuals are evaluated at."""
    from spintrack.filters.estimation import parameters
    from spintrack.models.attitude import model_by_name

    model = model_by_name(doc.get("model", "fixed-axis"))
    values = dict(doc["parameters"])
    if model.name != "fixed-axis" and doc.get("model_parameters"):
        values = dict(doc["model_parameters"])
    return model, {k: float(values[k]) for k in parameters.model_parameters(model)}


def post_fit_residuals(doc, obs):
    """Residuals (us) of every transit of ``obs`` at the solution's parameters."""
    from spintrack.filters.estimation import batch_problem, parameters

    model, params = model_parameter_values(doc)
    fun, _, x0, _ = batch_problem.residual_function(obs, params, ["s0_deg"] if model.name == "fixed-axis"
                                                    else [parameters.model_parameters(model)[0]], model=model)
    return np.asarray(fun(x0), dtype=float) * 1e6


def _mean_of_date_rotation(tape):
    """ICRS -> mean of date at the tape's epoch (:func:`spintrack.models.ephemeris.mean_of_date_rotation`)."""
    from spintrack.models.ephemeris import mean_of_date_rotation
    from spintrack.models.timescales import time_from_utc

    return mean_of_date_rotation(time_from_utc(tape.epoch))


def is_filter(doc) -> bool:
    return str(doc.get("method", "")).split("+")[0] in ("ekf", "ukf")


def rerun_filter(doc, tape, config, truth=None, inflate=100.0):
    """Per-update NIS, innovations, S and (with a truth) NEES of a filter
    solution, recomputed by running the tracking engine
    (:func:`spintrack.filters.scanner.scan_engine.track_tape`) with the settings in
    the file (filter kind, free set, process noise; the initial-covariance
    inflation is not stored: ``inflate``, track's default)."""
    from spintrack.filters.estimation.consistency import nees
    from spintrack.filters.scanner.results import truth_state_errors
    from spintrack.filters.scanner.state import FilterSettings, Layout, ProcessNoise
    from spintrack.filters.scanner.tracker import batch_initializer

    kind = str(doc["method"]).split("+")[0]
    pn = doc.get("process_noise") or {}
    noise = ProcessNoise(axis_arcsec_per_sqrt_h=pn.get("axis_arcsec_per_sqrt_h", ProcessNoise().axis_arcsec_per_sqrt_h),
                         slit_arcsec_per_sqrt_h=pn.get("slit_arcsec_per_sqrt_h", 0.0))
    settings = FilterSettings(kind=kind, sigma_us=config.sensor.transit_sigma_us, process=noise)
    layout = Layout(list(doc["free"]))
    rotation = None
    if config.frame == "mean-of-date":
        from spintrack.models.ephemeris import mean_of_date_rotation
        from spintrack.models.timescales import time_from_utc

        rotation = mean_of_date_rotation(time_from_utc(tape.epoch))
    init = batch_initializer(config, layout.free, rotation=rotation, frame=config.frame)
    from spintrack.filters.scanner.scan_engine import track_tape

    res = track_tape(tape, config, layout.free, settings, initializer=init, inflate=inflate, rotation=rotation)
    out = {"t_s": np.array([u.t for u in res.updates]), "nis": np.array([u.nis for u in res.updates]),
           "innovation_us": np.array([u.innovation_s for u in res.updates]) * 1e6,
           "S_us2": np.array([u.S_s2 for u in res.updates]) * 1e12}
    try:  # the filtered spin axis along the pass (posterior of each update)
        ix = [res.layout.index["xi1_deg"], res.layout.index["xi2_deg"]]
        ks = np.array([u.k for u in res.updates])
        ts = np.asarray(res.history["t"], dtype=float)
        if ks.size and ks.max() < ts.size and np.allclose(ts[ks], out["t_s"]):
            xs = np.asarray(res.history["x_post"], dtype=float)[ks]
            Ps = np.asarray(res.history["P_post"], dtype=float)[ks]
            out["axis_xi_deg"] = xs[:, ix]
            out["axis_cov_deg2"] = Ps[:, ix][:, :, ix]
    except (KeyError, IndexError, ValueError, TypeError):
        pass
    if truth is not None:
        errors, covs = truth_state_errors(res, {k: float(v) for k, v in truth["parameters"].items()})
        out["nees"] = nees(errors, covs)
        out["nees_dim"] = int(errors.shape[1])
    return out


def per_set_solutions(doc, obs, config) -> list | None:
    """Each data set solved alone (as ``solve --per-set``: the solution's free set, started at its
    parameters, rejection at 2 RMS) when the solution file holds no per-set solutions, so the sky
    track shows the axis set by set (issue 18); ``[{set, document}]``, None for a single set."""
    from spintrack.filters.estimation import batch
    from spintrack.filters.io.solution import solution_document

    sets = [int(s) for s in obs.sets()]
    free = list(doc.get("free") or [])
    if len(sets) < 2 or not free:
        return None
    sigma_us = float(doc.get("transit_sigma_us") or config.sensor.transit_sigma_us)
    start = {k: float(v) for k, v in doc["parameters"].items()}
    out = []
    for sid, s in batch.solve_per_set(obs, start, free, sigma_us=sigma_us, reject_k=2.0).items():
        if s.converged and len(obs.t[obs.set_id == sid]) > len(free):
            out.append({"set": int(sid), **solution_document(s, doc["epoch"])})
    return out or None


def gather(doc, tape, config, tape_name, labels_path=None, truth_path=None, filter_series=True) -> ReportInputs:
    """Everything the figures need, from a solution, its tape and labels."""
    from spintrack.filters.estimation import observations

    sources, slits, where = labels_for(tape, config, labels_path, truth_path)
    rotation = _mean_of_date_rotation(tape) if doc.get("frame", config.frame) == "mean-of-date" else None
    obs = observations.observations_from_labels(tape, sources, slits, config, rotation=rotation,
                                                frame=doc.get("frame", "ICRF"))
    r_us = post_fit_residuals(doc, obs)
    rejected_rows = {int(e["row"]) for e in doc.get("rejected", []) if "row" in e}
    rejected = np.array([int(r) in rejected_rows for r in obs.row], dtype=bool)
    sigma_us = float(doc.get("transit_sigma_us") or config.sensor.transit_sigma_us)
    vf = doc.get("variance_factor")
    if vf:
        sigma_us *= math.sqrt(float(vf))
    pulse = np.asarray(tape.kind) == "pulse"
    idx = np.flatnonzero(pulse)
    truth = None
    if truth_path:
        from spintrack.models.errors import read_json

        truth = read_json(truth_path)
    inputs = ReportInputs(
        solution=doc, tape_name=tape_name, epoch=doc["epoch"], method=str(doc["method"]),
        t_s=obs.t, residual_us=r_us, source=list(obs.source), slit=obs.slit, set_id=obs.set_id, rejected=rejected,
        sigma_us=sigma_us, pulse_t_s=np.asarray(tape.t)[idx], pulse_source=[sources[i] for i in idx],
        pulse_slit=np.asarray(slits)[idx], pulse_set=np.asarray(tape.set_id)[idx], labels_from=where, truth=truth,
        metadata=dict(getattr(tape, "metadata", None) or {}))
    if not is_filter(doc) and not doc.get("sets") and doc.get("model", "fixed-axis") == "fixed-axis":
        inputs.per_set = per_set_solutions(doc, obs, config)
    if is_filter(doc) and filter_series:
        inputs.filter_series = rerun_filter(doc, tape, config, truth)
        mean_file = (doc.get("consistency") or {}).get("nis_mean")
        mean_new = float(np.mean(inputs.filter_series["nis"])) if inputs.filter_series["nis"].size else float("nan")
        if mean_file is not None and abs(mean_new - mean_file) > 1e-6 * max(1.0, abs(mean_file)):
            inputs.notes.append(f"the recomputed NIS series (mean {mean_new:.4f}) differs from the file's "
                                f"(mean {mean_file:.4f}): the filter was run with other settings")
    return inputs
