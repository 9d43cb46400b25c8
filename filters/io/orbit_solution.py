"""Orbit solutions: ``spintrack-orbit/1`` (JSON; ``spintrack navigate``), docs/formats.md "Orbit solution".

:class:`OrbitSolution` is the document validated (issue 16 item 5, issue 17): the state, the
parameter names, values and covariance typed, every other key kept as read. It is the file, not the
estimator's result (:class:`spintrack.filters.navigation.differential_correction.OrbitSolution`,
which :func:`orbit_document` turns into this document).

>>> doc = {"format": "spintrack-orbit/1", "epoch": "1968-09-25T00:00:00Z",
...        "parameters": ["x_km", "y_km", "z_km", "vx_km_s", "vy_km_s", "vz_km_s"],
...        "values": [30964.4, -28608.0, 152.1, 2.0872, 2.2585, 0.0029],
...        "covariance": [[1.0 if i == j else 0.0 for j in range(6)] for i in range(6)]}
>>> orbit = OrbitSolution.from_json(doc, path="orbit.json")
>>> orbit.state_vector()[:3].tolist()
[30964.4, -28608.0, 152.1]
>>> orbit.to_json() == {**doc, "time_scale": "TDB", "frame": "GCRS"}     # the defaults, written out
True
"""
from __future__ import annotations

import json
import math
import re
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from spintrack.filters.io import solution_checks as check
from spintrack.models.errors import InputError

ORBIT_FORMAT = "spintrack-orbit/1"
STATE_NAMES = ("x_km", "y_km", "z_km", "vx_km_s", "vy_km_s", "vz_km_s")
REQUIRED_KEYS = ("format", "epoch", "parameters", "values", "covariance")
MAX_RADIUS_KM = 1.0e7          # 26 lunar distances
MAX_SPEED_KM_S = 100.0         # nine times the escape speed at the Earth's surface
MAX_TIME_TERM_US = 1.0e6       # a Moon time correction or phase bias of one second
_TIME_TERM = re.compile(r"^(c_.*_us|phase_.*_us)$")


def _check_values(path, names, values) -> None:
    for k, v in zip(names, values):
        if _TIME_TERM.match(k):
            check.number(path, f"values[{k}]", v, -MAX_TIME_TERM_US, MAX_TIME_TERM_US, unit=" us")
        elif k.endswith("_deg"):
            check.number(path, f"values[{k}]", v, -720.0, 720.0, unit=" deg")
    r = math.hypot(*(values[names.index(k)] for k in STATE_NAMES[:3]))
    v = math.hypot(*(values[names.index(k)] for k in STATE_NAMES[3:]))
    if not 0.0 < r <= MAX_RADIUS_KM:
        raise InputError(path, None, f"values: the position x_km, y_km, z_km is {r:g} km from the geocentre "
                                     f"(must be in (0, {MAX_RADIUS_KM:g}] km)")
    if not v <= MAX_SPEED_KM_S:
        raise InputError(path, None, f"values: the velocity vx_km_s, vy_km_s, vz_km_s is {v:g} km/s "
                                     f"(at most {MAX_SPEED_KM_S:g} km/s)")


def _check_extensions(path, doc) -> None:
    """The optional keys of formats.md's example, when present."""
    for block in ("state", "sigma"):
        if block in doc:
            b = check.mapping(path, block, doc[block])
            for k in ("r_km", "v_km_s"):
                if k in b:
                    vals = check.numbers(path, f"{block}.{k}", b[k], 3)
                    if block == "sigma" and min(vals) < 0:
                        raise InputError(path, None, f"sigma.{k} must be non-negative, got {b[k]}")
    if "variance_factor" in doc:
        check.number(path, "variance_factor", doc["variance_factor"], 0.0, allow_none=True)
    if "rms_residual_us" in doc:
        check.number(path, "rms_residual_us", doc["rms_residual_us"], 0.0, unit=" us")
    for k in ("n_used", "iterations"):
        if k in doc:
            check.integer(path, k, doc[k])
    if "converged" in doc:
        check.boolean(path, "converged", doc["converged"])
    for k in ("method", "reason", "force_model"):
        if k in doc:
            check.string(path, k, doc[k])
    if "egress_residuals" in doc:
        _check_egress_residuals(path, doc["egress_residuals"])
    if "corrections_us" in doc:
        for i, e in enumerate(check.sequence(path, "corrections_us", doc["corrections_us"])):
            check.mapping(path, f"corrections_us[{i}]", e)
            for k in ("value", "sigma"):
                if k in e:
                    check.number(path, f"corrections_us[{i}].{k}", e[k], allow_none=True)


