"""The campaign file (``CAMPAIGN.toml``, docs/campaigns.md): read, check, and turned into tasks.

One ``[campaign]`` table. Every bad key or value is an :class:`~spintrack.models.errors.InputError`
naming the file, the line and the key (``campaign.toml:4: [campaign] seeds: ...``), the same style
as the configuration reader (:mod:`spintrack.filters.io.config`), so the command exits 2 before any
worker starts. Paths and globs are relative to the campaign file's folder.

Each tape is one :class:`Task`, keyed by a hash of what determines its result: the tape's bytes (or
the scenario's bytes, seed and data-set count), the configuration's bytes, the stages and options,
and the spintrack version (:func:`task_key`). A re-run finds a finished task by its key.

>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> _ = (d / "c.toml").write_text('[campaign]\\nconfig = "ats3-scns"\\nscenarios = ["ats3-day269"]\\n'
...                               'seeds = {start = 5, count = 3}\\nsets = 1\\n')
>>> spec = read_campaign(d / "c.toml")
>>> [t.name for t in spec.tasks], spec.stages
(['ats3-day269 seed 5', 'ats3-day269 seed 6', 'ats3-day269 seed 7'], ('identify', 'solve', 'track'))
>>> _ = (d / "c.toml").write_text('[campaign]\\nconfig = "ats3-scns"\\nscenarios = ["ats3-day269"]\\nseed = 1\\n')
>>> try:
...     read_campaign(d / "c.toml")
... except InputError as exc:
...     print(exc.line, exc.reason.split(" (known")[0])
4 [campaign] unknown key 'seed'
"""
from __future__ import annotations

import glob
import hashlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from spintrack.filters.io.config import ESTIMABLE, _line_of
from spintrack.models.errors import InputError, read_input_bytes, read_input_text

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

STAGES = ("identify", "solve", "track")
FILTERS = ("ekf", "ukf")
KEYS = ("config", "tapes", "scenarios", "seeds", "sets", "stages", "free", "filter", "smooth", "scheduler",
        "workers")
MAX_TASKS = 100_000
MAX_WORKERS = 1024
MAX_SEED = 2 ** 63 - 1


@dataclass(frozen=True)
class Task:
    """One tape of the campaign: a file (``tape``) or a simulation (``scenario``, ``seed``, ``sets``)."""

    key: str
    name: str
    config_path: str
    stages: tuple
    free: tuple | None = None
    filter: str = "ekf"
    smooth: bool = False
    tape: str | None = None
    scenario: str | None = None
    seed: int | None = None
    sets: int | None = None

    @property
    def simulated(self) -> bool:
        return self.scenario is not None


@dataclass(frozen=True)
class Campaign:
    path: str
    config_path: str
    stages: tuple
    tasks: list = field(default_factory=list)
    scheduler: str | None = None
    workers: int | None = None


class _Reader:
    """Error messages for one campaign file: ``path:line: [campaign] key: reason``."""

    def __init__(self, path, text):
        self.path, self.text = path, text

    def fail(self, key, reason):
        raise InputError(self.path, _line_of(self.text, "campaign", key) if key else None,
                         f"[campaign] {key}: {reason}" if key else f"[campaign] {reason}")

    def strings(self, raw, key):
        value = raw[key]
        if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
            self.fail(key, f"must be a non-empty list of strings, got {value!r}")
        return list(value)

    def integer(self, value, key, lo, hi, what):
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"{what} must be an integer, got {value!r}")
        if not lo <= value <= hi:
            self.fail(key, f"{what} {value} is outside its valid range [{lo}, {hi}]")
        return value


