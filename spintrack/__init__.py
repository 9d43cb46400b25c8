"""spintrack: attitude and orbit of a spinning spacecraft from the times its sensors see things.

The physics lives in :mod:`spintrack.models` (frames, attitude, sensors, orbit, ephemerides,
catalogue, simulators; pure and jax-traceable), the estimators and the pipeline in
:mod:`spintrack.filters` (a folder per stage: ``io``, ``identify``, ``estimation``, ``scanner``,
``explorer``, ``navigation``, ``report``, ``cli``); docs/architecture.md draws the data flow.
This package is the facade: the names below are loaded when first used, so ``import spintrack``
stays cheap (no jax, no skyfield).

>>> import spintrack
>>> spintrack.read_tape.__module__
'spintrack.filters.io.tape_reader'
"""
from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("spintrack")
except PackageNotFoundError:      # running from a checkout that was not installed
    __version__ = "0+unknown"

_PUBLIC = {
    "read_tape": "spintrack.filters.io.tape_reader",
    "write_tape": "spintrack.filters.io.tape",
    "load_config": "spintrack.filters.io.config",
    "load_scenario": "spintrack.filters.io.scenarios",
    "list_scenarios": "spintrack.filters.io.scenarios",
    "read_solution": "spintrack.filters.io.solution",
    "AttitudeSolution": "spintrack.filters.io.solution",
    "OrbitSolution": "spintrack.filters.io.orbit_solution",
    "read_orbit": "spintrack.filters.io.orbit_solution",
    "simulate": "spintrack.models.simulator",
    "identify_tape": "spintrack.filters.identify.pipeline",
    "InputError": "spintrack.models.errors",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'spintrack' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_PUBLIC))