EGRESS_REQUIRED = ("tau_tdb_s", "slit", "residual_us")
EGRESS_COLUMNS = EGRESS_REQUIRED + ("day", "set", "tape", "row")


def _check_egress_residuals(path, block) -> None:
    """``egress_residuals`` (optional; navigate writes it since issue 18): columns of equal length,
    ``tau_tdb_s`` and ``residual_us`` finite numbers, ``slit`` 1-3, ``day`` strings, ``set``, ``tape``
    and ``row`` integers >= 0, ``sigma_us`` a number > 0."""
    key = "egress_residuals"
    b = check.mapping(path, key, block)
    missing = [k for k in EGRESS_REQUIRED if k not in b]
    if missing:
        raise InputError(path, None, f"{key} lacks {', '.join(missing)}")
    if "sigma_us" in b:
        check.number(path, f"{key}.sigma_us", b["sigma_us"], 0.0, unit=" us")
        if b["sigma_us"] == 0:
            raise InputError(path, None, f"{key}.sigma_us must be > 0, got 0")
    n = len(check.sequence(path, f"{key}.tau_tdb_s", b["tau_tdb_s"]))
    for k in EGRESS_COLUMNS:
        if k not in b:
            continue
        col = check.sequence(path, f"{key}.{k}", b[k])
        if len(col) != n:
            raise InputError(path, None, f"{key}.{k} has {len(col)} entries, {key}.tau_tdb_s {n}")
        for i, v in enumerate(col):
            name = f"{key}.{k}[{i}]"
            if k in ("tau_tdb_s", "residual_us"):
                check.number(path, name, v)
            elif k == "slit":
                check.integer(path, name, v, 1)
                if v > 3:
                    raise InputError(path, None, f"{name} must be 1, 2 or 3, got {v}")
            elif k == "day":
                check.string(path, name, v)
            else:
                check.integer(path, name, v)


@dataclass(frozen=True)
class OrbitSolution:
    """A ``spintrack-orbit/1`` document, validated: ``parameters`` (names), ``values`` and
    ``covariance`` (square, symmetric, positive semi-definite, unscaled) in the same order, the
    epoch (UTC, ISO 8601), time scale (TDB) and frame (GCRS); every other key as read in
    ``extensions``. :meth:`to_json` gives the document back key for key."""

    epoch: str
    parameters: tuple
    values: tuple
    covariance: tuple
    time_scale: str = "TDB"
    frame: str = "GCRS"
    extensions: Mapping[str, Any] = field(default_factory=dict)
    key_order: tuple = field(default=(), compare=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "parameters", tuple(self.parameters))
        object.__setattr__(self, "values", tuple(self.values))
        object.__setattr__(self, "covariance", tuple(tuple(r) for r in self.covariance))
        object.__setattr__(self, "extensions", types.MappingProxyType(dict(self.extensions)))

    def state_vector(self) -> np.ndarray:
        """``(6,)`` position (km) and velocity (km/s) at the epoch."""
        return np.array([self.values[self.parameters.index(k)] for k in STATE_NAMES], dtype=float)

    def state_covariance(self) -> np.ndarray:
        """``(6, 6)`` block of the covariance for the state (km, km/s; unscaled)."""
        idx = [self.parameters.index(k) for k in STATE_NAMES]
        return np.asarray(self.covariance, dtype=float)[np.ix_(idx, idx)]

    def to_json(self) -> dict:
        body = {"format": ORBIT_FORMAT, "epoch": self.epoch, "time_scale": self.time_scale, "frame": self.frame,
                "parameters": list(self.parameters), "values": list(self.values),
                "covariance": [list(r) for r in self.covariance]}
        return check.ordered(body, self.extensions, self.key_order)

    def to_text(self) -> str:
        return json.dumps(self.to_json(), indent=1, allow_nan=False) + "\n"

    @classmethod
    def from_json(cls, source, path="<orbit>") -> "OrbitSolution":
        """Validate a document (its JSON text, bytes, or the parsed dict); an InputError names the file,
        the key and the reason."""
        doc = check.document(source, path, "an orbit solution")
        check.required(doc, REQUIRED_KEYS, ORBIT_FORMAT, path)
        check.epoch(path, "epoch", doc["epoch"])
        time_scale = check.string(path, "time_scale", doc.get("time_scale", "TDB"), ("TDB",))
        frame = check.string(path, "frame", doc.get("frame", "GCRS"), ("GCRS",))
        names = list(check.names(path, "parameters", doc["parameters"]))
        absent = [k for k in STATE_NAMES if k not in names]
        if absent:
            raise InputError(path, None, f"parameters lack {', '.join(absent)}")
        values = check.numbers(path, "values", doc["values"], len(names))
        _check_values(path, names, values)
        check.square_matrix(path, "covariance", doc["covariance"], len(names))
        _check_extensions(path, doc)
        typed = set(REQUIRED_KEYS) | {"time_scale", "frame"}
        return cls(epoch=doc["epoch"], parameters=names, values=doc["values"], covariance=doc["covariance"],
                   time_scale=time_scale, frame=frame, extensions={k: v for k, v in doc.items() if k not in typed},
                   key_order=tuple(doc))

    @classmethod
    def read(cls, path) -> "OrbitSolution":
        """Read and validate an orbit file."""
        from spintrack.models.errors import read_json

        return cls.from_json(read_json(Path(path)), path=path)