def _seeds(r: _Reader, value) -> list:
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"start", "count"})
        if unknown or set(value) != {"start", "count"}:
            r.fail("seeds", f"a table needs exactly the keys start and count, got {', '.join(sorted(value)) or 'none'}")
        start = r.integer(value["start"], "seeds", 0, MAX_SEED, "start")
        count = r.integer(value["count"], "seeds", 1, MAX_TASKS, "count")
        if start + count - 1 > MAX_SEED:
            r.fail("seeds", f"start + count - 1 exceeds the largest seed {MAX_SEED}")
        return list(range(start, start + count))
    if not isinstance(value, list) or not value:
        r.fail("seeds", f"must be a non-empty list of integers or a table {{start, count}}, got {value!r}")
    seeds = [r.integer(v, "seeds", 0, MAX_SEED, "a seed") for v in value]
    if len(set(seeds)) != len(seeds):
        r.fail("seeds", "a seed is listed twice")
    return seeds


def _config(r: _Reader, value, folder: Path) -> Path:
    from spintrack.filters.io.config import config_path, load_config

    if not isinstance(value, str) or not value:
        r.fail("config", f"must be a path or a bundled configuration's name, got {value!r}")
    local = folder / value
    try:
        path = local if local.exists() or len(Path(value).parts) != 1 else config_path(value)
        load_config(path)        # its own errors name the configuration file
    except InputError as exc:
        if exc.path in (str(local), value):
            r.fail("config", f"{value!r}: {exc.reason}")
        raise
    return Path(path).resolve()


def _tapes(r: _Reader, raw, folder: Path) -> list:
    found = []
    for pattern in r.strings(raw, "tapes"):
        full = pattern if Path(pattern).is_absolute() else str(folder / pattern)
        matches = sorted(glob.glob(full)) if glob.has_magic(pattern) else ([full] if Path(full).exists() else [])
        if not matches:
            r.fail("tapes", f"{pattern!r} matches no file (relative to {folder})")
        found += [str(Path(m).resolve()) for m in matches if not Path(m).is_dir()]
    return list(dict.fromkeys(found))


def _options(r: _Reader, raw) -> dict:
    stages = tuple(r.strings(raw, "stages")) if "stages" in raw else STAGES
    unknown = [s for s in stages if s not in STAGES]
    if unknown or len(set(stages)) != len(stages):
        r.fail("stages", f"must be distinct stages among {', '.join(STAGES)}, got {list(stages)!r}")
    stages = tuple(s for s in STAGES if s in stages)
    free = None
    if "free" in raw:
        free = tuple(r.strings(raw, "free"))
        bad = [f for f in free if f not in ESTIMABLE]
        if bad:
            r.fail("free", f"unknown parameter(s) {', '.join(bad)}; known: {', '.join(ESTIMABLE)}")
    kind = raw.get("filter", "ekf")
    if kind not in FILTERS:
        r.fail("filter", f"must be one of {', '.join(FILTERS)}, got {kind!r}")
    smooth = raw.get("smooth", False)
    if not isinstance(smooth, bool):
        r.fail("smooth", f"must be true or false, got {smooth!r}")
    scheduler = raw.get("scheduler")
    if scheduler is not None and not (isinstance(scheduler, str) and "://" in scheduler):
        r.fail("scheduler", f"must be an address like tcp://HOST:8786, got {scheduler!r}")
    workers = raw.get("workers")
    if workers is not None:
        r.integer(workers, "workers", 1, MAX_WORKERS, "the number of workers")
    return {"stages": stages, "free": free, "filter": kind, "smooth": smooth, "scheduler": scheduler,
            "workers": workers}


