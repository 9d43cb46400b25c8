"""Figures and a Markdown summary of a solution (issue 8).

:func:`build_report` draws, for a ``spintrack-solution/1`` document and its
tape, PNG figures with matplotlib (Agg backend, imported inside the
functions), each titled with the tape, the method and the epoch:

* ``residuals.png``: post-fit transit-time residuals against time, one
  colour per source, one panel per slit, with the +-3 sigma band (sigma the
  a-priori transit sigma scaled by the solution's variance factor); rejected
  transits as crosses;
* ``residual_means.png``: per source and slit, the mean residual with its
  standard error (a timing shift such as the report's Sirius shift, Chapter
  4, stands out);
* ``pulse_map.png``: the folded pulse map, spin azimuth ``s(t) mod 360``
  of every pulse against the scan number, identified pulses coloured by
  source (filled when the source gave a full triplet in that scan), noise
  grey, with the azimuth histogram above (Figures 2-9 and 4-5);
* ``sky_track.png``: the spin axis of each data set (``sets`` of a ``solve
  --per-set`` solution) in the tangent plane around their mean, arcsec, with
  1-sigma ellipses (Figures 3-7 to 3-9);
* for filter solutions (``method`` ekf/ukf[+rts]): ``nis.png`` (NIS per
  update, its running mean over the consistency window with the chi-square
  bounds, and NEES against a truth when given) and ``whiteness.png`` (the
  normalised-innovation autocorrelation with its 95 % band).

Residuals are recomputed from the tape and the labels with
:func:`spintrack.filters.estimation.batch_problem.residual_function` at the solution's parameters. A
filter solution holds only summaries of NIS; the per-update series is
recomputed by running the same filter again (:func:`rerun_filter`, the
settings ``spintrack track`` wrote), and checked against the file's
``nis_mean``. ``report.md`` beside the figures lists the parameters with
1-sigma, the sources used, the rejected transits and the consistency
verdicts, and links every figure.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ARCSEC = 3600.0
FIGURE_DPI = 80
SLIT_MARKERS = {1: "<", 2: "o", 3: ">"}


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
    notes: list = field(default_factory=list)


# --------------------------------------------------------------- inputs
def config_for(tape, config_path=None):
    """The configuration: ``config_path``, else the tape's ``config`` metadata
    (relative to the bundled data/ directory, as ``spintrack simulate`` writes it)."""
    from spintrack.filters.io.config import load_config
    from spintrack.models.errors import InputError
    from spintrack.models.paths import data_dir

    if config_path:
        return load_config(config_path)
    name = tape.metadata.get("config")
    if not name:
        raise InputError("<tape>", None, "the tape names no configuration: give --config CFG")
    path = Path(name) if Path(name).is_absolute() else data_dir() / name
    return load_config(path)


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


def is_filter(doc) -> bool:
    return str(doc.get("method", "")).split("+")[0] in ("ekf", "ukf")


def rerun_filter(doc, tape, config, truth=None, inflate=100.0):
    """Per-update NIS, innovations, S and (with a truth) NEES of a filter
    solution, recomputed by running the engine that wrote it (the file's
    ``engine``: :func:`spintrack.filters.scanner.scan_engine.track_tape_scan` for "scan", else
    :class:`spintrack.filters.scanner.sequential.Tracker` pulse by pulse) with the settings in
    the file (filter kind, free set, process noise; the initial-covariance
    inflation is not stored: ``inflate``, track's default)."""
    from spintrack.filters.scanner import sequential as sq
    from spintrack.filters.estimation.consistency import nees

    kind = str(doc["method"]).split("+")[0]
    pn = doc.get("process_noise") or {}
    noise = sq.ProcessNoise(axis_arcsec_per_sqrt_h=pn.get("axis_arcsec_per_sqrt_h", sq.ProcessNoise().axis_arcsec_per_sqrt_h),
                            slit_arcsec_per_sqrt_h=pn.get("slit_arcsec_per_sqrt_h", 0.0))
    settings = sq.FilterSettings(kind=kind, sigma_us=config.sensor.transit_sigma_us, process=noise)
    layout = sq.Layout(list(doc["free"]))
    rotation = None
    if config.frame == "mean-of-date":
        from spintrack.models.ephemeris import mean_of_date_rotation
        from spintrack.models.timescales import time_from_utc

        rotation = mean_of_date_rotation(time_from_utc(tape.epoch))
    init = sq.batch_initializer(config, layout.free, rotation=rotation, frame=config.frame)
    if doc.get("engine") == "scan":          # the engine that wrote the file (spintrack track's default)
        from spintrack.filters.scanner.scan_engine import track_tape_scan

        res = track_tape_scan(tape, config, layout.free, settings, initializer=init, inflate=inflate,
                              rotation=rotation)
    else:
        tr = sq.Tracker(tape.epoch, config, layout.free, settings, initializer=init, inflate=inflate,
                        rotation=rotation)
        for i, (sid, t, kind_, w) in enumerate(zip(tape.set_id.tolist(), tape.t.tolist(), tape.kind.tolist(),
                                                   tape.width.tolist())):
            tr.push(sid, t, kind_, w, i)
        tr.finish()
        res = sq.result_of(tr, smooth=False)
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
        errors, covs = sq.truth_state_errors(res, {k: float(v) for k, v in truth["parameters"].items()})
        out["nees"] = nees(errors, covs)
        out["nees_dim"] = int(errors.shape[1])
    return out


def gather(doc, tape, config, tape_name, labels_path=None, truth_path=None, filter_series=True) -> ReportInputs:
    """Everything the figures need, from a solution, its tape and labels."""
    from spintrack.filters.estimation import observations

    sources, slits, where = labels_for(tape, config, labels_path, truth_path)
    rotation = None
    if doc.get("frame", config.frame) == "mean-of-date":
        from spintrack.models.ephemeris import mean_of_date_rotation
        from spintrack.models.timescales import time_from_utc

        rotation = mean_of_date_rotation(time_from_utc(tape.epoch))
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
        truth = json.loads(Path(truth_path).read_text(encoding="utf-8"))
    inputs = ReportInputs(
        solution=doc, tape_name=tape_name, epoch=doc["epoch"], method=str(doc["method"]),
        t_s=obs.t, residual_us=r_us, source=list(obs.source), slit=obs.slit, set_id=obs.set_id, rejected=rejected,
        sigma_us=sigma_us, pulse_t_s=np.asarray(tape.t)[idx], pulse_source=[sources[i] for i in idx],
        pulse_slit=np.asarray(slits)[idx], pulse_set=np.asarray(tape.set_id)[idx], labels_from=where, truth=truth)
    if is_filter(doc) and filter_series:
        inputs.filter_series = rerun_filter(doc, tape, config, truth)
        mean_file = (doc.get("consistency") or {}).get("nis_mean")
        mean_new = float(np.mean(inputs.filter_series["nis"])) if inputs.filter_series["nis"].size else float("nan")
        if mean_file is not None and abs(mean_new - mean_file) > 1e-6 * max(1.0, abs(mean_file)):
            inputs.notes.append(f"the recomputed NIS series (mean {mean_new:.4f}) differs from the file's "
                                f"(mean {mean_file:.4f}): the filter was run with other settings")
    return inputs


# --------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _title(inp: ReportInputs, what: str) -> str:
    return f"{what}\n{inp.tape_name} · {inp.method} · epoch {inp.epoch}"


MAX_COLOURED_SOURCES = 15
MAX_BAR_SOURCES = 20
OTHER_COLOUR = (0.35, 0.35, 0.35)


def source_colours(names) -> dict:
    """A colour per source: the ``MAX_COLOURED_SOURCES`` most frequent in
    ``names`` (a list with repeats) get distinct colours (tab10, then Dark2),
    the rest :data:`OTHER_COLOUR` (drawn and labelled as "other sources").
    Greys are left out of the palette: grey marks noise."""
    plt = _plt()
    tab10, dark2 = list(plt.get_cmap("tab10").colors), list(plt.get_cmap("Dark2").colors)
    cmap = tab10[:7] + tab10[8:] + dark2[:7]   # no greys: grey is noise
    counts = {}
    for n in names:
        if n:
            counts[n] = counts.get(n, 0) + 1
    ranked = sorted(counts, key=lambda n: (-counts[n], n))
    return {n: (cmap[i] if i < MAX_COLOURED_SOURCES else OTHER_COLOUR) for i, n in enumerate(ranked)}


def _groups(colours: dict):
    """``[(label, colour, [names])]``: coloured sources one by one, then the others together."""
    out = [(n, c, [n]) for n, c in colours.items() if c != OTHER_COLOUR]
    rest = [n for n, c in colours.items() if c == OTHER_COLOUR]
    if rest:
        out.append((f"{len(rest)} other sources", OTHER_COLOUR, rest))
    return out


def _member(names, members) -> np.ndarray:
    keep = set(members)
    return np.array([n in keep for n in names], dtype=bool)


def _save(fig, path):
    from spintrack.models.atomic import atomic_write

    with atomic_write(path, mode="wb") as handle:
        fig.savefig(handle, format="png", dpi=FIGURE_DPI)
    _plt().close(fig)


def plot_residuals(inp: ReportInputs, path) -> None:
    plt = _plt()
    colours = source_colours(inp.pulse_source)
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    t_min = inp.t_s / 60.0
    band = 3.0 * inp.sigma_us
    lim = max(4.0 * inp.sigma_us, float(np.percentile(np.abs(inp.residual_us), 99.5)) * 1.1 if inp.t_s.size else 1.0)
    for j, ax in zip((1, 2, 3), axes):
        on = inp.slit == j
        ax.axhspan(-band, band, color="0.92", zorder=0)
        ax.axhline(band, color="0.4", lw=0.8, ls="--")
        ax.axhline(-band, color="0.4", lw=0.8, ls="--")
        ax.axhline(0.0, color="0.2", lw=0.6)
        for label, colour, members in _groups(colours):
            m = on & _member(inp.source, members) & ~inp.rejected
            if m.any():
                ax.plot(t_min[m], inp.residual_us[m], ".", ms=3, color=colour, label=label)
        rj = on & inp.rejected
        if rj.any():
            ax.plot(t_min[rj], np.clip(inp.residual_us[rj], -lim, lim), "x", ms=4, color="k", label="rejected")
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(f"slit {j}: O-C (us)")
        ax.text(0.005, 0.95, f"+-3 sigma = +-{band:.0f} us", transform=ax.transAxes, va="top", fontsize=8)
    axes[-1].set_xlabel("time after epoch (min)")
    handles, labels = axes[1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=7, markerscale=2, frameon=False)
    fig.suptitle(_title(inp, "Transit-time residuals"), fontsize=10)
    fig.subplots_adjust(right=0.82, top=0.9, hspace=0.12)
    _save(fig, path)


def residual_means(inp: ReportInputs) -> list:
    """Per (source, slit) of the used transits: n, mean (us), standard error (us)."""
    out = []
    use = ~inp.rejected
    for name in sorted(set(inp.source)):
        for j in (1, 2, 3):
            m = use & (inp.slit == j) & np.array([s == name for s in inp.source])
            if m.sum() >= 2:
                r = inp.residual_us[m]
                out.append({"source": name, "slit": j, "n": int(m.sum()), "mean_us": float(r.mean()),
                            "standard_error_us": float(r.std(ddof=1) / math.sqrt(m.sum()))})
    return out


def plot_residual_means(inp: ReportInputs, path) -> None:
    plt = _plt()
    rows = residual_means(inp)
    total = {}
    for r in rows:
        total[r["source"]] = total.get(r["source"], 0) + r["n"]
    ranked = sorted(total, key=lambda n: (-total[n], n))
    names = ranked[:MAX_BAR_SOURCES]
    fig, ax = plt.subplots(figsize=(9, 4.8))
    width = 0.27
    slit_colour = {1: "tab:blue", 2: "tab:orange", 3: "tab:green"}
    for j in (1, 2, 3):
        xs, ms, es = [], [], []
        for i, n in enumerate(names):
            r = [x for x in rows if x["source"] == n and x["slit"] == j]
            if r:
                xs.append(i + (j - 2) * width)
                ms.append(r[0]["mean_us"])
                es.append(r[0]["standard_error_us"])
        ax.bar(xs, ms, width, yerr=es, color=slit_colour[j], label=f"slit {j}", capsize=1.5, error_kw={"lw": 0.7})
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("mean O-C (us), +-1 standard error")
    if len(ranked) > len(names):
        ax.text(0.01, 0.02, f"the {len(names)} sources with most transits; {len(ranked) - len(names)} others not shown "
                "(report.md lists the significant means)", transform=ax.transAxes, fontsize=7)
    ax.legend(fontsize=8)
    ax.set_title(_title(inp, "Mean residual per source and slit"), fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def spin_azimuth_deg(doc, t_s):
    """s(t) = s0 + sdot t + sddot t^2/2 + sdddot t^3/6 (formats.md section 1), unwrapped."""
    p = doc["parameters"]
    t = np.asarray(t_s, dtype=float)
    return p["s0_deg"] + p["sdot_deg_s"] * t + p["sddot_deg_s2"] * t ** 2 / 2 + p["sdddot_deg_s3"] * t ** 3 / 6


def triplet_members(scan, source, slit) -> np.ndarray:
    """True for a labelled pulse whose source crossed all three slits in the same scan."""
    seen = {}
    for sc, s, j in zip(scan, source, slit):
        if s:
            seen.setdefault((int(sc), s), set()).add(int(j))
    return np.array([bool(s) and seen.get((int(sc), s), set()) >= {1, 2, 3} for sc, s in zip(scan, source)])


def plot_pulse_map(inp: ReportInputs, path) -> dict:
    """Folded pulse map; returns counts (pulses, noise, triplet members)."""
    plt = _plt()
    s = spin_azimuth_deg(inp.solution, inp.pulse_t_s)
    az = np.mod(s, 360.0)
    rev = np.floor(s / 360.0).astype(np.int64)
    _, scan = np.unique(rev, return_inverse=True)
    labelled = np.array([bool(x) for x in inp.pulse_source])
    trip = triplet_members(scan, inp.pulse_source, inp.pulse_slit)
    colours = source_colours(inp.pulse_source)
    fig, (ah, ax) = plt.subplots(2, 1, figsize=(9, 8), sharex=True, gridspec_kw={"height_ratios": [1, 3.2]})
    bins = np.linspace(0, 360, 721)
    ah.hist(az[~labelled], bins=bins, color="0.6", label="noise / unlabelled")
    ah.hist(az[labelled], bins=bins, color="tab:blue", alpha=0.8, label="identified")
    ah.set_yscale("log")
    ah.set_ylabel("pulses per 0.5 deg")
    ah.legend(fontsize=7, loc="upper right")
    ax.plot(az[~labelled], scan[~labelled], ".", ms=1.5, color="0.7", label="noise / unlabelled")
    for label, colour, members in _groups(colours):
        m = _member(inp.pulse_source, members)
        full, part = m & trip, m & ~trip
        if full.any():
            ax.plot(az[full], scan[full], "o", ms=2.2, color=colour, label=label)
        if part.any():
            ax.plot(az[part], scan[part], "o", ms=2.2, mfc="none", mew=0.5, color=colour,
                    label=None if full.any() else label)
    # data-set boundaries
    for sid in np.unique(inp.pulse_set)[1:]:
        first = scan[inp.pulse_set == sid].min()
        ax.axhline(first - 0.5, color="k", lw=0.4, ls=":")
    ax.set_xlim(0, 360)
    ax.set_ylim(scan.max() + 1 if scan.size else 1, -1)
    ax.set_xlabel("spin azimuth s(t) mod 360 (deg)")
    ax.set_ylabel("scan number (dotted: data-set boundaries)")
    fig.text(0.01, 0.01, "filled: pulse of a full triplet (slits 1, 2, 3) in that scan; open: single or pair; "
             "grey: noise or unlabelled", fontsize=7)
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=7, markerscale=3, frameon=False)
    fig.suptitle(_title(inp, "Folded pulse map"), fontsize=10)
    fig.subplots_adjust(right=0.8, top=0.91, bottom=0.09, hspace=0.05)
    _save(fig, path)
    return {"pulses": int(az.size), "noise": int((~labelled).sum()), "triplet_members": int(trip.sum()),
            "scans": int(scan.max() + 1) if scan.size else 0}


def _axis_xyz(xi1_deg, xi2_deg):
    from spintrack.models.frames import spin_axis

    return np.asarray(spin_axis(xi1_deg, xi2_deg), dtype=float)


def tangent_plane_arcsec(axes, centre):
    """Gnomonic coordinates (east, north) in arcsec of unit vectors ``axes`` (N, 3)
    about the unit vector ``centre`` (east along z x centre)."""
    c = np.asarray(centre, dtype=float) / np.linalg.norm(centre)
    east = np.cross([0.0, 0.0, 1.0], c)
    east /= np.linalg.norm(east)
    north = np.cross(c, east)
    a = np.atleast_2d(axes)
    d = a @ c
    return np.degrees(np.stack([a @ east / d, a @ north / d], axis=-1)) * ARCSEC


def axis_points(doc):
    """Per-set (or the single) spin axes: list of {label, xi1, xi2, cov(2x2 deg^2) or None}."""
    pts = []
    for entry in doc.get("sets") or []:
        p, sg = entry["parameters"], entry.get("sigma") or {}
        cov = None
        if sg.get("xi1_deg") and sg.get("xi2_deg"):
            cov = np.diag([sg["xi1_deg"] ** 2, sg["xi2_deg"] ** 2])
        pts.append({"label": f"set {entry['set']}", "xi1": p["xi1_deg"], "xi2": p["xi2_deg"], "cov": cov})
    return pts


def _xi_cov(doc):
    c = doc.get("covariance")
    if not c or "xi1_deg" not in c["labels"] or "xi2_deg" not in c["labels"]:
        sg = doc.get("sigma") or {}
        if sg.get("xi1_deg") and sg.get("xi2_deg"):
            return np.diag([sg["xi1_deg"] ** 2, sg["xi2_deg"] ** 2])
        return None
    i, j = c["labels"].index("xi1_deg"), c["labels"].index("xi2_deg")
    m = np.asarray(c["matrix"], dtype=float)
    return m[np.ix_([i, j], [i, j])]  # batch: already scaled by the variance factor


def _ellipse(ax, xy, cov_tp, colour, **kw):
    from matplotlib.patches import Ellipse

    w, v = np.linalg.eigh(cov_tp)
    w = np.sqrt(np.maximum(w, 0.0))
    angle = math.degrees(math.atan2(v[1, 1], v[0, 1]))
    ax.add_patch(Ellipse(xy, 2 * w[1], 2 * w[0], angle=angle, fill=False, color=colour, **kw))


def tangent_covariance(xi1, xi2, cov_xi_deg2, centre):
    """The 2x2 covariance (arcsec^2) in the tangent plane of a (xi1, xi2) covariance (deg^2)."""
    h = 1e-6
    J = np.zeros((2, 2))
    for k, (d1, d2) in enumerate(((h, 0.0), (0.0, h))):
        plus = tangent_plane_arcsec(_axis_xyz(xi1 + d1, xi2 + d2), centre)[0]
        minus = tangent_plane_arcsec(_axis_xyz(xi1 - d1, xi2 - d2), centre)[0]
        J[:, k] = (plus - minus) / (2 * h)
    return J @ cov_xi_deg2 @ J.T


def plot_sky_track(inp: ReportInputs, path) -> dict:
    plt = _plt()
    doc = inp.solution
    pts = axis_points(doc)
    p = doc["parameters"]
    whole = {"label": "all sets" if pts else "solution", "xi1": p["xi1_deg"], "xi2": p["xi2_deg"], "cov": _xi_cov(doc)}
    vecs = np.array([_axis_xyz(q["xi1"], q["xi2"]) for q in pts] or [_axis_xyz(whole["xi1"], whole["xi2"])])
    centre = vecs.mean(axis=0)
    centre /= np.linalg.norm(centre)
    fig, ax = plt.subplots(figsize=(6.5, 6))
    cmap = plt.get_cmap("viridis")
    xy = tangent_plane_arcsec(vecs, centre) if pts else np.zeros((0, 2))
    for k, q in enumerate(pts):
        col = cmap(k / max(len(pts) - 1, 1))
        ax.plot(*xy[k], "o", color=col, ms=5)
        if q["cov"] is not None:
            _ellipse(ax, xy[k], tangent_covariance(q["xi1"], q["xi2"], q["cov"], centre), col, lw=1.0)
        ax.annotate(q["label"].replace("set ", ""), xy[k], textcoords="offset points", xytext=(4, 4), fontsize=7)
    if len(pts) > 1:
        ax.plot(xy[:, 0], xy[:, 1], "-", color="0.6", lw=0.7, zorder=0)
    fs = inp.filter_series or {}
    if "axis_xi_deg" in fs and len(fs["axis_xi_deg"]):
        # the filter's posterior axis along the pass, ellipses at five instants
        tr = np.array([_axis_xyz(a, b) for a, b in fs["axis_xi_deg"]])
        txy = tangent_plane_arcsec(tr, centre)
        t_min = fs["t_s"] / 60.0
        sc = ax.scatter(txy[:, 0], txy[:, 1], c=t_min, s=2, cmap="viridis", zorder=1)
        fig.colorbar(sc, ax=ax, shrink=0.7, label="filter posterior: time after epoch (min)")
        n = len(txy)
        for k in np.unique(np.linspace(n // 5, n - 1, 5).astype(int)):
            a, b = fs["axis_xi_deg"][k]
            _ellipse(ax, txy[k], tangent_covariance(a, b, fs["axis_cov_deg2"][k], centre),
                     sc.cmap(sc.norm(t_min[k])), lw=0.8)
        # view: the last 80 % of the pass (the start, from an inflated covariance, wanders far)
        late = txy[n // 5:]
        lo, hi = late.min(axis=0), late.max(axis=0)
        pad = 0.15 * max(float((hi - lo).max()), 2.0)
        view_lo, view_hi = lo - pad, hi + pad
        outside = int(np.sum(np.any((txy < view_lo) | (txy > view_hi), axis=1)))
        ax.set_xlim(view_lo[0], view_hi[0])
        ax.set_ylim(view_lo[1], view_hi[1])
        ax.set_aspect("equal", adjustable="box")
        if outside:
            ax.text(0.01, 0.07, f"{outside} early updates outside the view", transform=ax.transAxes, fontsize=7)
    w = tangent_plane_arcsec(_axis_xyz(whole["xi1"], whole["xi2"]), centre)[0]
    ax.plot(*w, "*", color="tab:red", ms=11, label=whole["label"])
    if whole["cov"] is not None:
        _ellipse(ax, w, tangent_covariance(whole["xi1"], whole["xi2"], whole["cov"], centre), "tab:red", lw=1.2)
    if inp.truth is not None:
        tp = inp.truth["parameters"]
        tt = tangent_plane_arcsec(_axis_xyz(tp["xi1_deg"], tp["xi2_deg"]), centre)[0]
        ax.plot(*tt, "+", color="k", ms=12, mew=1.5, label="truth")
    if "axis_xi_deg" not in fs:
        ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east of mean axis (arcsec)")
    ax.set_ylabel("north of mean axis (arcsec)")
    ax.grid(alpha=0.3)
    ra, dec = (float(v) for v in _ra_dec(centre))
    ax.text(0.01, 0.01, f"mean axis RA {ra:.4f} deg, Dec {dec:.4f} deg; ellipses 1 sigma"
            + ("" if pts or "axis_xi_deg" in fs else "\n(no per-set solutions: run solve --per-set)"),
            transform=ax.transAxes, fontsize=7)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(_title(inp, "Spin-axis track on the sky"), fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return {"sets": len(pts), "mean_ra_deg": ra, "mean_dec_deg": dec,
            "spread_arcsec": float(np.sqrt(np.mean(np.sum(xy ** 2, axis=1)))) if len(pts) else None}


def _ra_dec(axis):
    from spintrack.models.frames import axis_to_ra_dec

    return axis_to_ra_dec(axis)


def running_mean(x, window: int):
    x = np.asarray(x, dtype=float)
    if x.size < window:
        return np.zeros(0)
    c = np.cumsum(np.concatenate([[0.0], x]))
    return (c[window:] - c[:-window]) / window


def plot_nis(inp: ReportInputs, path) -> dict:
    from scipy.stats import chi2

    plt = _plt()
    fs = inp.filter_series
    cons = inp.solution.get("consistency") or {}
    window = int(cons.get("nis_window", 100))
    has_nees = "nees" in fs
    fig, axes = plt.subplots(2 if has_nees else 1, 1, figsize=(9, 6.5 if has_nees else 4), sharex=True, squeeze=False)
    ax = axes[0, 0]
    t_min = fs["t_s"] / 60.0
    ax.plot(t_min, fs["nis"], ".", ms=1.5, color="0.65", label="NIS per update")
    rm = running_mean(fs["nis"], window)
    lo, hi = chi2.ppf([0.025, 0.975], window) / window
    inside = float(np.mean((rm >= lo) & (rm <= hi))) if rm.size else float("nan")
    if rm.size:
        ax.plot(t_min[window - 1:], rm, "-", color="tab:blue", lw=1.2, label=f"mean of {window}")
    ax.axhline(1.0, color="k", lw=0.6)
    ax.axhline(lo, color="tab:red", ls="--", lw=0.9, label=f"95 % bounds of a {window}-mean")
    ax.axhline(hi, color="tab:red", ls="--", lw=0.9)
    ax.axhline(chi2.ppf(0.999, 1), color="0.3", ls=":", lw=0.8, label="gate chi2(1) 99.9 %")
    ax.set_yscale("log")
    ax.set_ylim(1e-4, max(20.0, float(np.max(fs["nis"])) * 1.5 if fs["nis"].size else 20.0))
    ax.set_ylabel("NIS (1 dof)")
    ax.legend(fontsize=7, loc="lower right", ncol=2)
    out = {"nis_running_inside95": inside, "nis_mean": float(np.mean(fs["nis"])) if fs["nis"].size else None}
    if has_nees:
        a2 = axes[1, 0]
        n = fs["nees_dim"]
        a2.plot(t_min, fs["nees"], "-", color="tab:purple", lw=0.8, label=f"NEES ({n} states)")
        l2, h2 = chi2.ppf([0.025, 0.975], n)
        a2.axhline(n, color="k", lw=0.6)
        a2.axhline(l2, color="tab:red", ls="--", lw=0.9, label=f"chi2({n}) 95 % bounds")
        a2.axhline(h2, color="tab:red", ls="--", lw=0.9)
        a2.set_yscale("log")
        a2.set_ylabel("NEES")
        a2.legend(fontsize=7, loc="upper right")
        out["nees_inside95"] = float(np.mean((fs["nees"] >= l2) & (fs["nees"] <= h2)))
        out["nees_mean"] = float(np.mean(fs["nees"]))
    axes[-1, 0].set_xlabel("time after epoch (min)")
    fig.suptitle(_title(inp, "Filter consistency: NIS" + (" and NEES against the truth" if has_nees else "")),
                 fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return out


def plot_whiteness(inp: ReportInputs, path) -> dict:
    from spintrack.filters.estimation.consistency import whiteness

    plt = _plt()
    fs = inp.filter_series
    lags = int(((inp.solution.get("consistency") or {}).get("whiteness") or {}).get("ljung_box_lags") or 20)
    w = whiteness(fs["innovation_us"] / np.sqrt(fs["S_us2"]), lags=lags)
    rho = np.asarray(w["autocorrelation"])
    band = w["autocorrelation_band95"]
    fig, ax = plt.subplots(figsize=(7, 3.8))
    lags = np.arange(1, rho.size + 1)
    ax.vlines(lags, 0, rho, color="tab:blue", lw=2)
    ax.plot(lags, rho, "o", color="tab:blue", ms=3)
    ax.axhspan(-band, band, color="0.9", zorder=0)
    ax.axhline(band, color="tab:red", ls="--", lw=0.9, label=f"95 % band +-{band:.3f}")
    ax.axhline(-band, color="tab:red", ls="--", lw=0.9)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("lag (updates)")
    ax.set_ylabel("autocorrelation")
    ax.set_ylim(-max(0.1, 2.5 * band, 1.2 * np.abs(rho).max()), max(0.1, 2.5 * band, 1.2 * np.abs(rho).max()))
    ax.text(0.01, 0.03, f"Ljung-Box Q = {w['ljung_box_q']:.1f} over {w['ljung_box_lags']} lags, "
            f"p = {w['ljung_box_p']:.3f}", transform=ax.transAxes, fontsize=8)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(_title(inp, "Normalised innovation autocorrelation"), fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return w


# --------------------------------------------------------------- summary
def _fmt_sigma(key, sig):
    if sig is None:
        return "not determined"
    if key.endswith("_deg"):
        return f"{sig * ARCSEC:.3f} arcsec"
    if key == "sdot_deg_s":
        return f"{sig * ARCSEC:.4f} arcsec/s"
    if key.endswith("_s2"):
        return f"{sig * ARCSEC:.5f} arcsec/s^2"
    return f"{sig:.3g}"


def summary_markdown(inp: ReportInputs, figures: dict, stats: dict) -> str:
    doc = inp.solution
    p, sg = doc["parameters"], doc.get("sigma") or {}
    lines = [f"# spintrack report: {inp.tape_name}", "",
             f"Solution method **{inp.method}**, model {doc.get('model')}, frame {doc.get('frame')}, "
             f"epoch {inp.epoch}. Labels from {inp.labels_from}.", "", "## Parameters", "",
             "| parameter | value | 1-sigma |", "|---|---|---|"]
    for k, v in p.items():
        s = sg.get(k)
        lines.append(f"| {k} | {v:.8f} | {_fmt_sigma(k, s) if k in doc.get('free', []) else 'fixed'} |")
    if inp.truth is not None:
        lines += ["", "Against the simulation truth: " + ", ".join(
            f"{k} {((p[k] - inp.truth['parameters'][k] + 180) % 360 - 180 if k == 's0_deg' else p[k] - inp.truth['parameters'][k]) / sg[k]:+.2f} sigma"
            for k in doc.get("free", []) if sg.get(k) and k in inp.truth["parameters"])]
    used = ~inp.rejected
    rms = float(np.sqrt(np.mean(inp.residual_us[used] ** 2))) if used.any() else float("nan")
    srcs = sorted({s for s, u in zip(inp.source, used) if u})
    lines += ["", "## Transits", "",
              f"- {int(used.sum())} transits used of {len(inp.source)} labelled ({doc.get('n_pulses')} pulses on the tape); "
              f"recomputed RMS residual {rms:.1f} us (file: {doc.get('rms_residual_us', float('nan')):.1f} us); "
              f"3-sigma band +-{3 * inp.sigma_us:.0f} us.",
              f"- sources used ({len(srcs)}): {', '.join(srcs)}.",
              f"- rejected transits: {int(inp.rejected.sum())}"
              + (f" (e.g. tape rows {', '.join(str(e['row']) for e in doc.get('rejected', [])[:8])})"
                 if doc.get("rejected") else "") + "."]
    if doc.get("skipped"):
        lines.append("- left out of the fit: " + ", ".join(f"{k} {v}" for k, v in doc["skipped"].items()) + ".")
    means = [r for r in residual_means(inp) if r["n"] >= 5]
    big = sorted((r for r in means if abs(r["mean_us"]) > 3 * r["standard_error_us"]),
                 key=lambda r: -abs(r["mean_us"]) / r["standard_error_us"])
    lines.append(f"- mean residuals beyond 3 standard errors (of {len(means)} source/slit groups with >= 5 transits; "
                 f"{0.0027 * len(means):.1f} expected by chance): " + (", ".join(
        f"{r['source']} slit {r['slit']} {r['mean_us']:+.1f} +- {r['standard_error_us']:.1f} us" for r in big[:10])
        if big else "none") + ".")
    if "pulse_map" in stats:
        pm = stats["pulse_map"]
        lines.append(f"- pulse map: {pm['pulses']} pulses over {pm['scans']} scans, {pm['noise']} unlabelled, "
                     f"{pm['triplet_members']} in full triplets.")
    if "sky" in stats and stats["sky"]["sets"]:
        sk = stats["sky"]
        lines.append(f"- spin axis of {sk['sets']} data sets: RMS spread {sk['spread_arcsec']:.1f} arcsec about "
                     f"RA {sk['mean_ra_deg']:.4f}, Dec {sk['mean_dec_deg']:.4f} deg.")
    lines += ["", "## Consistency", ""]
    cons = doc.get("consistency") or {}
    verdicts = []
    if doc.get("variance_factor") is not None:
        verdicts.append(f"- batch variance factor {doc['variance_factor']:.3f} (1 when the a-priori sigma "
                        f"{doc.get('transit_sigma_us')} us is right).")
    if cons.get("nis_mean") is not None:
        # a gated filter's NIS is a truncated chi-square: judge it by the bounds of that distribution
        # (filters/estimation/consistency.py) where the solution has them, else by the plain chi-square bounds
        gated = cons.get("nis_gated_bounds95")
        lo, hi = gated if gated and None not in gated else cons["nis_bounds95"]
        kind = "gated 95 % bounds" if gated and None not in gated else "95 % bounds"
        ok = lo <= cons["nis_mean"] <= hi
        verdicts.append(f"- NIS mean {cons['nis_mean']:.3f} over {cons['nis_count']} updates, {kind} "
                        f"{lo:.3f}-{hi:.3f}: **{'consistent' if ok else 'NOT consistent'}**.")
        if "nis_windows_inside95" in cons:
            verdicts.append(f"- {100 * cons['nis_windows_inside95']:.0f} % of {cons['nis_window']}-update NIS "
                            f"windows inside their 95 % bounds.")
    wh = cons.get("whiteness") or {}
    if wh.get("ljung_box_p") is not None:
        verdicts.append(f"- whiteness: {100 * wh['autocorrelation_inside95']:.0f} % of lags inside the band, "
                        f"Ljung-Box p = {wh['ljung_box_p']:.3f}: **{'white' if wh['ljung_box_p'] > 0.01 else 'NOT white'}**.")
    if cons.get("nees_mean") is not None:
        lo, hi = cons["nees_final_bounds95"]
        ok = lo <= cons["nees_final"] <= hi
        verdicts.append(f"- final NEES {cons['nees_final']:.2f} ({cons['nees_dim']} states), 95 % bounds "
                        f"{lo:.2f}-{hi:.2f}: **{'consistent' if ok else 'NOT consistent'}**; mean over the pass "
                        f"{cons['nees_mean']:.2f}.")
    if "nis" in stats and stats["nis"].get("nees_inside95") is not None:
        verdicts.append(f"- recomputed NEES inside its chi-square 95 % bounds at "
                        f"{100 * stats['nis']['nees_inside95']:.0f} % of updates.")
    if doc.get("warnings"):
        verdicts += [f"- warning: {w}" for w in doc["warnings"]]
    lines += verdicts or ["- no consistency statistics in this solution."]
    lines += [f"- note: {n}" for n in inp.notes]
    lines += ["", "## Figures", ""]
    for name, (fname, caption) in figures.items():
        lines += [f"### {caption}", "", f"![{caption}]({fname})", ""]
    return "\n".join(lines) + "\n"


FIGURE_CAPTIONS = {
    "residuals": "Transit-time residuals per slit",
    "residual_means": "Mean residual per source and slit",
    "pulse_map": "Folded pulse map",
    "sky_track": "Spin-axis track on the sky",
    "nis": "NIS (and NEES) against time",
    "whiteness": "Innovation autocorrelation",
}


def build_report(inp: ReportInputs, out_dir, progress=None) -> dict:
    """Draw every figure that applies into ``out_dir`` and write ``report.md``
    (``progress(1)`` after each figure, if given); returns ``{"figures": {name: path}, "summary": path, "stats": {...}}``."""
    from spintrack.models.atomic import atomic_write

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures, stats = {}, {}

    def add(name, fn):
        path = out / f"{name}.png"
        result = fn(inp, path)
        figures[name] = (path.name, FIGURE_CAPTIONS[name])
        if result is not None:
            stats[name] = result
        if progress is not None:
            progress(1)

    add("residuals", plot_residuals)
    add("residual_means", plot_residual_means)
    add("pulse_map", plot_pulse_map)
    add("sky_track", plot_sky_track)
    stats["sky"] = stats.pop("sky_track")
    if inp.filter_series is not None:
        add("nis", plot_nis)
        add("whiteness", plot_whiteness)
    text = summary_markdown(inp, figures, stats)
    with atomic_write(out / "report.md") as handle:
        handle.write(text)
    return {"figures": {k: out / v[0] for k, v in figures.items()}, "summary": out / "report.md", "stats": stats}
