"""The report's figures (issue 8): PNG files drawn with matplotlib (Agg backend, imported inside
the functions), each titled with the tape, the method and the epoch, from a
:class:`spintrack.filters.report.inputs.ReportInputs`:

* :func:`plot_residuals` (``residuals.png``): post-fit transit-time residuals against time, one
  colour per source (fixed per star), one panel per slit, with the ±3σ band (sigma the a-priori transit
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

Each ``figure_X(inp)`` builds the matplotlib Figure in the house style of
:mod:`spintrack.filters.report.style` (6.5 in wide at 200 dpi, constrained layout, legends outside
the axes, stars named and coloured by their HIP number, titles naming the spacecraft and pass) and
returns it with the statistics the summary quotes (or None); ``plot_X(inp, path)`` saves it as a PNG
(and beside it as SVG or PDF while :data:`VECTOR_FORMAT` is set: ``report --vector``) and returns
the statistics. The residual-means figure marks with a star the groups
:func:`significant_means` finds, the test report.md lists them by.
"""
from __future__ import annotations

import contextvars
import math

import numpy as np

from spintrack.filters.report import style as st
from spintrack.filters.report.inputs import ReportInputs

ARCSEC = 3600.0
FIGURE_DPI = st.DPI
VECTOR_FORMAT = contextvars.ContextVar("VECTOR_FORMAT", default=None)   # "svg" or "pdf": also written


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _title(inp, what: str) -> str:
    return st.title(inp, what)


MAX_COLOURED_SOURCES = 15
MAX_BAR_SOURCES = 20
OTHER_COLOUR = (0.35, 0.35, 0.35)


def source_colours(names) -> dict:
    """A colour per source: the ``MAX_COLOURED_SOURCES`` most frequent in ``names`` (a list with
    repeats) get their own colour, :func:`spintrack.filters.report.style.star_colour` (a function of
    the source alone: the same in every figure and report), the rest :data:`OTHER_COLOUR` (drawn and
    labelled as "other sources")."""
    counts = {}
    for n in names:
        if n:
            counts[n] = counts.get(n, 0) + 1
    ranked = sorted(counts, key=lambda n: (-counts[n], n))
    return {n: (st.star_colour(n) if i < MAX_COLOURED_SOURCES else OTHER_COLOUR) for i, n in enumerate(ranked)}


def _groups(colours: dict):
    """``[(label, colour, [names])]``: coloured sources one by one, then the others together."""
    out = [(st.star_label(n), c, [n]) for n, c in colours.items() if c != OTHER_COLOUR]
    rest = [n for n, c in colours.items() if c == OTHER_COLOUR]
    if rest:
        out.append((f"{len(rest)} other sources", OTHER_COLOUR, rest))
    return out


def _member(names, members) -> np.ndarray:
    keep = set(members)
    return np.array([n in keep for n in names], dtype=bool)


def _save(fig, path, close=True):
    """The figure as a PNG of exactly its size x :data:`FIGURE_DPI` pixels (no tight cropping: the
    constrained layout keeps everything inside), quantised to 256 colours (a third of the bytes, no
    visible change in line art) with the resolution in its pHYs chunk."""
    import io

    from PIL import Image

    from spintrack.models.atomic import atomic_write

    buf = io.BytesIO()
    with st.house():
        fig.savefig(buf, format="png", dpi=FIGURE_DPI)
        vector = VECTOR_FORMAT.get()
        if vector:
            with atomic_write(path.with_suffix("." + vector), mode="wb") as handle:
                fig.savefig(handle, format=vector, dpi=FIGURE_DPI)
    if close:
        _plt().close(fig)
    buf.seek(0)
    with Image.open(buf) as img:
        small = img.convert("RGB").quantize(colors=256)
    with atomic_write(path, mode="wb") as handle:
        small.save(handle, format="PNG", optimize=True, dpi=(FIGURE_DPI, FIGURE_DPI))


def _drawn(build):
    """``plot_X(inp, path)`` from ``figure_X(inp) -> (fig, stats)``: build in the house style, save, return stats."""
    def plot(inp, path, keep=None):
        _plt()
        with st.house():
            fig, stats = build(inp)
        _save(fig, path, close=keep is None)
        if keep is not None:          # the caller closes it (tests inspect the saved Figure)
            keep[path.stem] = fig
        return stats

    plot.__name__ = build.__name__.replace("figure_", "plot_")
    plot.__doc__ = f"Draw :func:`{build.__name__}` into the PNG ``path``; returns its statistics (or None)."
    return plot


