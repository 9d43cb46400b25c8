"""The report's figures are fit for a report (issue 18): every PNG ``spintrack report`` writes has
exactly its figure's size x dpi pixels and at least 200 dpi (read back with PIL, not the writer); no
artist of any figure falls outside the canvas (the figure's tight bounding box lies inside it), no
legend lies on an axes, and the sky track's ellipses lie inside their axes; a star has the same colour
in two reports whose star sets differ (so its rank among the sources differs); the residual-means
figure marks exactly the groups report.md calls significant, and a 60 µs shift of every Sirius pulse
(the report's Sirius shift, Chapter 4) marks Sirius's three slits.

One seeded Day 269 case with two data sets (the fixture of ``tests/test_report.py``), solved in batch
with per-set solutions; the filter figures are drawn from a seeded synthetic filter series (NIS
chi-square(1) draws, white innovations, a posterior axis shrinking towards the solution) so that no
filter run is needed.
"""
import dataclasses
import re

import numpy as np
import pytest

from spintrack.filters.cli.command import main
from spintrack.filters.io.solution import write_solution
from spintrack.filters.report import figures as rf
from spintrack.filters.report import inputs as ri
from spintrack.filters.report import style
from spintrack.filters.report import summary as rs
from tests.test_report import SIRIUS, _solve, pass2  # noqa: F401  (pass2: the shared seeded fixture)

BUILDERS = {"residuals": rf.figure_residuals, "residual_means": rf.figure_residual_means,
            "pulse_map": rf.figure_pulse_map, "sky_track": rf.figure_sky_track,
            "nis": rf.figure_nis, "whiteness": rf.figure_whiteness}


def _synthetic_filter_series(inp, seed=18):
    """A filter series over the transit times: NIS ~ chi2(1), white unit innovations, the posterior
    axis converging on the solution's with a covariance shrinking from (20 arcsec)^2 to (2 arcsec)^2."""
    rng = np.random.default_rng(seed)
    t = np.sort(np.asarray(inp.t_s, dtype=float))
    n = t.size
    p = inp.solution["parameters"]
    frac = np.linspace(0.0, 1.0, n)
    sig_deg = (20.0 * (1 - frac) + 2.0 * frac) / 3600.0
    walk = np.cumsum(rng.normal(size=(n, 2)), axis=0) / np.sqrt(n) * sig_deg[:, None]
    axis = np.column_stack([p["xi1_deg"] + walk[:, 0], p["xi2_deg"] + walk[:, 1]])
    cov = np.array([np.diag([s * s, (0.7 * s) ** 2]) for s in sig_deg])
    e = rng.normal(size=n)
    return {"t_s": t, "nis": e ** 2, "innovation_us": 30.0 * e, "S_us2": np.full(n, 900.0),
            "axis_xi_deg": axis, "axis_cov_deg2": cov}


@pytest.fixture(scope="module")
def reports(pass2):  # noqa: F811
    """The batch report and a filter report (``ekf+rts``, synthetic series) with their saved Figures."""
    d, scenario, sim, tape, cfg = pass2
    doc = _solve(tape, sim, cfg, per_set=True)
    inp = ri.gather(doc, tape, cfg, "tape.csv", truth_path=str(d / "truth.json"))
    finp = dataclasses.replace(inp, method="ekf+rts", filter_series=_synthetic_filter_series(inp))
    out = {"pass2": pass2}
    rf._plt()
    for which, x in (("batch", inp), ("filter", finp)):
        figs = {}
        rs.build_report(x, d / f"fig_plots_{which}", keep_figures=figs)
        out[which] = (x, d / f"fig_plots_{which}", figs)
    yield out
    for which in ("batch", "filter"):
        for fig in out[which][2].values():
            rf._plt().close(fig)


def _built(builder, inp):
    rf._plt()
    with style.house():
        fig, _ = builder(inp)
        fig.canvas.draw()
    return fig


def _close(fig):
    rf._plt().close(fig)


