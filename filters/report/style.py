"""The house style of the report's figures (issue 18): one size, resolution and font set for every
PNG ``spintrack report`` draws, and the names, colours, titles and units they share.

* size: :data:`WIDTH_IN` (6.5 in, the text width of an A4 page with 2.5 cm margins) by the height
  each figure asks for, at :data:`DPI` (200): a figure prints at 100 % on the page, 1300 pixels wide;
  laid out with matplotlib's constrained layout so that nothing (legend, colour bar, labels) falls
  outside the canvas (``tests/test_report_figures.py`` checks the tight bounding box);
* fonts: DejaVu Sans (matplotlib's own, with µ, ±, σ and °), 8 pt text, 9 pt titles;
* :func:`star_label`: ``"Sirius (HIP 32349)"`` from ``data/catalog/star_names.csv``
  (:func:`spintrack.models.catalog.star_name`), ``"HIP 12345"`` for a star without a proper name;
* :func:`star_colour`: a colour that is a function of the source alone (the HIP number for a star:
  the named stars in the file's order, the others by a hash), so a star has the same colour in every
  figure of every report, whatever else is in it;
* :func:`title`: the figure's subject, then the spacecraft, the pass (the tape's scenario, else the
  tape's name), the epoch's date and day of year, and the method in words;
* :func:`filter_shown`: which filter a consistency figure shows (the report re-runs the forward
  filter: an ``ekf+rts`` solution's NIS is that of its forward EKF pass);
* :data:`MICRO`, :data:`PLUS_MINUS`, :data:`SIGMA`, :data:`DEGREE`: the units written out;
  :data:`DOTTED`: a line style that stays dotted at print size.
"""
from __future__ import annotations

import contextlib
import re
import zlib
from datetime import datetime

WIDTH_IN = 6.5
DPI = 200
MICRO = "\u00b5"
US = MICRO + "s"
PLUS_MINUS = "\u00b1"
SIGMA = "\u03c3"
DEGREE = "\u00b0"
MINUS = "\u2212"
DOTTED = (0, (1, 2.5))          # dots 1 line width long, 2.5 apart: dotted at 200 dpi
NOISE_COLOUR = (0.62, 0.62, 0.62)

RC = {
    "font.family": "DejaVu Sans",
    "font.size": 8,
    "axes.titlesize": 9,
    "axes.labelsize": 8,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "legend.fontsize": 7,
    "figure.titlesize": 9,
    "axes.linewidth": 0.6,
    "lines.linewidth": 1.0,
    "savefig.dpi": DPI,
    "figure.dpi": DPI,
    "axes.unicode_minus": True,
}

_HIP = re.compile(r"^\s*HIP\s*(\d+)\s*$", re.IGNORECASE)


def hip_number(source) -> int | None:
    """The Hipparcos number of a source (an int, ``"HIP 32349"`` or ``"32349"``), or None (a planet)."""
    if source is None:
        return None
    if isinstance(source, (int,)) and not isinstance(source, bool):
        return int(source)
    m = _HIP.match(str(source)) or re.match(r"^\s*(\d+)\s*$", str(source))
    return int(m.group(1)) if m else None


def star_label(source) -> str:
    """``"Sirius (HIP 32349)"`` for a named star, ``"HIP 12345"`` for another, other sources as given."""
    from spintrack.models.catalog import star_name

    hip = hip_number(source)
    if hip is None:
        return str(source)
    name = star_name(hip)
    return f"{name} (HIP {hip})" if name else f"HIP {hip}"


PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#17becf", "#8c564b", "#e377c2",
           "#bcbd22", "#000075", "#800000", "#008080", "#f032e6", "#808000", "#e6b400", "#42a5f5")
"""Sixteen colours that are told apart on white at print size, none grey (grey is noise)."""


def _named_order() -> dict:
    from spintrack.models.catalog import _star_names

    return {hip: i for i, hip in enumerate(_star_names()[0])}


def star_colour(source) -> tuple:
    """An RGB colour that depends on the source alone, never on what else a figure holds: a star of
    ``data/catalog/star_names.csv`` takes :data:`PALETTE` in the file's order (its first eleven, the
    SCNS stars of the seed, get eleven different colours), any other star the palette entry of a
    multiplicative hash of its HIP number (Knuth's 2654435761), a source without a HIP number
    (a planet) that of the CRC-32 of its name."""
    from matplotlib.colors import to_rgb

    hip = hip_number(source)
    order = _named_order()
    if hip is not None and hip in order:
        index = order[hip]
    else:
        key = hip if hip is not None else zlib.crc32(str(source).encode("utf-8"))
        index = ((key * 2654435761) % 2 ** 32) >> 28
    return tuple(float(c) for c in to_rgb(PALETTE[index % len(PALETTE)]))


def method_words(method: str) -> str:
    """``"ekf+rts"`` -> ``"EKF + RTS smoother"``, ``"batch"`` -> ``"batch least squares"``."""
    parts = str(method).split("+")
    words = {"batch": "batch least squares", "ekf": "EKF", "ukf": "UKF", "rts": "RTS smoother"}
    return " + ".join(words.get(p, p) for p in parts)


def filter_shown(method: str) -> str:
    """The filter a re-run consistency figure shows: the forward pass of the solution's filter."""
    kind = str(method).split("+")[0].upper()
    return f"forward {kind} pass" + (" (before smoothing)" if "+" in str(method) else "")


def pass_words(metadata: dict | None, tape_name: str, epoch: str) -> str:
    """The spacecraft, the pass and the epoch's date: ``"ATS-3, ats3-day269, 25 Sep 1968 (day 269) 02:55 UTC"``."""
    md = metadata or {}
    craft = md.get("spacecraft")
    what = md.get("scenario") or tape_name
    try:
        t = datetime.fromisoformat(str(epoch).replace("Z", "+00:00"))
        when = f"{t.day} {t:%b %Y} (day {t.timetuple().tm_yday}) {t:%H:%M} UTC"
    except ValueError:
        when = str(epoch)
    return ", ".join(x for x in (craft, what, when) if x)


def title(inp, what: str) -> str:
    """A figure's suptitle: its subject, then the spacecraft, pass, date and the method in words."""
    md = getattr(inp, "metadata", None)
    return f"{what}\n{pass_words(md, inp.tape_name, inp.epoch)} \u00b7 {method_words(inp.method)}"


def pm(value: float, fmt: str = ".0f", unit: str = US) -> str:
    """``"±612 µs"``."""
    return f"{PLUS_MINUS}{value:{fmt}} {unit}".rstrip()


@contextlib.contextmanager
def house():
    """The house rcParams (for building and saving a figure)."""
    import matplotlib

    with matplotlib.rc_context(RC):
        yield


def new_figure(height_in: float, nrows: int = 1, ncols: int = 1, **kw):
    """A figure :data:`WIDTH_IN` x ``height_in`` inches at :data:`DPI` with constrained layout (call
    inside :func:`house`); returns ``(fig, axes)`` as ``plt.subplots``."""
    import matplotlib.pyplot as plt

    return plt.subplots(nrows, ncols, figsize=(WIDTH_IN, height_in), dpi=DPI, layout="constrained", **kw)


def integer_ticks(axis) -> None:
    """Integer tick positions only (lags, scan numbers)."""
    from matplotlib.ticker import MaxNLocator

    axis.set_major_locator(MaxNLocator(integer=True))