def figure_residuals(inp: ReportInputs):
    _plt()
    colours = source_colours(inp.pulse_source)
    fig, axes = st.new_figure(6.2, 3, 1, sharex=True)
    t_min = inp.t_s / 60.0
    band = 3.0 * inp.sigma_us
    lim = max(4.0 * inp.sigma_us, float(np.percentile(np.abs(inp.residual_us), 99.5)) * 1.1 if inp.t_s.size else 1.0)
    for j, ax in zip((1, 2, 3), axes):
        on = inp.slit == j
        ax.axhspan(-band, band, color="0.92", zorder=0, label=f"{st.PLUS_MINUS}3{st.SIGMA} = {st.pm(band)}")
        ax.axhline(band, color="0.4", lw=0.6, ls="--")
        ax.axhline(-band, color="0.4", lw=0.6, ls="--")
        ax.axhline(0.0, color="0.2", lw=0.5)
        for label, colour, members in _groups(colours):
            m = on & _member(inp.source, members) & ~inp.rejected
            if m.any():
                ax.plot(t_min[m], inp.residual_us[m], ".", ms=2.5, color=colour, label=label)
        rj = on & inp.rejected
        if rj.any():
            ax.plot(t_min[rj], np.clip(inp.residual_us[rj], -0.95 * lim, 0.95 * lim), "x", ms=3.5, mew=0.8, color="k",
                    label="rejected (clipped to the axis)")
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(f"slit {j}: O{st.MINUS}C ({st.US})")
    axes[-1].set_xlabel("time after epoch (min)")
    seen = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    fig.legend(list(seen.values()), list(seen), loc="outside right center", markerscale=2, frameon=False)
    fig.suptitle(_title(inp, "Transit-time residuals"))
    return fig, None


plot_residuals = _drawn(figure_residuals)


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


SIGNIFICANT_MIN_N = 5
SIGNIFICANT_K = 3.0


def significant_means(inp: ReportInputs) -> tuple:
    """``(tested, significant)``: the source/slit groups with at least :data:`SIGNIFICANT_MIN_N` used
    transits, and those of them whose mean lies beyond :data:`SIGNIFICANT_K` standard errors, most
    significant first. report.md lists these; the residual-means figure marks them."""
    tested = [r for r in residual_means(inp) if r["n"] >= SIGNIFICANT_MIN_N]
    big = sorted((r for r in tested if abs(r["mean_us"]) > SIGNIFICANT_K * r["standard_error_us"]),
                 key=lambda r: -abs(r["mean_us"]) / r["standard_error_us"])
    return tested, big


def figure_residual_means(inp: ReportInputs):
    _plt()
    rows = residual_means(inp)
    _, big = significant_means(inp)
    marked = {(r["source"], r["slit"]) for r in big}
    total = {}
    for r in rows:
        total[r["source"]] = total.get(r["source"], 0) + r["n"]
    ranked = sorted(total, key=lambda n: (-total[n], n))
    flagged = [n for n in ranked if any((n, j) in marked for j in (1, 2, 3))]
    names = (flagged + [n for n in ranked if n not in flagged])[:MAX_BAR_SOURCES]
    names = [n for n in ranked if n in set(names)]          # by number of transits, significant ones kept
    fig, ax = st.new_figure(4.2)
    width = 0.27
    slit_colour = {1: "#4477aa", 2: "#ee7733", 3: "#228833"}
    tops = []
    for j in (1, 2, 3):
        xs, ms, es = [], [], []
        for i, n in enumerate(names):
            r = [x for x in rows if x["source"] == n and x["slit"] == j]
            if r:
                xs.append(i + (j - 2) * width)
                ms.append(r[0]["mean_us"])
                es.append(r[0]["standard_error_us"])
                if (n, j) in marked:
                    tops.append((xs[-1], ms[-1], es[-1]))
        ax.bar(xs, ms, width, yerr=es, color=slit_colour[j], label=f"slit {j}", capsize=1.2,
               error_kw={"lw": 0.6, "capthick": 0.6})
    if tops:
        xs = [x for x, _, _ in tops]
        ys = [m + math.copysign(e, m) * 1.6 for _, m, e in tops]
        ax.plot(xs, ys, "*", color="k", ms=6,
                label=f"beyond {SIGNIFICANT_K:.0f} standard errors (as report.md)")
        for x, y in zip(xs, ys):
            ax.update_datalim([(x, y * 1.15)])
        ax.autoscale_view()
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels([st.star_label(n) for n in names], rotation=60, ha="right", fontsize=6.5)
    ax.set_xlim(-0.6, len(names) - 0.4)
    ax.set_ylabel(f"mean O{st.MINUS}C ({st.US}), {st.PLUS_MINUS}1 standard error")
    note = ""
    if len(ranked) > len(names):
        note = (f"the {len(names)} sources with most transits (and every significant one); "
                f"{len(ranked) - len(names)} others not shown")
    fig.legend(loc="outside lower center", ncol=4, frameon=False, title=note or None, title_fontsize=6.5)
    fig.suptitle(_title(inp, "Mean residual per source and slit"))
    return fig, None


