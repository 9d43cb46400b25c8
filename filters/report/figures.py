"""The report's figures (issue 8): PNG files drawn with matplotlib (Agg backend, imported inside
the functions), each titled with the tape, the method and the epoch, from a
:class:`spintrack.filters.report.inputs.ReportInputs`:

* :func:`plot_residuals` (``residuals.png``): post-fit transit-time residuals against time, one
  colour per source, one panel per slit, with the +-3 sigma band (sigma the a-priori transit
  sigma scaled by the solution's variance factor); rejected transits as crosses;
* :func:`plot_residual_means` (``residual_means.png``): per source and slit, the mean residual
  with its standard error (a timing shift such as the report's Sirius shift, Chapter 4, stands
  out);
* :func:`plot_pulse_map` (``pulse_map.png``): the folded pulse map, spin azimuth ``s(t) mod 360``
  of every pulse against the scan number, identified pulses coloured by source (filled when the
  source gave a full triplet in that scan), noise grey, with the azimuth histogram above
  (Figures 2-9 and 4-5);
* :func:`plot_sky_track` (``sky_track.png``): the spin axis of each data set (``sets`` of a
  ``solve --per-set`` solution) in the tangent plane around their mean, arcsec, with 1-sigma
  ellipses (Figures 3-7 to 3-9), and a filter's posterior axis along the pass;
* for filter solutions: :func:`plot_nis` (``nis.png``: NIS per update, its running mean over the
  consistency window with the chi-square bounds, and NEES against a truth when given) and
  :func:`plot_whiteness` (``whiteness.png``: the normalised-innovation autocorrelation with its
  95 % band).

Each plot function returns the statistics the summary quotes (or None).
"""
from __future__ import annotations

import math

import numpy as np

from spintrack.filters.report.inputs import ReportInputs

ARCSEC = 3600.0
FIGURE_DPI = 80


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


def _draw_filter_track(fig, ax, fs, centre):
    """The filter's posterior axis along the pass (``fs``: the re-run's series), coloured by time,
    with ellipses at five instants; the view is set to the last 80 % of the pass."""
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
        _draw_filter_track(fig, ax, fs, centre)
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
