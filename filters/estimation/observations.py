"""The rows the batch solver fits: identified transits and Moore's sun/earth observations.

:class:`Observations` holds one row per event: its time after the tape
epoch, the direction (or vector) it constrains, its slit and its ``kind``
(:data:`KIND_NAMES`): a star-scanner slit transit (seed 001, Chapter 3), or
for the Explorer XI problem (seed 000, Appendix IV) a solar transit time, a
sun amplitude, or an earth horizon / terminator edge time. Time rows have
residuals in s, amplitude rows in cosine units (:data:`TIME_KINDS`).
:func:`observations_from_labels` builds the star-scanner rows from a tape
and its labels, with apparent directions as the simulator computes them;
:func:`initial_azimuth` gives the solver a starting azimuth from them.

>>> obs = Observations(t=[0.0, 0.5, 1.0], directions=[0.0, 0.0, 1.0], slit=[1, 2, 3], set_id=[1, 1, 2])
>>> len(obs), obs.sets(), obs.select(obs.set_id == 2).slit.tolist()
(3, [1, 2], [3])
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from spintrack.filters.io.tape import isolated_rows

# Measurement kinds (Observations.kind). The slit scanner's transits are kind 0;
# Moore's Appendix IV observations are the others.
KIND_SLIT = 0
KIND_SUN_TIME = 1
KIND_SUN_AMPLITUDE = 2
KIND_EARTH_HORIZON = 3
KIND_EARTH_TERMINATOR = 4
KIND_NAMES = {KIND_SLIT: "slit transit", KIND_SUN_TIME: "sun time", KIND_SUN_AMPLITUDE: "sun amplitude",
              KIND_EARTH_HORIZON: "earth horizon", KIND_EARTH_TERMINATOR: "earth terminator"}
TIME_KINDS = (KIND_SLIT, KIND_SUN_TIME, KIND_EARTH_HORIZON, KIND_EARTH_TERMINATOR)   # residuals in s


@dataclass
class Observations:
    """Identified transits: one row per (source, slit) event.

    ``t`` seconds after the tape epoch, ``directions`` (N, 3) unit vectors of
    the source in S1 (apparent, as seen from the spacecraft), ``slit`` 1..3.
    ``target`` is the constraint value at the event (0 for a point source).
    ``row`` indexes the tape row each transit came from (reported for
    rejected transits). ``frame`` names S1 ("ICRF" or "mean-of-date").

    Sun/earth rows (Moore, Appendix IV): ``kind`` per row (:data:`KIND_NAMES`,
    default all :data:`KIND_SLIT`; ``slit`` is 0 on other rows);
    ``directions`` is the Sun unit for sun rows and the spacecraft -> Earth
    centre vector in Earth radii for earth rows; ``target`` the raw spike
    amplitude on amplitude rows; ``extra`` (N, 3) the Sun unit on earth
    rows; ``sigma`` the a-priori sigma of each row (s for time rows, cosine
    units for amplitude rows; None: the uniform ``sigma_us`` of
    :func:`spintrack.filters.estimation.batch.solve`).
    """

    t: np.ndarray
    directions: np.ndarray
    slit: np.ndarray
    set_id: np.ndarray | None = None
    source: list | None = None
    row: np.ndarray | None = None
    target: np.ndarray | None = None
    frame: str = "ICRF"
    n_pulses: int | None = None
    skipped: dict = field(default_factory=dict)
    kind: np.ndarray | None = None
    sigma: np.ndarray | None = None
    extra: np.ndarray | None = None

    def __post_init__(self):
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        n = self.t.shape[0]
        self.directions = np.broadcast_to(np.asarray(self.directions, dtype=np.float64), (n, 3)).copy()
        self.slit = np.asarray(self.slit, dtype=np.int64).reshape(-1)
        self.set_id = (np.ones(n, dtype=np.int64) if self.set_id is None
                       else np.asarray(self.set_id, dtype=np.int64).reshape(-1))
        self.source = ["?"] * n if self.source is None else list(self.source)
        self.row = np.arange(n) if self.row is None else np.asarray(self.row, dtype=np.int64).reshape(-1)
        self.target = np.zeros(n) if self.target is None else np.asarray(self.target, dtype=np.float64).reshape(-1)
        self.kind = (np.zeros(n, dtype=np.int64) if self.kind is None
                     else np.asarray(self.kind, dtype=np.int64).reshape(-1))
        if self.sigma is not None:
            self.sigma = np.broadcast_to(np.asarray(self.sigma, dtype=np.float64), (n,)).copy()
        self.extra = (np.zeros((n, 3)) if self.extra is None
                      else np.broadcast_to(np.asarray(self.extra, dtype=np.float64), (n, 3)).copy())
        for name in ("slit", "set_id", "row", "target", "kind"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"Observations.{name} has {getattr(self, name).shape[0]} rows, t has {n}")
        if len(self.source) != n:
            raise ValueError(f"Observations.source has {len(self.source)} rows, t has {n}")
        if n and not np.isin(self.kind, tuple(KIND_NAMES)).all():
            raise ValueError(f"Observations.kind must be one of {sorted(KIND_NAMES)}")
        if self.sigma is not None and not np.all(self.sigma > 0):
            raise ValueError("Observations.sigma must be positive")
        if n and not np.isin(self.slit[self.kind == KIND_SLIT], (1, 2, 3)).all():
            raise ValueError("Observations.slit must be 1, 2 or 3")
        if self.n_pulses is None:
            self.n_pulses = n

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def select(self, mask) -> "Observations":
        mask = np.asarray(mask)
        idx = np.flatnonzero(mask) if mask.dtype == bool else mask
        return replace(self, t=self.t[idx], directions=self.directions[idx], slit=self.slit[idx],
                       set_id=self.set_id[idx], source=[self.source[i] for i in idx], row=self.row[idx],
                       target=self.target[idx], kind=self.kind[idx],
                       sigma=None if self.sigma is None else self.sigma[idx], extra=self.extra[idx])

    def sets(self) -> list:
        return sorted(set(int(s) for s in self.set_id))


def observations_from_labels(tape, sources, slits, config=None, catalog=None, rotation=None, frame="ICRF",
                             skip=("Moon", "Sun")):
    """Observations from a tape and per-row labels (``sources[i]`` a name or None,
    ``slits[i]`` 1..3 or 0), with apparent directions as the simulator computes
    them: catalog stars and planets once per data set at the set's mid time,
    seen from the geostationary spacecraft at ``config.spacecraft`` (formats.md
    section 1). The Moon (an extended body seen at its trailing-edge egress)
    and the Sun sensor's pulses are left out and counted in ``skipped``, and so are
    the rows isolated in time (:func:`~spintrack.filters.io.tape.isolated_rows`:
    ``skipped["isolated in time"]``, not in ``n_pulses``; they take no part in a set's mid time).
    ``rotation`` (3, 3), if given, maps ICRF components into the output
    ``frame`` (e.g. :func:`spintrack.models.ephemeris.mean_of_date_rotation`).
    """
    from spintrack.models.errors import InputError
    from spintrack.models import catalog as catalog_mod
    from spintrack.models import ephemeris as eph
    from spintrack.models.timescales import time_from_utc

    n = len(tape)
    sources = list(sources)
    slits = np.asarray(slits, dtype=np.int64).reshape(-1)
    if len(sources) != n or slits.shape[0] != n:
        raise InputError("<labels>", None, f"labels have {len(sources)} sources / {slits.shape[0]} slits, tape {n} rows")
    lon = config.spacecraft.longitude_deg if config is not None else -47.0
    lat = config.spacecraft.latitude_deg if config is not None else 0.0
    isolated = isolated_rows(tape.set_id, tape.t)
    is_pulse = (np.asarray(tape.kind) == "pulse") & ~isolated
    use = np.array([bool(s) and s not in skip for s in sources]) & (slits > 0) & is_pulse
    skipped = {}
    for s, ok, sl in zip(sources, use, slits):
        if not ok and s:
            skipped[s] = skipped.get(s, 0) + 1
    if isolated.any():
        skipped["isolated in time"] = int(isolated.sum())
    hips = sorted({int(s.split()[1]) for s, ok in zip(sources, use) if ok and s.startswith("HIP ")})
    if catalog is None and hips:
        limit = config.search.magnitude_limit if config is not None else 4.0
        catalog = catalog_mod.load_bright_stars(max(limit, 4.0))
        missing = [h for h in hips if not np.any(catalog.hip == h)]
        if missing:
            catalog = catalog_mod.load_bright_stars(max(limit, 6.5))
    star_rows = {}
    for h in hips:
        try:
            star_rows[h] = catalog.index_of(h)
        except KeyError as exc:
            raise InputError("<labels>", None, str(exc)) from None
    stars_sel = catalog.select(np.array([star_rows[h] for h in hips], dtype=int)) if hips else None
    sky = catalog_mod.to_skyfield_stars(stars_sel) if hips else None
    hip_col = {h: i for i, h in enumerate(hips)}

    idx = np.flatnonzero(use)
    directions = np.zeros((idx.size, 3))
    set_col = tape.set_id[idx]
    for set_number in np.unique(set_col):
        in_set = (tape.set_id == set_number) & ~isolated
        mid = 0.5 * (float(tape.t[in_set].min()) + float(tape.t[in_set].max()))
        t_mid = time_from_utc(tape.epoch, np.array([mid]))
        pos, vel = eph.spacecraft_geostationary(t_mid, lon, lat)
        star_dirs = (np.atleast_2d(eph.apparent_star_directions(sky, time_from_utc(tape.epoch, mid), pos[0], vel[0]))
                     if sky is not None else None)
        rows_here = np.flatnonzero(set_col == set_number)
        cache = {}
        for k in rows_here:
            name = sources[idx[k]]
            if name.startswith("HIP "):
                directions[k] = star_dirs[hip_col[int(name.split()[1])]]
            else:
                if name not in cache:
                    try:
                        unit, _ = eph.apparent_body(name.lower(), t_mid, pos, vel)
                    except ValueError as exc:
                        raise InputError("<labels>", None, f"unknown source {name!r}: {exc}") from None
                    cache[name] = np.atleast_2d(unit)[0]
                directions[k] = cache[name]
    if rotation is not None:
        directions = directions @ np.asarray(rotation, dtype=float).T
    return Observations(t=tape.t[idx], directions=directions, slit=slits[idx], set_id=set_col,
                        source=[sources[i] for i in idx], row=idx, frame=frame,
                        n_pulses=int(is_pulse.sum()), skipped=skipped)


def initial_azimuth(obs: Observations, params: Mapping, sdot_min_deg_s: float, sdot_max_deg_s: float,
                    optical_axis_offset_deg: float = 19.90, field_halfwidth_deg: float = 15.0) -> dict:
    """Starting ``s0_deg`` (tape epoch) and ``sdot_deg_s`` from labelled transits
    and an approximate axis: each transit puts the azimuth at its crossing
    value (closed form,
    :meth:`SlitScanner.crossing_azimuths_deg <spintrack.models.sensors.slit_scanner.SlitScanner.crossing_azimuths_deg>`) modulo 360;
    the rate maximising ``|sum exp(i (s_cross - sdot t))|`` over the
    configured bounds (a periodogram, resolution 1/50 of its peak width,
    then a parabola through the three best points) and the phase at that
    rate give the linear azimuth."""
    from spintrack.models.sensors.slit_scanner import SlitScanner

    sc = SlitScanner(optical_axis_offset_deg=optical_axis_offset_deg, field_halfwidth_deg=field_halfwidth_deg)
    s_cross, _, _ = sc.crossing_azimuths_deg(params, obs.directions)
    s_obs = np.radians(s_cross[np.arange(len(obs)), obs.slit - 1])
    t = obs.t - obs.t.mean()
    span = max(float(np.ptp(obs.t)), 1e-3)
    step = 360.0 / span / 50.0
    grid = np.arange(sdot_min_deg_s, sdot_max_deg_s + step, step)
    power = np.empty(grid.size)
    for i0 in range(0, grid.size, 256):
        g = grid[i0:i0 + 256]
        phase = s_obs[None, :] - np.radians(g)[:, None] * t[None, :]
        power[i0:i0 + 256] = np.abs(np.exp(1j * phase).sum(axis=1))
    k = int(np.argmax(power))
    rate = grid[k]
    if 0 < k < grid.size - 1:
        y0, y1, y2 = power[k - 1:k + 2]
        denom = y0 - 2 * y1 + y2
        if denom < 0:
            rate = grid[k] + 0.5 * step * (y0 - y2) / denom
    s_mid = np.degrees(np.angle(np.exp(1j * (s_obs - np.radians(rate) * t)).sum()))
    s0 = (s_mid - rate * obs.t.mean()) % 360.0
    return {"s0_deg": float(s0), "sdot_deg_s": float(rate)}