def read_orbit(path) -> dict:
    """Read and validate a ``spintrack-orbit/1`` file: the document as a dict."""
    return OrbitSolution.read(path).to_json()


def egress_residuals(sol, obs, tape_index, row_index) -> dict:
    """The optional ``egress_residuals`` block of ``spintrack-orbit/1`` (docs/formats.md): per Moon egress
    the fit used (the rejected ones are in ``report.moon_outliers``) the tape (index into ``tapes``) and
    its 0-based data row, the day, the slit, the data set on its tape, the TDB seconds after the epoch and
    the post-fit residual (measured + correction - computed, us) at the solution, with the a-priori timing
    sigma: what ``spintrack report`` draws."""
    import numpy as np

    res = np.asarray(sol.residuals_us, dtype=float)
    used = np.ones(len(res), dtype=bool) if sol.used is None else np.asarray(sol.used, dtype=bool)
    keep = np.flatnonzero(used)
    return {"sigma_us": float(obs.sigma_us), "tape": [int(tape_index[j]) for j in keep],
            "row": [int(row_index[j]) for j in keep], "day": [str(obs.day[j]) for j in keep],
            "slit": [int(obs.slit[j]) for j in keep], "set": [int(obs.set_key[j]) % 100000 for j in keep],
            "tau_tdb_s": [float(obs.tau_s[j]) for j in keep], "residual_us": [float(res[j]) for j in keep]}


def orbit_document(sol, epoch_iso, extra=None) -> dict:
    """The ``spintrack-orbit/1`` JSON body of an :class:`spintrack.filters.navigation.differential_correction.OrbitSolution`."""
    import numpy as np

    sig = sol.sigma
    doc = {
        "format": ORBIT_FORMAT,
        "epoch": epoch_iso,
        "time_scale": "TDB",
        "frame": "GCRS",
        "method": "batch-differential-correction",
        "state": {"r_km": sol.state[:3].tolist(), "v_km_s": sol.state[3:6].tolist()},
        "sigma": {"r_km": sig[:3].tolist(), "v_km_s": sig[3:6].tolist()},
        "parameters": list(sol.names),
        "values": sol.values.tolist(),
        "covariance": np.asarray(sol.covariance).tolist(),
        "variance_factor": sol.variance_factor,
        "corrections_us": [{"day": str(d), "slit": int(s), "value": v, "sigma": e}
                           for (d, s), (v, e) in sol.corrections_us.items()],
        "rms_residual_us": sol.rms_residual_us,
        "n_used": sol.n_used,
        "iterations": sol.iterations,
        "converged": bool(sol.converged),
        "reason": sol.reason,
        "force_model": "EGM96 4x4, DE421 Sun and Moon, cannonball SRP A/m 0.01 m^2/kg with conical shadow",
        # the same model as settings (solve_orbit's defaults): spintrack export rebuilds it to sample the OEM
        "force": {"degree": 4, "order": 4, "sun": True, "moon": True, "area_to_mass_m2_kg": 0.01, "reflectivity": 1.3},
    }
    if sol.probe_direction_deg is not None:
        doc["probe_ejection_deg"] = {"ra": sol.probe_direction_deg[0], "dec": sol.probe_direction_deg[1]}
    doc.update(extra or {})
    return doc