plot_residual_means = _drawn(figure_residual_means)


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


def figure_pulse_map(inp: ReportInputs):
    """Folded pulse map; its statistics are counts (pulses, noise, triplet members, scans)."""
    from matplotlib.lines import Line2D

    _plt()
    s = spin_azimuth_deg(inp.solution, inp.pulse_t_s)
    az = np.mod(s, 360.0)
    rev = np.floor(s / 360.0).astype(np.int64)
    _, scan = np.unique(rev, return_inverse=True)
    labelled = np.array([bool(x) for x in inp.pulse_source])
    trip = triplet_members(scan, inp.pulse_source, inp.pulse_slit)
    colours = source_colours(inp.pulse_source)
    fig, (ah, ax) = st.new_figure(7.4, 2, 1, sharex=True, gridspec_kw={"height_ratios": [1, 3.2]})
    bins = np.linspace(0, 360, 721)
    ah.hist(az[~labelled], bins=bins, color=st.NOISE_COLOUR, label="noise / unlabelled")
    ah.hist(az[labelled], bins=bins, color="#4477aa", alpha=0.8, label="identified")
    ah.set_yscale("log")
    ah.set_ylabel(f"pulses per 0.5{st.DEGREE}")
    ax.plot(az[~labelled], scan[~labelled], ".", ms=1.2, color=st.NOISE_COLOUR, label="noise / unlabelled")
    for label, colour, members in _groups(colours):
        m = _member(inp.pulse_source, members)
        full, part = m & trip, m & ~trip
        if full.any():
            ax.plot(az[full], scan[full], "o", ms=1.8, mew=0, color=colour, label=label)
        if part.any():
            ax.plot(az[part], scan[part], "o", ms=1.8, mfc="none", mew=0.5, color=colour,
                    label=None if full.any() else label)
    # data-set boundaries, dotted at print size
    bounds = 0
    for sid in np.unique(inp.pulse_set)[1:]:
        first = scan[inp.pulse_set == sid].min()
        ax.axhline(first - 0.5, color="k", lw=0.7, ls=st.DOTTED)
        bounds += 1
    ax.set_xlim(0, 360)
    ax.set_ylim(scan.max() + 1 if scan.size else 1, -1)
    ax.xaxis.set_major_locator(__import__("matplotlib.ticker", fromlist=["MultipleLocator"]).MultipleLocator(45))
    st.integer_ticks(ax.yaxis)
    ax.set_xlabel(f"spin azimuth s(t) mod 360 ({st.DEGREE})")
    ax.set_ylabel("scan number")
    handles, labels = ax.get_legend_handles_labels()
    handles += [Line2D([], [], ls="none", marker="o", ms=3, color="0.2"),
                Line2D([], [], ls="none", marker="o", ms=3, mfc="none", mew=0.6, color="0.2")]
    labels += ["filled: full triplet (slits 1, 2, 3) in the scan", "open: single pulse or pair"]
    if bounds:
        handles.append(Line2D([], [], color="k", lw=0.7, ls=st.DOTTED))
        labels.append("data-set boundary")
    fig.legend(handles, labels, loc="outside right center", markerscale=1.6, frameon=False)
    fig.suptitle(_title(inp, "Folded pulse map"))
    return fig, {"pulses": int(az.size), "noise": int((~labelled).sum()), "triplet_members": int(trip.sum()),
                 "scans": int(scan.max() + 1) if scan.size else 0}


