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

Reading (issue 16 item 5, issue 17): :class:`AttitudeSolution` is the document typed and frozen;
:meth:`AttitudeSolution.from_json` validates the schema and the values (docs/formats.md, "Reading a
solution or an orbit") and :meth:`AttitudeSolution.to_json` gives the document back key for key.
:func:`read_solution`, :func:`validate` and :func:`write_solution` go through it, so a file this module
writes is one it reads.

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
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from spintrack.filters.io import solution_checks as check
from spintrack.models.errors import InputError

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
    """Check a document against section 4 and the reading rules (:meth:`AttitudeSolution.from_json`);
    raise InputError naming the file, the key and the problem. Returns ``doc``."""
    AttitudeSolution.from_json(doc, path=path)
    return doc


def write_solution(path, doc) -> None:
    """Validate and write atomically (nothing is left behind on failure); ``doc`` is a document or an
    :class:`AttitudeSolution`."""
    from spintrack.models.atomic import atomic_write

    sol = doc if isinstance(doc, AttitudeSolution) else AttitudeSolution.from_json(doc, path=path)
    text = json.dumps(sol.to_json(), indent=1, allow_nan=False)
    with atomic_write(path) as handle:
        handle.write(text + "\n")


def read_solution(path) -> dict:
    """Read and validate a solution file (:meth:`AttitudeSolution.read`): the document as a dict."""
    return AttitudeSolution.read(path).to_json()


# ------------------------------------------------------------------ the typed solution (issue 17)
ANGLE_RANGE = (-720.0, 720.0)
PARAMETER_RANGES = {          # (lo, hi, unit); s0_deg is [0, 360), checked apart. docs/formats.md, "Reading a solution"
    "xi1_deg": (*ANGLE_RANGE, " deg"), "xi2_deg": (*ANGLE_RANGE, " deg"), "ra_deg": (0.0, 360.0, " deg"),
    "dec_deg": (-90.0, 90.0, " deg"), "sdot_deg_s": (-1e5, 1e5, " deg/s"), "sddot_deg_s2": (-100.0, 100.0, " deg/s^2"),
    "sdddot_deg_s3": (-100.0, 100.0, " deg/s^3"), "gamma_deg": (*ANGLE_RANGE, " deg"),
    "sigma_deg": (*ANGLE_RANGE, " deg"), "epsilon_deg": (*ANGLE_RANGE, " deg"),
}
FRAMES = ("ICRF", "mean-of-date")
MATRIX_KEYS = ("covariance", "covariance_apriori", "correlation")


def _frozen(d: Mapping) -> Mapping:
    return types.MappingProxyType(dict(d))


@dataclass(frozen=True)
class LabelledMatrix:
    """A ``{"labels": [...], "matrix": [[...]]}`` block (``covariance``, ``covariance_apriori``,
    ``correlation``): square, one row per label, symmetric and positive semi-definite; ``None``
    (JSON null) marks an entry that could not be computed."""

    labels: tuple
    matrix: tuple

    def array(self) -> np.ndarray:
        """The matrix as floats (NaN for null)."""
        n = len(self.labels)
        return np.array([[np.nan if x is None else x for x in row] for row in self.matrix], dtype=float).reshape(n, n)

    def to_json(self) -> dict:
        return {"labels": list(self.labels), "matrix": [list(row) for row in self.matrix]}

    @classmethod
    def from_json(cls, value, path="<solution>", key="covariance", correlation=False) -> "LabelledMatrix":
        block = check.mapping(path, key, value)
        if "labels" not in block or "matrix" not in block:
            raise InputError(path, None, f"{key} must have labels and matrix")
        labels = check.names(path, f"{key}.labels", block["labels"])
        check.square_matrix(path, f"{key}.matrix", block["matrix"], len(labels), allow_none=True,
                            correlation=correlation)
        return cls(labels, tuple(tuple(row) for row in block["matrix"]))


def _check_parameters(path, params, key="parameters", required=PARAMETER_KEYS) -> None:
    check.mapping(path, key, params)
    absent = [k for k in required if k not in params]
    if absent:
        raise InputError(path, None, f"{key} lack {', '.join(absent)}")
    for k, v in params.items():
        if k == "s0_deg" and required:
            check.number(path, f"{key}.s0_deg", v, 0.0, below=360.0, unit=" deg")
        elif k in PARAMETER_RANGES and required:
            lo, hi, unit = PARAMETER_RANGES[k]
            check.number(path, f"{key}.{k}", v, lo, hi, unit=unit)
        else:
            check.number(path, f"{key}.{k}", v)


def _check_sigma(path, key, sigma, free) -> None:
    check.mapping(path, key, sigma)
    for k, v in sigma.items():
        if k not in free:
            raise InputError(path, None, f"{key}.{k}: not a free parameter (free: {', '.join(free) or 'none'})")
        check.number(path, f"{key}.{k}", v, 0.0, allow_none=True)


def _check_extensions(path, doc) -> None:
    """The optional keys that the report and the exporter read (formats.md, "Solution extensions")."""
    if "sigma_apriori" in doc:
        _check_sigma(path, "sigma_apriori", doc["sigma_apriori"], doc["free"])
    if "transit_sigma_us" in doc:
        check.number(path, "transit_sigma_us", doc["transit_sigma_us"], 0.0, allow_none=True, unit=" us")
    if "variance_factor" in doc:
        check.number(path, "variance_factor", doc["variance_factor"], 0.0, allow_none=True)
    for key in ("model_parameters", "filter_parameters"):
        if key in doc:
            _check_parameters(path, doc[key], key, required=())
    if "process_noise" in doc:
        for k, v in check.mapping(path, "process_noise", doc["process_noise"]).items():
            check.number(path, f"process_noise.{k}", v, 0.0)
    if "rejected" in doc:
        for i, e in enumerate(check.sequence(path, "rejected", doc["rejected"])):
            check.mapping(path, f"rejected[{i}]", e)
            if "row" in e:
                check.integer(path, f"rejected[{i}].row", e["row"])
    if "warnings" in doc:
        for i, w in enumerate(check.sequence(path, "warnings", doc["warnings"])):
            check.string(path, f"warnings[{i}]", w)
    if "skipped" in doc:
        for k, v in check.mapping(path, "skipped", doc["skipped"]).items():
            check.integer(path, f"skipped.{k}", v)
    if "iterations" in doc:
        check.integer(path, "iterations", doc["iterations"])
    if "converged" in doc:
        check.boolean(path, "converged", doc["converged"])
    for key in ("sets", "set_terms"):
        if key in doc:
            for i, e in enumerate(check.sequence(path, key, doc[key])):
                check.mapping(path, f"{key}[{i}]", e)
                if key == "sets" and "parameters" in e:
                    _check_parameters(path, e["parameters"], f"sets[{i}].parameters", required=())
                if key == "sets" and "sigma" in e:
                    for k, v in check.mapping(path, f"sets[{i}].sigma", e["sigma"]).items():
                        check.number(path, f"sets[{i}].sigma.{k}", v, 0.0, allow_none=True)


@dataclass(frozen=True)
class AttitudeSolution:
    """A ``spintrack-solution/1`` document (formats.md section 4), validated.

    The required keys are fields; ``covariance``, ``covariance_apriori`` and ``correlation`` are
    :class:`LabelledMatrix` blocks (or None); every other key (``rank``, ``rejected``, ``sets``, a
    filter's ``events``, ...) is kept as read in ``extensions``, so :meth:`to_json` gives back the
    document it was read from, key for key and in the same order. :meth:`from_json` raises
    :class:`spintrack.models.errors.InputError` naming the file, the key and the reason.
    """

    epoch: str
    parameters: Mapping[str, float]
    sigma: Mapping[str, Any] = field(default_factory=dict)
    free: tuple = ()
    frame: str = "ICRF"
    method: str = "batch"
    model: str = "fixed-axis"
    rms_residual_us: Any = 0.0
    n_used: int = 0
    n_pulses: int = 0
    identified: tuple = ()
    consistency: Mapping[str, Any] = field(default_factory=dict)
    covariance: LabelledMatrix | None = None
    covariance_apriori: LabelledMatrix | None = None
    correlation: LabelledMatrix | None = None
    extensions: Mapping[str, Any] = field(default_factory=dict)
    key_order: tuple = field(default=(), compare=False, repr=False)

    def __post_init__(self):
        for name in ("parameters", "sigma", "consistency", "extensions"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        object.__setattr__(self, "free", tuple(self.free))
        object.__setattr__(self, "identified", tuple(self.identified))

    def to_json(self) -> dict:
        """The document (a new dict; ``json.dumps(indent=1)`` of it is what :func:`write_solution` writes)."""
        import copy

        body = {"format": SOLUTION_FORMAT, "epoch": self.epoch, "frame": self.frame, "method": self.method,
                "model": self.model, "parameters": dict(self.parameters), "sigma": dict(self.sigma),
                "free": list(self.free), "rms_residual_us": self.rms_residual_us, "n_used": self.n_used,
                "n_pulses": self.n_pulses, "identified": copy.deepcopy(list(self.identified)),
                "consistency": copy.deepcopy(dict(self.consistency))}
        for key in MATRIX_KEYS:
            if getattr(self, key) is not None:
                body[key] = getattr(self, key).to_json()
        return check.ordered(body, self.extensions, self.key_order)

    def to_text(self) -> str:
        return json.dumps(self.to_json(), indent=1, allow_nan=False) + "\n"

    @classmethod
    def from_json(cls, source, path="<solution>") -> "AttitudeSolution":
        """Validate a document (its JSON text, bytes, or the parsed dict) and build the solution.

        Long because: one check per documented key, in the order of formats.md section 4."""
        doc = check.document(source, path, "a solution")
        check.required(doc, REQUIRED_KEYS, SOLUTION_FORMAT, path)
        check.epoch(path, "epoch", doc["epoch"])
        check.string(path, "frame", doc["frame"], FRAMES)
        check.string(path, "method", doc["method"])
        check.string(path, "model", doc["model"])
        _check_parameters(path, doc["parameters"])
        free = check.names(path, "free", doc["free"])
        known = set(doc["parameters"]) | set(doc.get("model_parameters") or {})
        unknown = [k for k in free if k not in known]
        if unknown:
            raise InputError(path, None, f"free: {', '.join(unknown)} not in parameters (nor model_parameters)")
        _check_sigma(path, "sigma", doc["sigma"], free)
        check.number(path, "rms_residual_us", doc["rms_residual_us"], 0.0, allow_none=True, unit=" us")
        check.integer(path, "n_used", doc["n_used"])
        check.integer(path, "n_pulses", doc["n_pulses"])
        for i, e in enumerate(check.sequence(path, "identified", doc["identified"])):
            check.mapping(path, f"identified[{i}]", e)
            if "n" in e:
                check.integer(path, f"identified[{i}].n", e["n"])
        consistency = check.mapping(path, "consistency", doc["consistency"])
        for k in ("nis_mean", "nees_mean"):
            if k in consistency:
                check.number(path, f"consistency.{k}", consistency[k], allow_none=True)
        matrices = {k: LabelledMatrix.from_json(doc[k], path, k, correlation=k == "correlation")
                    for k in MATRIX_KEYS if k in doc}
        _check_extensions(path, doc)
        typed = set(REQUIRED_KEYS) | set(MATRIX_KEYS)
        return cls(epoch=doc["epoch"], parameters=doc["parameters"], sigma=doc["sigma"], free=free,
                   frame=doc["frame"], method=doc["method"], model=doc["model"],
                   rms_residual_us=doc["rms_residual_us"], n_used=doc["n_used"], n_pulses=doc["n_pulses"],
                   identified=doc["identified"], consistency=consistency, **matrices,
                   extensions={k: v for k, v in doc.items() if k not in typed}, key_order=tuple(doc))

    @classmethod
    def read(cls, path) -> "AttitudeSolution":
        """Read and validate a solution file."""
        from spintrack.models.errors import read_json

        return cls.from_json(read_json(Path(path)), path=path)