@pytest.mark.parametrize("which", ["batch", "filter"])
def test_every_png_is_size_times_dpi(reports, which):
    from PIL import Image

    inp, out, figs = reports[which]
    pngs = sorted(out.glob("*.png"))
    expect = {"residuals", "residual_means", "pulse_map", "sky_track"} | ({"nis", "whiteness"} if which == "filter" else set())
    assert {p.stem for p in pngs} == expect == set(figs)
    for png in pngs:
        w_in, h_in = figs[png.stem].get_size_inches()
        with Image.open(png) as img:
            size, dpi = img.size, img.info.get("dpi")
        # issue 18: >= 200 dpi (pHYs holds whole pixels per metre: 7874 /m reads back as 199.9996 dpi)
        assert dpi is not None and min(dpi) >= 199.99, f"{png.name}: dpi {dpi}"
        assert size == (round(w_in * dpi[0]), round(h_in * dpi[1])), f"{png.name}: {size} px, {w_in}x{h_in} in at {dpi}"
        assert w_in == pytest.approx(style.WIDTH_IN), f"{png.name}: {w_in} in wide"


@pytest.mark.parametrize("which", ["batch", "filter"])
def test_nothing_clipped_and_legends_off_the_data(reports, which):
    inp, out, figs = reports[which]
    for name, fig in figs.items():
        with style.house():
            fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        tight, canvas = fig.get_tightbbox(renderer), fig.bbox_inches
        assert tight.x0 >= canvas.x0 - 1e-6 and tight.y0 >= canvas.y0 - 1e-6 and \
            tight.x1 <= canvas.x1 + 1e-6 and tight.y1 <= canvas.y1 + 1e-6, f"{name}: {tight} outside {canvas}"
        axes = [a for a in fig.axes if a.get_label() != "<colorbar>"]
        legends = list(fig.legends) + [a.get_legend() for a in axes if a.get_legend() is not None]
        assert legends, f"{name}: no legend"
        for leg in legends:
            lb = leg.get_window_extent(renderer)
            for a in axes:
                assert not lb.overlaps(a.get_window_extent(renderer)), f"{name}: legend over an axes"
        if name == "sky_track":
            from matplotlib.patches import Ellipse

            ax = axes[0]
            box = ax.get_window_extent(renderer)
            ellipses = [p for p in ax.patches if isinstance(p, Ellipse)]
            # per-set (2) + the whole solution + the filter's four instants
            assert len(ellipses) == (7 if which == "filter" else 3), len(ellipses)
            for e in ellipses:
                eb = e.get_window_extent(renderer)
                assert box.x0 - 0.5 <= eb.x0 and eb.x1 <= box.x1 + 0.5 and box.y0 - 0.5 <= eb.y0 and \
                    eb.y1 <= box.y1 + 0.5, f"ellipse {eb} clipped by {box}"
            labels = [t.get_text() for t in ax.texts]
            assert {"set 1", "set 2"} <= set(labels), labels
            if which == "filter":
                assert sum(bool(re.fullmatch(r"[\d.]+ min", t)) for t in labels) == 4, labels
        if name == "whiteness":
            ticks = fig.axes[0].get_xticks()
            assert np.allclose(ticks, np.round(ticks)), ticks
        if name in ("nis", "whiteness"):
            assert "forward EKF pass" in fig._suptitle.get_text(), fig._suptitle.get_text()
        if name != "nis" and name != "whiteness":
            title = fig._suptitle.get_text()
            assert "ATS-3" in title and "ats3-day269" in title and "day 269" in title, title


def _line_colours(fig):
    """label -> RGB of every labelled Line2D of the figure's axes."""
    from matplotlib.colors import to_rgb

    out = {}
    for a in fig.axes:
        for ln in a.get_lines():
            lab = ln.get_label()
            if not lab.startswith("_"):
                out.setdefault(lab, to_rgb(ln.get_color()))
    return out