plot_pulse_map = _drawn(figure_pulse_map)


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
        p = entry["parameters"]
        pts.append({"label": f"set {entry['set']}", "xi1": p["xi1_deg"], "xi2": p["xi2_deg"], "cov": _xi_cov(entry)})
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
    """A 1-sigma ellipse of the 2x2 covariance ``cov_tp`` about ``xy``; returns its bounding box
    ``(lo, hi)`` (half-extents sqrt of the diagonal) so that the axes can be set to contain it."""
    from matplotlib.patches import Ellipse

    w, v = np.linalg.eigh(cov_tp)
    w = np.sqrt(np.maximum(w, 0.0))
    angle = math.degrees(math.atan2(v[1, 1], v[0, 1]))
    ax.add_patch(Ellipse(xy, 2 * w[1], 2 * w[0], angle=angle, fill=False, color=colour, **kw))
    half = np.sqrt(np.maximum(np.diag(cov_tp), 0.0))
    return np.asarray(xy, dtype=float) - half, np.asarray(xy, dtype=float) + half


def tangent_covariance(xi1, xi2, cov_xi_deg2, centre):
    """The 2x2 covariance (arcsec^2) in the tangent plane of a (xi1, xi2) covariance (deg^2)."""
    h = 1e-6
    J = np.zeros((2, 2))
    for k, (d1, d2) in enumerate(((h, 0.0), (0.0, h))):
        plus = tangent_plane_arcsec(_axis_xyz(xi1 + d1, xi2 + d2), centre)[0]
        minus = tangent_plane_arcsec(_axis_xyz(xi1 - d1, xi2 - d2), centre)[0]
        J[:, k] = (plus - minus) / (2 * h)
    return J @ cov_xi_deg2 @ J.T


ELLIPSE_FRACTIONS = (0.25, 0.5, 0.75, 1.0)


def _draw_filter_track(fig, ax, fs, centre):
    """The filter's posterior axis along the pass (``fs``: the re-run's series), coloured by time,
    with labelled 1-sigma ellipses at a quarter, half, three quarters and the end of the pass.
    Returns ``(lo, hi, outside)``: the box the view must contain (the last 80 % of the track and every
    ellipse) and the early updates left outside it (the start, from an inflated covariance, wanders far)."""
    tr = np.array([_axis_xyz(a, b) for a, b in fs["axis_xi_deg"]])
    txy = tangent_plane_arcsec(tr, centre)
    t_min = fs["t_s"] / 60.0
    sc = ax.scatter(txy[:, 0], txy[:, 1], c=t_min, s=1.5, cmap="viridis", zorder=1, linewidths=0)
    fig.colorbar(sc, ax=ax, shrink=0.8, label="forward filter posterior: time after epoch (min)")
    n = len(txy)
    late = txy[n // 5:]
    lo, hi = late.min(axis=0), late.max(axis=0)
    for k in sorted({min(n - 1, max(0, int(round(f * (n - 1))))) for f in ELLIPSE_FRACTIONS}):
        a, b = fs["axis_xi_deg"][k]
        colour = sc.cmap(sc.norm(t_min[k]))
        e_lo, e_hi = _ellipse(ax, txy[k], tangent_covariance(a, b, fs["axis_cov_deg2"][k], centre), colour, lw=0.8)
        lo, hi = np.minimum(lo, e_lo), np.maximum(hi, e_hi)
        ax.annotate(f"{t_min[k]:.1f} min", (e_hi[0], txy[k][1]), textcoords="offset points", xytext=(-2, 0),
                    ha="right", va="center", fontsize=6, color="0.1",      # inside the ellipse's box
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.75})
    outside = int(np.sum(np.any((txy < lo) | (txy > hi), axis=1)))
    return lo, hi, outside


