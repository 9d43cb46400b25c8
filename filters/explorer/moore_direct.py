"""Direct geometric solution for the spin axis from one rotation (Moore 1960, Appendix III).

Data of one rotation (Fig. 3): the solar transit time t1 and the Sun's
angle there (from the spike amplitude), and the two horizon crossings of
the earth pulse, whose middle is the earth transit t2 and whose duration
2 sigma (as a spin angle) gives the Earth centre's distance from the spin
plane. With p the angular momentum, s the Sun and e the Earth's centre (S1
unit vectors at t1 and t2)::

    p . s = +-a,   a = (1 - (s . o1)^2)^(1/2)            s . o1 from the amplitude
    p . e = +-b,   b = (1 - (cos(rho + alpha) / cos sigma)^2)^(1/2)   (Appendix II, VIII)
    p . d = +-c,   d = s x e / |s x e|
    c^2 = 1 - (a^2 + b^2 - 2 (p.s)(p.e) (s . e)) / (1 - (s . e)^2)

(Appendix II prints ``cos delta = (1 - (r0/(r0+H))^2)^(1/2) / cos sigma``,
the field centre on the limb; with the 10 deg field the edge is at rho +
alpha, alpha = 5 deg, see :mod:`spintrack.models.sensors.earth_sensor`; alpha = 0 is
Moore's. The printed denominator of c^2 is ``(s . e)^2``: an OCR/print slip,
the projection of p on the (s, e) plane has squared norm (a^2 + b^2 - 2abk) /
(1 - k^2), k = s . e, derived again here. And c^2 depends on the sign of
(p.s)(p.e), so the eight solutions are (+-a, +-b) with +-c computed for
that pair of signs, not one c for all eight as printed.)

The matrix M = (s; e; d) is inverted once and the eight sign combinations
give p = M^-1 (+-a, +-b, +-c): four axes and their opposites.

Selection (Appendix II, VII-VIII): the datum is the separation of
the transits, f = o1 . o2 = cos(omega (t2 - t1)); with the sense of rotation
(p is the right-handed spin axis, so the Earth's azimuth about p minus the
Sun's is omega (t2 - t1) mod 360, not 360 minus it) it distinguishes p from
-p. The candidate whose predicted separation is nearest the measured one is
chosen; if a distinct candidate (more than ``distinct_deg`` away) predicts it
within ``ambiguity_deg`` as well, the case is reported degenerate, as are
s nearly parallel to e (M singular) and c^2 < 0 beyond the noise. One
rotation always leaves two axes (p and minus its reflection in the (s, e)
plane give the same a, b and separation); a second rotation with the Earth
elsewhere separates them (Appendix II VIII's second method,
:func:`solve_rotations`).

Steps 6-8: f with b gives a' (law of cosines in the triangle s, e, p:
``s . e = (p . s)(p . e) + (o1 . s)(o2 . e)(o1 . o2)``), f with a gives b';
each replaces its datum for the chosen signs, and the three determinations
are averaged; their scatter is the accuracy. (The printed a' formula uses c
where f is meant: ``a' = [k b +- (k^2 b^2 - (b^2 + q^2)(k^2 - q^2))^(1/2)] /
(b^2 + q^2)`` with q^2 = f^2 (1 - b^2).)
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import product

import numpy as np

from spintrack.models.frames import angular_separation_deg


@dataclass
class RotationData:
    """The measurements of one rotation and the ephemeris at their times.

    ``sun_cos``: cos(angle to the Sun at transit), from the amplitude through
    the calibration (:func:`spintrack.models.sensors.sun_sensor.cos_from_amplitude`).
    ``sun_unit`` at ``t_sun``, ``earth_unit`` and ``earth_rho_deg`` (apparent
    radius) at the earth transit (mid-pulse). ``field_radius_deg``: the
    earth sensor's effective field radius (0 for Moore's formula).
    """

    t_sun: float
    sun_cos: float
    t_earth_in: float
    t_earth_out: float
    spin_rate_deg_s: float
    sun_unit: np.ndarray
    earth_unit: np.ndarray
    earth_rho_deg: float
    field_radius_deg: float = 5.0

    @property
    def t_earth(self) -> float:
        return 0.5 * (self.t_earth_in + self.t_earth_out)

    @property
    def separation_deg(self) -> float:
        """omega (t2 - t1) mod 360: the spin angle from the sun to the earth transit."""
        return (self.spin_rate_deg_s * (self.t_earth - self.t_sun)) % 360.0

    @property
    def half_duration_deg(self) -> float:
        return 0.5 * abs(self.spin_rate_deg_s) * (self.t_earth_out - self.t_earth_in)


@dataclass
class DirectSolution:
    axis: np.ndarray                      # final p (average of the three determinations)
    candidates: np.ndarray                # (8, 3) for signs in `signs`
    signs: list                           # (sign a, sign b, sign c) per candidate
    separation_residual_deg: np.ndarray   # predicted minus measured separation, per candidate
    chosen: int
    determinations: np.ndarray            # (k, 3): from (a, b), (a', b), (a, b')
    scatter_deg: float                    # RMS angle of the determinations from their mean
    margin_deg: float                     # |residual| of the best distinct rival
    degenerate: bool
    reasons: list = field(default_factory=list)
    a: float = np.nan
    b: float = np.nan
    c2: float = np.nan                    # c^2 for the chosen signs


def earth_elevation_sine(rho_deg, field_radius_deg, half_duration_deg):
    """b = |p . e| from the pulse's half duration sigma (Appendix II, VIII):
    cos(rho + alpha) = cos(delta) cos(sigma) at each horizon edge (right
    spherical triangle), b = sin(delta)."""
    cos_delta = np.cos(np.radians(rho_deg + field_radius_deg)) / np.cos(np.radians(half_duration_deg))
    return np.sqrt(np.clip(1.0 - cos_delta**2, 0.0, 1.0)), cos_delta


def c_squared(a, b, k):
    """c^2 = 1 - (a^2 + b^2 - 2 a b k) / (1 - k^2) (Appendix III, denominator corrected)."""
    return 1.0 - (a * a + b * b - 2.0 * a * b * k) / (1.0 - k * k)


def axis_from_dots(M_inv, a, b, c):
    """p = M^-1 (a, b, c), normalised (the solution is a unit vector when c^2 >= 0)."""
    p = M_inv @ np.array([a, b, c])
    return p / np.linalg.norm(p)


def _cross3(a, b):
    """a x b of two 3-vectors (np.cross's axis bookkeeping costs more than the product)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def separation_about_deg(p, s, e):
    """Azimuth of e minus azimuth of s about p (right-handed), in [0, 360)."""
    p = np.asarray(p, dtype=float) / np.linalg.norm(p)
    ref = np.array([1.0, 0.0, 0.0]) if abs(p[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _cross3(p, ref)
    u /= np.linalg.norm(u)
    v = _cross3(p, u)
    az = lambda x: np.degrees(np.arctan2(x @ v, x @ u))  # noqa: E731
    return (az(e) - az(s)) % 360.0


def other_dot_from_f(b, f, k):
    """Both roots x of k = x b + (1 - x^2)^(1/2) (1 - b^2)^(1/2) f (law of cosines),
    keeping those that satisfy the unsquared equation (sign of k - x b = sign f)."""
    q2 = f * f * (1.0 - b * b)
    A = b * b + q2
    disc = k * k * b * b - A * (k * k - q2)
    if A <= 0 or disc < 0:
        return []
    roots = [(k * b + sg * np.sqrt(disc)) / A for sg in (1.0, -1.0)]
    out = []
    for x in roots:
        if abs(x) > 1.0:
            continue
        lhs = k - x * b
        rhs = np.sqrt(max(1.0 - x * x, 0.0)) * np.sqrt(max(1.0 - b * b, 0.0)) * f
        if abs(lhs - rhs) <= 1e-9 + 1e-6 * abs(rhs):
            out.append(float(x))
    return out


def _candidates(data: RotationData, min_sun_earth_deg: float):
    """Steps 1-4: the eight solutions and their predicted transit separations."""
    s = np.asarray(data.sun_unit, dtype=float)
    e = np.asarray(data.earth_unit, dtype=float)
    s, e = s / np.linalg.norm(s), e / np.linalg.norm(e)
    reasons = []
    k = float(s @ e)
    sep_se = float(angular_separation_deg(s, e))
    if min(sep_se, 180.0 - sep_se) < min_sun_earth_deg:
        reasons.append(f"Sun and Earth {sep_se:.2f} deg apart: s x e too small, M singular")
    cross = _cross3(s, e)
    d = cross / np.linalg.norm(cross)
    M_inv = np.linalg.inv(np.vstack([s, e, d]))
    a = float(np.sqrt(np.clip(1.0 - data.sun_cos**2, 0.0, 1.0)))
    b, cos_delta = earth_elevation_sine(data.earth_rho_deg, data.field_radius_deg, data.half_duration_deg)
    b = float(b)
    if cos_delta > 1.0:
        reasons.append(f"earth pulse too short for rho + alpha (cos delta = {cos_delta:.4f} > 1)")
    # c^2 depends on the sign of the product (p.s)(p.e): one value per pair of signs
    c2 = {1.0: float(c_squared(a, b, k)), -1.0: float(c_squared(a, -b, k))}
    signs = list(product((1.0, -1.0), repeat=3))
    cands = np.array([axis_from_dots(M_inv, sa * a, sb * b, sc * np.sqrt(max(c2[sa * sb], 0.0)))
                      for sa, sb, sc in signs])
    measured = data.separation_deg
    resid = np.array([(separation_about_deg(p, s, e) - measured + 180.0) % 360.0 - 180.0 for p in cands])
    return dict(s=s, e=e, k=k, M_inv=M_inv, a=a, b=b, c2=c2, signs=signs, cands=cands, resid=resid,
                measured=measured, reasons=reasons)


def _refine(ctx, index):
    """Steps 6-8 for candidate ``index``: a' and b' from f, the mean and the scatter."""
    sa, sb, sc = ctx["signs"][index]
    f = np.cos(np.radians(ctx["measured"]))
    k, M_inv = ctx["k"], ctx["M_inv"]
    a_signed, b_signed = sa * ctx["a"], sb * ctx["b"]
    dets = [ctx["cands"][index]]
    for which in ("a", "b"):
        known, target = (b_signed, a_signed) if which == "a" else (a_signed, b_signed)
        roots = other_dot_from_f(known, f, k)
        if not roots:
            continue
        x = min(roots, key=lambda r: abs(r - target))
        aa, bb = (x, b_signed) if which == "a" else (a_signed, x)
        dets.append(axis_from_dots(M_inv, aa, bb, sc * np.sqrt(max(c_squared(aa, bb, k), 0.0))))
    dets = np.array(dets)
    mean = dets.mean(axis=0)
    mean /= np.linalg.norm(mean)
    return dets, mean, float(np.sqrt(np.mean(angular_separation_deg(dets, mean) ** 2)))


def solve_rotation(data: RotationData, distinct_deg: float = 2.0, ambiguity_deg: float = 5.0,
                   min_sun_earth_deg: float = 5.0, prefer=None) -> DirectSolution:
    """Appendix III's steps 1-8 for one rotation (module docstring).

    One rotation never decides between p and -(p reflected in the (s, e)
    plane): the reflection reverses the sense of rotation and the sign
    change restores it, so a, b and the separation are the same (Moore,
    Appendix II VIII: "several solutions may correspond to a single set of
    data"); such a case is reported degenerate with ``margin_deg`` ~ 0 and
    :func:`solve_rotations` resolves it with a later rotation. ``prefer`` (a
    unit vector) picks, among the candidates fitting the separation within
    ``ambiguity_deg``, the one nearest it.
    """
    ctx = _candidates(data, min_sun_earth_deg)
    cands, resid = ctx["cands"], ctx["resid"]
    reasons = list(ctx["reasons"])
    chosen = int(np.argmin(np.abs(resid)))
    if prefer is not None:
        fits = np.flatnonzero(np.abs(resid) <= np.abs(resid[chosen]) + ambiguity_deg)
        chosen = int(fits[np.argmin(angular_separation_deg(cands[fits], np.asarray(prefer, dtype=float)))])
    distinct = angular_separation_deg(cands, cands[chosen]) > distinct_deg
    margin = float(np.min(np.abs(resid[distinct]))) if distinct.any() else np.inf
    if margin < ambiguity_deg and prefer is None:
        reasons.append(f"a distinct candidate predicts the transit separation within {margin:.2f} deg")
    sa, sb, _ = ctx["signs"][chosen]
    c2 = ctx["c2"][sa * sb]
    if c2 < -0.01:
        reasons.append(f"c^2 = {c2:.4f} < 0 for the chosen signs: a, b and s.e are inconsistent")
    dets, mean, scatter = _refine(ctx, chosen)
    return DirectSolution(axis=mean, candidates=cands, signs=ctx["signs"], separation_residual_deg=resid,
                          chosen=chosen, determinations=dets, scatter_deg=scatter, margin_deg=margin,
                          degenerate=bool(reasons), reasons=reasons, a=ctx["a"], b=ctx["b"], c2=c2)


def plausible_axes(data: RotationData, ambiguity_deg: float = 5.0, min_sun_earth_deg: float = 5.0):
    """Candidates whose predicted transit separation fits within ``ambiguity_deg``."""
    ctx = _candidates(data, min_sun_earth_deg)
    return ctx["cands"][np.abs(ctx["resid"]) <= ambiguity_deg]


@dataclass
class MultiRotationSolution:
    axis: np.ndarray              # mean of the per-rotation determinations of the common axis
    per_rotation: list            # DirectSolution of each rotation, resolved toward the common axis
    support: int                  # rotations with a candidate within match_deg of it
    scatter_deg: float            # RMS angle of the per-rotation axes from the mean
    alternatives: np.ndarray      # other candidate axes considered (first rotation)
    degenerate: bool
    reasons: list = field(default_factory=list)


def solve_rotations(rotations, match_deg: float = 2.0, ambiguity_deg: float = 5.0,
                    min_sun_earth_deg: float = 5.0) -> MultiRotationSolution:
    """The axis common to several rotations (Appendix II, VIII: "if another set of
    data are selected at a later time such that the position of the earth is
    appreciably different, the solution they produce should be identical").

    Every plausible candidate of every rotation is a hypothesis; the one with
    candidates within ``match_deg`` in the most rotations wins (the false
    reflection moves with the Earth). Each rotation is then solved toward it.
    """
    rotations = list(rotations)
    if not rotations:
        raise ValueError("solve_rotations needs at least one rotation")
    plaus = [plausible_axes(r, ambiguity_deg, min_sun_earth_deg) for r in rotations]
    hyps = np.concatenate([c for c in plaus if len(c)]) if any(len(c) for c in plaus) else np.zeros((0, 3))
    reasons = []
    if hyps.shape[0] == 0:
        sol = solve_rotation(rotations[0], ambiguity_deg=ambiguity_deg, min_sun_earth_deg=min_sun_earth_deg)
        return MultiRotationSolution(sol.axis, [sol], 0, sol.scatter_deg, np.zeros((0, 3)), True,
                                     ["no candidate fits the transit separation"] + sol.reasons)
    # support of each hypothesis: the rotations with a plausible candidate within match_deg of it
    # (one broadcast angle computation over every hypothesis and candidate)
    owner = np.concatenate([np.full(len(c), i) for i, c in enumerate(plaus) if len(c)])
    near = angular_separation_deg(hyps[:, None, :], hyps[None, :, :]) <= match_deg      # (H, H)
    hit = np.zeros((hyps.shape[0], len(plaus)), dtype=bool)
    for j, i in enumerate(owner):
        hit[:, i] |= near[:, j]
    support = hit.sum(axis=1)
    best = hyps[int(np.argmax(support))]
    rivals = []
    for h, n in zip(hyps, support):
        if n == support.max() and angular_separation_deg(h, best) > match_deg and all(
                angular_separation_deg(h, r) > match_deg for r in rivals):
            rivals.append(h)
    if rivals:
        reasons.append(f"{len(rivals)} other axis(es) supported by as many rotations ({support.max()})")
    sols = [solve_rotation(r, ambiguity_deg=ambiguity_deg, min_sun_earth_deg=min_sun_earth_deg, prefer=best)
            for r in rotations]
    axes = np.array([s.axis for s in sols if angular_separation_deg(s.axis, best) <= match_deg])
    if axes.shape[0] == 0:
        axes = best[None, :]
    mean = axes.mean(axis=0)
    mean /= np.linalg.norm(mean)
    scatter = float(np.sqrt(np.mean(angular_separation_deg(axes, mean) ** 2)))
    if int(support.max()) < 2:
        reasons.append("only one rotation supports the axis: the reflected solution is not excluded")
    return MultiRotationSolution(mean, sols, int(support.max()), scatter,
                                 plaus[0], bool(reasons), reasons)


def rotation_data_from_events(sun_events: dict, earth_events: dict, spin_rate_deg_s: float, sun_unit_at,
                              earth_vector_at, cos_from_amplitude, field_radius_deg: float = 5.0) -> list:
    """Pair each sun spike with the next complete horizon-horizon earth pulse.

    ``sun_events``: ``t``, ``amplitude``; ``earth_events``: ``t``, ``kind``
    and optionally ``channel`` (only pulses whose two edges are horizons,
    channel 0, are usable: "if the earth sensor detects twilight ... the
    solution fails completely"). ``sun_unit_at(t)`` (3,), ``earth_vector_at(t)``
    (3,) spacecraft -> Earth centre in Earth radii, ``cos_from_amplitude(t, A)``.
    Returns a list of :class:`RotationData`, one per usable rotation.
    """
    t_e = np.asarray(earth_events["t"], dtype=float)
    kind = np.asarray(earth_events["kind"])
    chan = np.asarray(earth_events.get("channel", np.zeros(t_e.size, dtype=int)))
    period = 360.0 / abs(spin_rate_deg_s)
    out = []
    for t1, amp in zip(np.asarray(sun_events["t"], dtype=float), np.asarray(sun_events["amplitude"], dtype=float)):
        ins = np.flatnonzero((kind == "earth_in") & (t_e > t1) & (t_e < t1 + period))
        if ins.size == 0:
            continue
        i = ins[0]
        if i + 1 >= t_e.size or kind[i + 1] != "earth_out" or chan[i] != 0 or chan[i + 1] != 0:
            continue
        t2 = 0.5 * (t_e[i] + t_e[i + 1])
        dvec = np.asarray(earth_vector_at(t2), dtype=float)
        D = np.linalg.norm(dvec)
        out.append(RotationData(t_sun=float(t1), sun_cos=float(cos_from_amplitude(t1, amp)),
                                t_earth_in=float(t_e[i]), t_earth_out=float(t_e[i + 1]),
                                spin_rate_deg_s=float(spin_rate_deg_s), sun_unit=np.asarray(sun_unit_at(t1)),
                                earth_unit=dvec / D, earth_rho_deg=float(np.degrees(np.arcsin(1.0 / D))),
                                field_radius_deg=field_radius_deg))
    return out