def test_star_colour_same_in_two_reports_with_different_stars(reports):
    """Report A: every star. Report B: the seven most frequent stars other than Sirius unlabelled, so
    Sirius's rank among the sources changes (under the old rank colouring it changed colour). The RGB of
    Sirius's points is the same in both pulse maps and in the residuals figure; so for every star shown
    in both."""
    inp = reports["batch"][0]
    counts = {}
    for s in inp.pulse_source:
        if s:
            counts[s] = counts.get(s, 0) + 1
    ranked = sorted(counts, key=lambda n: (-counts[n], n))
    drop = set([n for n in ranked if n != SIRIUS][:7])
    inp_b = dataclasses.replace(inp, pulse_source=[None if s in drop else s for s in inp.pulse_source])
    rank_a = ranked.index(SIRIUS)
    rank_b = [n for n in ranked if n not in drop].index(SIRIUS)
    assert rank_a != rank_b
    figs = reports["batch"][2]
    fig_b = _built(rf.figure_pulse_map, inp_b)
    colours = [_line_colours(figs["pulse_map"]), _line_colours(fig_b), _line_colours(figs["residuals"])]
    _close(fig_b)
    label = style.star_label(SIRIUS)
    assert label == "Sirius (HIP 32349)"
    a, b, r = (c[label] for c in colours)
    assert a == b == r, (a, b, r)
    common = [k for k in colours[0] if k in colours[1] and "HIP" in k]
    assert len(common) >= 5, common
    for k in common:
        assert colours[0][k] == colours[1][k], k
    # a function of the HIP number alone: the same for "HIP 32349", 32349 and "32349"
    assert style.star_colour("HIP 32349") == style.star_colour(32349) == style.star_colour("32349") == a
    # the SCNS stars of star_names.csv (the first eleven rows) have eleven different colours
    from spintrack.models.catalog import _star_names

    first = list(_star_names()[0])[:11]
    assert len({style.star_colour(h) for h in first}) == 11


def _marked(fig):
    """The x positions of the significance marks and the bar centres by (tick label, slit)."""
    ax = fig.axes[0]
    marks = [ln for ln in ax.get_lines() if ln.get_label().startswith("beyond")]
    xs = sorted(float(x) for x in marks[0].get_xdata()) if marks else []
    ticks = [t.get_text() for t in ax.get_xticklabels()]
    return xs, ticks


def test_residual_means_marks_the_groups_report_md_names(reports):
    d, scenario, sim, tape, cfg = reports["pass2"]
    shifted = dataclasses.replace(tape, t=tape.t + np.where(np.array([s == SIRIUS for s in sim.source]), 60e-6, 0.0))
    doc = _solve(shifted, sim, cfg, reject_k=None)
    inp = ri.gather(doc, shifted, cfg, "shifted", truth_path=str(d / "truth.json"))
    text = rs.summary_markdown(inp, {}, {})
    line = [ln for ln in text.splitlines() if ln.startswith("- mean residuals beyond")][0]
    named = re.findall(r"(HIP \d+|\w+) slit (\d) ([+-][\d.]+) \u00b1 ", line)
    assert ("HIP 32349", "1") in [(s, j) for s, j, _ in named], line
    fig = _built(rf.figure_residual_means, inp)
    xs, ticks = _marked(fig)
    _close(fig)
    width = 0.27
    assert all(style.star_label(s) in ticks for s, _, _ in named), (named, ticks)   # significant ones are shown
    expect = sorted(ticks.index(style.star_label(s)) + (int(j) - 2) * width for s, j, _ in named)
    if len(named) < 10:           # report.md lists at most ten: then exactly those are marked
        assert len(xs) == len(expect) and np.allclose(xs, expect), (xs, expect)
    else:
        assert all(any(abs(x - e) < 1e-9 for x in xs) for e in expect), (xs, expect)
    sirius = ticks.index("Sirius (HIP 32349)")
    for j in (1, 2, 3):
        assert any(abs(x - (sirius + (j - 2) * width)) < 1e-9 for x in xs), (j, xs)