def figure_sky_track(inp: ReportInputs):
    _plt()
    plt = _plt()
    doc = inp.solution
    pts = axis_points(doc) or axis_points({"sets": inp.per_set or []})   # computed by the report when absent
    p = doc["parameters"]
    whole = {"label": "all sets" if pts else "solution", "xi1": p["xi1_deg"], "xi2": p["xi2_deg"], "cov": _xi_cov(doc)}
    vecs = np.array([_axis_xyz(q["xi1"], q["xi2"]) for q in pts] or [_axis_xyz(whole["xi1"], whole["xi2"])])
    centre = vecs.mean(axis=0)
    centre /= np.linalg.norm(centre)
    fig, ax = st.new_figure(5.6)
    cmap = plt.get_cmap("plasma")
    xy = tangent_plane_arcsec(vecs, centre) if pts else np.zeros((0, 2))
    boxes = [(xy[k], xy[k]) for k in range(len(pts))]
    for k, q in enumerate(pts):
        col = cmap(0.75 * k / max(len(pts) - 1, 1))
        ax.plot(*xy[k], "o", color=col, ms=4, label="per-set axis (1" + st.SIGMA + ")" if k == 0 else None)
        if q["cov"] is not None:
            boxes.append(_ellipse(ax, xy[k], tangent_covariance(q["xi1"], q["xi2"], q["cov"], centre), col, lw=0.9))
        ax.annotate(q["label"], xy[k], textcoords="offset points", xytext=(4, 4), fontsize=6.5, color="0.15")
    if len(pts) > 1:
        ax.plot(xy[:, 0], xy[:, 1], "-", color="0.6", lw=0.6, zorder=0)
    fs = inp.filter_series or {}
    outside = 0
    has_track = "axis_xi_deg" in fs and len(fs["axis_xi_deg"])
    if has_track:
        lo, hi, outside = _draw_filter_track(fig, ax, fs, centre)
        boxes.append((lo, hi))
    w = tangent_plane_arcsec(_axis_xyz(whole["xi1"], whole["xi2"]), centre)[0]
    ax.plot(*w, "*", color="#cc3311", ms=9, label=f"{whole['label']} (1{st.SIGMA})" if whole["cov"] is not None
            else whole["label"])
    boxes.append((w, w))
    if whole["cov"] is not None:
        boxes.append(_ellipse(ax, w, tangent_covariance(whole["xi1"], whole["xi2"], whole["cov"], centre),
                              "#cc3311", lw=1.1))
    if inp.truth is not None:
        tp = inp.truth["parameters"]
        tt = tangent_plane_arcsec(_axis_xyz(tp["xi1_deg"], tp["xi2_deg"]), centre)[0]
        ax.plot(*tt, "+", color="k", ms=10, mew=1.3, label="truth")
        boxes.append((tt, tt))
    # the view contains every ellipse and marker (and the filter's track after its first 20 %)
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    span = max(float((hi - lo).max()), 2.0)
    mid = 0.5 * (lo + hi)
    half = 0.5 * span * 1.12
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal", adjustable="box")
    ra, dec = (float(v) for v in _ra_dec(centre))
    note = f"mean axis RA {ra:.4f}{st.DEGREE}, Dec {dec:.4f}{st.DEGREE}; ellipses 1{st.SIGMA}"
    if outside:
        note += f"; {outside} early filter updates outside the view"
    if pts and not doc.get("sets"):
        note += "\n(per-set axes: each data set solved alone by the report, the solution's free set)"
    if not pts and not has_track:
        note += "\n(no per-set solutions: run solve --per-set)"
    ax.set_xlabel("east of mean axis (arcsec)\n" + note)
    ax.set_ylabel("north of mean axis (arcsec)")
    ax.grid(alpha=0.3, lw=0.4)
    fig.legend(loc="outside lower center", ncol=4, frameon=False)
    fig.suptitle(_title(inp, "Spin-axis track on the sky"))
    return fig, {"sets": len(pts), "mean_ra_deg": ra, "mean_dec_deg": dec,
                 "spread_arcsec": float(np.sqrt(np.mean(np.sum(xy ** 2, axis=1)))) if len(pts) else None}


plot_sky_track = _drawn(figure_sky_track)


def _ra_dec(axis):
    from spintrack.models.frames import axis_to_ra_dec

    return axis_to_ra_dec(axis)


def running_mean(x, window: int):
    x = np.asarray(x, dtype=float)
    if x.size < window:
        return np.zeros(0)
    c = np.cumsum(np.concatenate([[0.0], x]))
    return (c[window:] - c[:-window]) / window