def read_campaign(path) -> Campaign:
    """The campaign of file ``path`` with its tasks; an :class:`InputError` for any bad key or value."""
    path = Path(path)
    text = read_input_text(path)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, getattr(exc, "lineno", None), f"not valid TOML: {exc}") from None
    r = _Reader(path, text)
    extra = [k for k in raw if k != "campaign"]
    if extra or not isinstance(raw.get("campaign"), dict):
        raise InputError(path, _line_of(text, extra[0], None) if extra else None,
                         f"unknown section {extra[0]!r} (a campaign file has one [campaign] table)" if extra
                         else "no [campaign] table")
    raw = raw["campaign"]
    for key in raw:
        if key not in KEYS:
            raise InputError(path, _line_of(text, "campaign", key), f"[campaign] unknown key {key!r} (known: "
                                                                    f"{', '.join(KEYS)})")
    if "config" not in raw:
        r.fail(None, "needs config (a configuration file or a bundled name)")
    folder = path.resolve().parent
    config = _config(r, raw["config"], folder)
    opts = _options(r, raw)
    if ("tapes" in raw) == ("scenarios" in raw):
        r.fail("tapes" if "tapes" in raw else None, "give either tapes or scenarios (with seeds), not both"
               if "tapes" in raw else "needs tapes, or scenarios with seeds")
    common = dict(config_path=str(config), stages=opts["stages"], free=opts["free"], filter=opts["filter"],
                  smooth=opts["smooth"])
    if "tapes" in raw:
        for key in ("seeds", "sets"):
            if key in raw:
                r.fail(key, "applies to scenarios, not to tapes")
        if "solve" in opts["stages"] and "identify" not in opts["stages"]:
            r.fail("stages", "solve on tape files needs identify (the labels come from it)")
        tasks = [Task(key=task_key(config, opts, tape=t), name=t, tape=t, **common) for t in _tapes(r, raw, folder)]
    else:
        tasks = _simulated(r, raw, config, opts, common)
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        r.fail("tapes" if "tapes" in raw else "scenarios", "the same tape is listed twice")
    if len(tasks) > MAX_TASKS:
        r.fail("tapes" if "tapes" in raw else "seeds", f"{len(tasks)} tasks, at most {MAX_TASKS}")
    return Campaign(path=str(path), config_path=str(config), stages=opts["stages"], tasks=tasks,
                    scheduler=opts["scheduler"], workers=opts["workers"])


def _simulated(r: _Reader, raw, config, opts, common) -> list:
    from spintrack.filters.io.ranges import SCENARIO_RANGES
    from spintrack.filters.io.scenarios import load_scenario, scenario_path

    if "seeds" not in raw:
        r.fail(None, "scenarios need seeds (a list, or {start, count})")
    seeds = _seeds(r, raw["seeds"])
    sets = raw.get("sets")
    if sets is not None:
        rng = SCENARIO_RANGES["scenario", "n_sets"]
        r.integer(sets, "sets", int(rng.lo), int(rng.hi), "the number of data sets")
    tasks = []
    for name in r.strings(raw, "scenarios"):
        try:
            scenario = load_scenario(name)
            source = scenario_path(name)
        except InputError as exc:
            r.fail("scenarios", f"{name!r}: {exc.reason}")
        if getattr(scenario, "kind", None) == "explorer" or type(scenario).__name__ == "ExplorerScenario":
            r.fail("scenarios", f"{name!r} is an Explorer XI scenario; campaigns run slit-scanner scenarios")
        for seed in seeds:
            key = task_key(config, opts, scenario=source, seed=seed, sets=sets)
            tasks.append(Task(key=key, name=f"{scenario.name} seed {seed}", scenario=str(source), seed=seed,
                              sets=sets, **common))
    return tasks


def _digest(path) -> str:
    try:
        return hashlib.sha256(read_input_bytes(path)).hexdigest()
    except InputError as exc:        # an unreadable tape: its task fails with the reason, keyed by its name
        return f"unreadable: {exc.reason}"


def task_key(config, opts, tape=None, scenario=None, seed=None, sets=None) -> str:
    """The key of a task's outputs (20 hex digits of a SHA-256): the input's bytes, the configuration's,
    the stages and options, and the spintrack version."""
    from spintrack import __version__

    what = {"version": __version__, "config": _digest(config), "stages": list(opts["stages"]),
            "free": opts["free"] and list(opts["free"]), "filter": opts["filter"], "smooth": opts["smooth"]}
    if tape is not None:
        what["tape"] = _digest(tape)
    else:
        what.update(scenario=_digest(scenario), seed=seed, sets=sets)
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:20]