def test_batch_sky_track_solves_the_sets_when_the_file_has_none_and_marks_the_truth(reports):
    """A solution without per-set solutions (``solve`` without ``--per-set``, as the demo writes it):
    the report solves each data set alone, and gets the axes ``solve --per-set`` gets (the fixture's
    per-set document, computed by the test's own call); every set's axis lies within 4 sigma of the
    simulation truth; the figure draws each set's ellipse inside the axes and the truth marker."""
    from matplotlib.patches import Ellipse

    d, scenario, sim, tape, cfg = reports["pass2"]
    with_sets = reports["batch"][0].solution
    doc = _solve(tape, sim, cfg, per_set=False)
    assert "sets" not in doc
    inp = ri.gather(doc, tape, cfg, "tape.csv", truth_path=str(d / "truth.json"))
    assert inp.per_set is not None and [e["set"] for e in inp.per_set] == [e["set"] for e in with_sets["sets"]]
    truth = sim.truth["parameters"]
    for mine, ref in zip(inp.per_set, with_sets["sets"]):
        for k in ("xi1_deg", "xi2_deg"):
            assert abs(mine["parameters"][k] - ref["parameters"][k]) < 1e-8, (mine["set"], k)
            assert abs(mine["parameters"][k] - truth[k]) < 4 * mine["sigma"][k], (mine["set"], k)
    fig = _built(rf.figure_sky_track, inp)
    try:
        renderer = fig.canvas.get_renderer()
        ax = fig.axes[0]
        box = ax.get_window_extent(renderer)
        ellipses = [p for p in ax.patches if isinstance(p, Ellipse)]
        assert len(ellipses) == len(inp.per_set) + 1
        for e in ellipses:
            eb = e.get_window_extent(renderer)
            assert box.x0 - 0.5 <= eb.x0 and eb.x1 <= box.x1 + 0.5 and box.y0 - 0.5 <= eb.y0 and eb.y1 <= box.y1 + 0.5
        assert "truth" in _line_colours(fig)
        assert "solved alone by the report" in ax.get_xlabel()
        assert {"set 1", "set 2"} <= {t.get_text() for t in ax.texts}
    finally:
        _close(fig)


def test_pulse_map_boundary_is_dotted_on_the_png_and_the_legend_separates_identity_from_code(reports):
    """The pulse map's data-set boundary of the two-set pass: one horizontal line at the first scan
    of set 2 less half a scan, the scan counted here from the truth's spin azimuth (s0 + sdot t +
    sddot t^2/2, revolutions of set 1's pulses); in the saved PNG (read with PIL) that pixel row is
    broken into many short dark runs (dotted at print size, a solid line is one run); the legend
    names the stars once each and the filled/open triplet code in entries of its own."""
    from PIL import Image

    inp, out, figs = reports["batch"]
    d, scenario, sim, tape, cfg = reports["pass2"]
    fig = figs["pulse_map"]
    ax = fig.axes[1]
    tp = sim.truth["parameters"]
    t = np.asarray(inp.pulse_t_s)
    s = tp["s0_deg"] + tp["sdot_deg_s"] * t + 0.5 * tp["sddot_deg_s2"] * t ** 2
    rev = np.floor(s / 360.0)
    y_expected = len(np.unique(rev[inp.pulse_set == 1])) - 0.5
    hlines = [ln for ln in ax.get_lines() if list(ln.get_xdata()) == [0, 1]]     # axhline: axes x from 0 to 1
    assert [float(ln.get_ydata()[0]) for ln in hlines] == [y_expected]
    with style.house():
        fig.canvas.draw()
    with Image.open(out / "pulse_map.png") as img:
        grey = np.asarray(img.convert("L"), dtype=float)
    x0, y_disp = ax.transData.transform((0.0, y_expected))
    x1, _ = ax.transData.transform((360.0, y_expected))
    row = int(round(grey.shape[0] - y_disp))
    best = 0
    for r in (row - 1, row, row + 1):       # the line's centre pixel row
        dark = grey[r, int(x0) + 3:int(x1) - 3] < 128
        runs = np.diff(np.concatenate([[0], dark.astype(int), [0]]))
        starts, ends = np.flatnonzero(runs == 1), np.flatnonzero(runs == -1)
        if len(starts) > best:
            best, lengths = len(starts), ends - starts
    assert best > 100 and np.median(lengths) <= 4, (best, np.median(lengths))
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    stars = [lab for lab in labels if "HIP" in lab]
    assert len(stars) == len(set(stars)) and stars
    assert not any("triplet" in lab or "pair" in lab for lab in stars)
    assert "filled: full triplet (slits 1, 2, 3) in the scan" in labels and "open: single pulse or pair" in labels
    assert "data-set boundary" in labels