def figure_nis(inp: ReportInputs):
    from scipy.stats import chi2

    _plt()
    fs = inp.filter_series
    cons = inp.solution.get("consistency") or {}
    window = int(cons.get("nis_window", 100))
    has_nees = "nees" in fs
    fig, axes = st.new_figure(5.6 if has_nees else 3.6, 2 if has_nees else 1, 1, sharex=True, squeeze=False)
    ax = axes[0, 0]
    t_min = fs["t_s"] / 60.0
    ax.plot(t_min, fs["nis"], ".", ms=1.2, color=st.NOISE_COLOUR, label="NIS per update")
    rm = running_mean(fs["nis"], window)
    lo, hi = chi2.ppf([0.025, 0.975], window) / window
    inside = float(np.mean((rm >= lo) & (rm <= hi))) if rm.size else float("nan")
    if rm.size:
        ax.plot(t_min[window - 1:], rm, "-", color="#4477aa", lw=1.1, label=f"mean of {window}")
    ax.axhline(1.0, color="k", lw=0.5)
    ax.axhline(lo, color="#cc3311", ls="--", lw=0.8, label=f"95 % bounds of a {window}-mean")
    ax.axhline(hi, color="#cc3311", ls="--", lw=0.8)
    ax.axhline(chi2.ppf(0.999, 1), color="0.3", ls=st.DOTTED, lw=0.8, label="gate χ²(1) 99.9 %")
    ax.set_yscale("log")
    ax.set_ylim(1e-4, max(20.0, float(np.max(fs["nis"])) * 1.5 if fs["nis"].size else 20.0))
    ax.set_ylabel("NIS (1 dof)")
    out = {"nis_running_inside95": inside, "nis_mean": float(np.mean(fs["nis"])) if fs["nis"].size else None}
    if has_nees:
        a2 = axes[1, 0]
        n = fs["nees_dim"]
        a2.plot(t_min, fs["nees"], "-", color="#aa3377", lw=0.8, label=f"NEES ({n} states)")
        l2, h2 = chi2.ppf([0.025, 0.975], n)
        a2.axhline(n, color="k", lw=0.5)
        a2.axhline(l2, color="#ee7733", ls="--", lw=0.8, label=f"χ²({n}) 95 % bounds")
        a2.axhline(h2, color="#ee7733", ls="--", lw=0.8)
        a2.set_yscale("log")
        a2.set_ylabel("NEES")
        out["nees_inside95"] = float(np.mean((fs["nees"] >= l2) & (fs["nees"] <= h2)))
        out["nees_mean"] = float(np.mean(fs["nees"]))
    axes[-1, 0].set_xlabel("time after epoch (min)")
    handles, labels = [], []
    for a in axes[:, 0]:
        h, lab = a.get_legend_handles_labels()
        handles += h
        labels += lab
    fig.legend(handles, labels, loc="outside lower center", ncol=3, frameon=False, markerscale=3)
    what = "NIS" + (" and NEES against the truth" if has_nees else "")
    fig.suptitle(f"Consistency of the {st.filter_shown(inp.method)}: {what}\n"
                 f"{st.pass_words(inp.metadata, inp.tape_name, inp.epoch)}")
    return fig, out


plot_nis = _drawn(figure_nis)


def figure_whiteness(inp: ReportInputs):
    from spintrack.filters.estimation.consistency import whiteness

    _plt()
    fs = inp.filter_series
    lags = int(((inp.solution.get("consistency") or {}).get("whiteness") or {}).get("ljung_box_lags") or 20)
    w = whiteness(fs["innovation_us"] / np.sqrt(fs["S_us2"]), lags=lags)
    rho = np.asarray(w["autocorrelation"])
    band = w["autocorrelation_band95"]
    fig, ax = st.new_figure(3.4)
    lags = np.arange(1, rho.size + 1)
    ax.axhspan(-band, band, color="0.9", zorder=0)
    ax.vlines(lags, 0, rho, color="#4477aa", lw=1.6)
    ax.plot(lags, rho, "o", color="#4477aa", ms=2.5, label="autocorrelation")
    ax.axhline(band, color="#cc3311", ls="--", lw=0.8, label=f"95 % band {st.PLUS_MINUS}{band:.3f}")
    ax.axhline(-band, color="#cc3311", ls="--", lw=0.8)
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("lag (updates)")
    st.integer_ticks(ax.xaxis)
    ax.set_xlim(0.3, rho.size + 0.7)
    ax.set_ylabel("autocorrelation")
    lim = max(0.1, 2.5 * band, 1.2 * np.abs(rho).max())
    ax.set_ylim(-lim, lim)
    ax.set_title(f"Ljung-Box Q = {w['ljung_box_q']:.1f} over {w['ljung_box_lags']} lags, "
                 f"p = {w['ljung_box_p']:.3f}", fontsize=7.5)
    fig.legend(loc="outside lower center", ncol=2, frameon=False)
    fig.suptitle(f"Normalised innovation autocorrelation of the {st.filter_shown(inp.method)}\n"
                 f"{st.pass_words(inp.metadata, inp.tape_name, inp.epoch)}")
    return fig, w


plot_whiteness = _drawn(figure_whiteness)
