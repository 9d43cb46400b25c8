"""Solutions: ``spintrack-solution/1`` (JSON), formats.md section 4.

Every estimator writes one. Required keys (all present, fixed parameters
with their fixed value): ``format``, ``epoch``, ``frame``, ``method``,
``model``, ``parameters`` (the eleven keys of section 4: ``xi1_deg``,
``xi2_deg``, ``ra_deg``, ``dec_deg``, ``s0_deg`` in [0, 360) referred to the
tape epoch, ``sdot_deg_s``, ``sddot_deg_s2``, ``sdddot_deg_s3``,
``gamma_deg``, ``sigma_deg``, ``epsilon_deg``), ``sigma`` (1-sigma of each
free parameter), ``free``, ``rms_residual_us``, ``n_used``, ``n_pulses``,
``identified`` and ``consistency``.

Optional keys written by the batch solver (docs/formats.md, "Solution
extensions"): ``sigma_apriori``, ``covariance``, ``covariance_apriori``,
``correlation`` (each ``{"labels": [...], "matrix": [[...]]}``),
``rejected``, ``rank``, ``warnings``, ``iterations``, ``converged``,
``termination``, ``variance_factor``, ``transit_sigma_us``,
``set_terms`` (joint solutions), ``sets`` (per-set solutions),
``model_parameters`` (precessional model).

>>> import tempfile, pathlib
>>> doc = minimal_document("1968-09-25T02:55:26.000000Z", dict(xi1_deg=179.34, xi2_deg=-0.63,
...       s0_deg=-96.6, sdot_deg_s=636.9, gamma_deg=-11.102, sigma_deg=84.2, epsilon_deg=0.38))
>>> p = pathlib.Path(tempfile.mkdtemp()) / "s.json"
>>> write_solution(p, doc)
>>> back = read_solution(p)
>>> round(back["parameters"]["s0_deg"], 1), round(back["parameters"]["dec_deg"], 3)
(263.4, -89.088)
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping

import numpy as np

from spintrack.models.errors import InputError, read_json

SOLUTION_FORMAT = "spintrack-solution/1"
PARAMETER_KEYS = ("xi1_deg", "xi2_deg", "ra_deg", "dec_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2",
                  "sdddot_deg_s3", "gamma_deg", "sigma_deg", "epsilon_deg")
REQUIRED_KEYS = ("format", "epoch", "frame", "method", "model", "parameters", "sigma", "free", "rms_residual_us",
                 "n_used", "n_pulses", "identified", "consistency")


def _finite_or_none(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _matrix(labels, m):
    return {"labels": list(labels), "matrix": [[_finite_or_none(x) for x in row] for row in np.asarray(m)]}


def fixed_axis_parameters(params: Mapping, model: str = "fixed-axis") -> dict:
    """The eleven section-4 keys from a parameter mapping (ra/dec from xi,
    s0 reduced to [0, 360)). A precessional solution maps to the fixed axis
    it reduces to at zero cone angle: s = psi + phi, sdot = psidot + phidot."""
    from spintrack.models.frames import axis_to_ra_dec, spin_axis

    p = {k: float(v) for k, v in params.items()}
    if model == "precessional":
        p.setdefault("s0_deg", p["psi0_deg"] + p["phi0_deg"])
        p.setdefault("sdot_deg_s", p["psidot_deg_s"] + p["phidot_deg_s"])
    p.setdefault("sddot_deg_s2", 0.0)
    p.setdefault("sdddot_deg_s3", 0.0)
    ra, dec = axis_to_ra_dec(spin_axis(p["xi1_deg"], p["xi2_deg"]))
    p["ra_deg"], p["dec_deg"] = float(ra), float(dec)
    p["s0_deg"] = p["s0_deg"] % 360.0
    return {k: p[k] for k in PARAMETER_KEYS}


def minimal_document(epoch: str, params: Mapping, *, frame="ICRF", method="batch", model="fixed-axis",
                     sigma=None, free=(), rms_residual_us=0.0, n_used=0, n_pulses=0, identified=(),
                     consistency=None) -> dict:
    """A section-4 document with only the required keys."""
    return {
        "format": SOLUTION_FORMAT, "epoch": epoch, "frame": frame, "method": method, "model": model,
        "parameters": fixed_axis_parameters(params, model), "sigma": dict(sigma or {}), "free": list(free),
        "rms_residual_us": float(rms_residual_us), "n_used": int(n_used), "n_pulses": int(n_pulses),
        "identified": list(identified), "consistency": dict(consistency or {}),
    }


def solution_document(sol, epoch: str, method: str = "batch", extra: Mapping | None = None) -> dict:
    """The JSON document of a :class:`spintrack.filters.estimation.batch.BatchSolution` (required
    keys plus the batch extensions); ``extra`` keys are added as given."""
    doc = minimal_document(epoch, sol.parameters, frame=sol.frame, method=method, model=sol.model,
                           sigma={k: v for k, v in sol.sigma.items() if k in sol.free},
                           free=sol.free, rms_residual_us=sol.rms_residual_us, n_used=sol.n_used,
                           n_pulses=sol.n_pulses, identified=sol.identified)
    # the sigma of s0 etc. under a precessional model: carried in model_parameters
    if sol.model != "fixed-axis":
        doc["model_parameters"] = {k: float(v) for k, v in sol.parameters.items()}
    doc["sigma_apriori"] = {k: v for k, v in sol.sigma_apriori.items() if k in sol.free}
    doc["transit_sigma_us"] = sol.sigma_us
    doc["variance_factor"] = _finite_or_none(sol.variance_factor)
    doc["iterations"] = sol.iterations
    doc["converged"] = sol.converged
    doc["termination"] = sol.termination
    doc["covariance"] = _matrix(sol.labels, sol.covariance)
    doc["covariance_apriori"] = _matrix(sol.labels, sol.covariance_apriori)
    doc["correlation"] = _matrix(sol.labels, sol.correlation)
    rank = dict(sol.rank)
    rank["condition_number"] = _finite_or_none(rank["condition_number"])
    doc["rank"] = rank
    doc["warnings"] = list(sol.warnings)
    doc["rejected"] = [dict(e) for e in sol.rejected]
    if sol.set_terms:
        doc["set_terms"] = [{k: _finite_or_none(v) if isinstance(v, float) else v for k, v in e.items()}
                            for e in sol.set_terms]
    if extra:
        doc.update(extra)
    return doc


def validate(doc, path="<solution>") -> dict:
    """Check a document against section 4; raise InputError naming the problem."""
    if not isinstance(doc, dict):
        raise InputError(path, None, "a solution is a JSON object")
    missing = [k for k in REQUIRED_KEYS if k not in doc]
    if missing:
        raise InputError(path, None, f"missing key(s): {', '.join(missing)}")
    if doc["format"] != SOLUTION_FORMAT:
        raise InputError(path, None, f"format is {doc['format']!r}, expected {SOLUTION_FORMAT!r}")
    params = doc["parameters"]
    if not isinstance(params, dict):
        raise InputError(path, None, "parameters must be an object")
    absent = [k for k in PARAMETER_KEYS if k not in params]
    if absent:
        raise InputError(path, None, f"parameters lack {', '.join(absent)}")
    for k in PARAMETER_KEYS:
        v = params[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(path, None, f"parameters.{k} must be a finite number, got {v!r}")
    if not 0.0 <= params["s0_deg"] < 360.0:
        raise InputError(path, None, f"parameters.s0_deg must be in [0, 360), got {params['s0_deg']}")
    for k, v in doc["sigma"].items():
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0):
            raise InputError(path, None, f"sigma.{k} must be a non-negative number or null, got {v!r}")
    if doc["frame"] not in ("ICRF", "mean-of-date"):
        raise InputError(path, None, f"frame must be ICRF or mean-of-date, got {doc['frame']!r}")
    return doc


def write_solution(path, doc) -> None:
    """Validate and write atomically (nothing is left behind on failure)."""
    from spintrack.models.atomic import atomic_write

    validate(doc, path)
    text = json.dumps(doc, indent=1, allow_nan=False)
    with atomic_write(path) as handle:
        handle.write(text + "\n")


def read_solution(path) -> dict:
    """Read and validate a solution file."""
    path = Path(path)
    return validate(read_json(path), path)
