"""The SCNS three-slit star scanner (seed 001, Chapters 1-3).

Geometry (Chapter 3 I.A, Figure 3-3): the three slit planes meet at the
vertex k5, at angle sigma from the spin axis; slit j's plane is the
(i6j, k6j) plane of S6j = B(sigma, rho_j) S4, so its normal in S1 at time t is
the row vector

    n_j(t) = B2j R(s(t)) H                           (Chapter 4 I.A, N_j)

and a point source S transits slit j when ``n_j(t) . S = 0`` (eq. 4). The
optical axis lies along the centre slit, ``optical_axis_offset_deg`` from the
vertex toward the spin axis: the reticle vertex is 1.075 in above the axis at
focal length 75.42 mm (Chapter 1 I.A, Appendix D III), atan(27.305/75.42) =
19.90 deg; with sigma = 84.2 deg the 30 deg field then spans zenith angles
50-80 deg, SCAT's field limits XLD, XHD (Table 3-II).

Slit width: ``slit_width_arcmin`` is the *rotational* width at the middle of
the centre slit (7.6 arcmin, Chapter 1 I.A), i.e. 211 us at 600 deg/s
(Chapter 2, footnote 6). The width on the sky perpendicular to the slit is
that times sin(z_mid), z_mid = sigma - offset the zenith angle of the field
centre; a pulse lasts ``2 sin(zeta) / |d(n.S)/dt|`` with zeta the half-width.

An extended body (the Moon) leaves the trailing edge of slit j when
``m . n_j = cos(90 deg + phi + zeta) = -sin(phi + zeta)`` (Chapter 2 E,
eq. 1; formats.md section 1), phi the apparent radius.

All constraint functions are jax-traceable; derivatives with respect to time
and every parameter come from autodiff.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from spintrack.models.attitude import FixedAxis
from spintrack.models.frames import B_matrix, R_matrix, slit_rho_deg
from spintrack.models.jaxconfig import jax, jnp
from spintrack.models.sensors.base import solve_events

ARCMIN = np.pi / (180.0 * 60.0)
SLITS = (1, 2, 3)
SLIT_PARAMETERS = ("gamma_deg", "sigma_deg", "epsilon_deg")


def slit_normals_s4(gamma_deg, sigma_deg, epsilon_deg):
    """(3, 3): row j-1 is the normal of slit j in S4 (second row of B_j, B2VEC)."""
    rho = slit_rho_deg(gamma_deg, epsilon_deg)
    B = B_matrix(sigma_deg, rho)  # (3 slits, 3, 3)
    return B[:, 1, :]


def slit_frames_s4(gamma_deg, sigma_deg, epsilon_deg):
    """(3, 3, 3): B_j for the three slits."""
    return B_matrix(sigma_deg, slit_rho_deg(gamma_deg, epsilon_deg))


def optical_axis_s4(sigma_deg, epsilon_deg, offset_deg):
    """Optical axis in S4: along the centre slit, ``offset_deg`` from the vertex."""
    B2 = B_matrix(sigma_deg, epsilon_deg)
    d = jnp.radians(offset_deg)
    return jnp.cos(d) * B2[2] - jnp.sin(d) * B2[0]


def slit_phase_deg(z_deg, sigma_deg, gamma_deg, epsilon_deg, optical_offset_deg, field_halfwidth_deg,
                   egress_offset=0.0):
    """Body-frame azimuth phi_j = a - s (deg) at which a source at co-latitude
    ``z_deg`` lies on slit j, for the root nearest the optical axis.

    The closed form of Chapter 3 I.A (``A cos(phi) + B sin(phi) + C = 0``, see
    :meth:`SlitScanner.crossing_azimuths_deg`), in numpy (no jax dispatch: the
    identification, the scan engine and the simulator call it per data set),
    with ``C + egress_offset`` for
    the Moon's trailing edge (``n_j . S = -offset``). Returns ``(phi (N,3),
    off_axis_deg (N,3), visible (N,3))``. The transit happens at spin azimuth
    ``s = a - phi_j`` with ``a`` the source's azimuth in S3.
    """
    z = np.radians(np.atleast_1d(np.asarray(z_deg, dtype=float)))[:, None]
    sigma = np.radians(sigma_deg)
    g, e0 = float(gamma_deg), float(epsilon_deg)
    rho = np.radians(np.array([e0 + g, e0, e0 - g]))[None, :]   # slit_rho_deg in numpy (no jax dispatch)
    sz, cz = np.sin(z), np.cos(z)
    A = -np.sin(rho) * np.cos(sigma) * sz
    B = np.cos(rho) * sz
    C = np.sin(rho) * np.sin(sigma) * cz + np.asarray(egress_offset, dtype=float).reshape(-1, 1)
    amp = np.hypot(A, B)
    ratio = -C / np.where(amp > 0, amp, 1.0)
    solvable = np.abs(ratio) <= 1.0
    base = np.arctan2(B, A)
    delta = np.arccos(np.clip(ratio, -1.0, 1.0))
    d = np.radians(optical_offset_deg)
    # optical axis in S4: cos(d) k5 - sin(d) i5 of the centre slit frame B(sigma, epsilon)
    e = np.radians(epsilon_deg)
    cs, ss, ce, se = np.cos(sigma), np.sin(sigma), np.cos(e), np.sin(e)
    row0 = np.array([ce * cs, se, -ce * ss])
    row2 = np.array([ss, 0.0, cs])
    axis = np.cos(d) * row2 - np.sin(d) * row0
    best_phi = np.zeros_like(A)
    best_cos = np.full_like(A, -2.0)
    for sign in (1.0, -1.0):
        phi = base + sign * delta
        cosang = sz * np.cos(phi) * axis[0] + sz * np.sin(phi) * axis[1] + cz * axis[2]
        better = cosang > best_cos
        best_phi = np.where(better, phi, best_phi)
        best_cos = np.where(better, cosang, best_cos)
    off_axis = np.degrees(np.arccos(np.clip(best_cos, -1.0, 1.0)))
    visible = solvable & (off_axis <= field_halfwidth_deg)
    return np.degrees(best_phi), off_axis, visible


@lru_cache(maxsize=None)
def slit_constraint(model=FixedAxis):
    """``g(params, t, S, slit_index) = n_j(t) . S`` for an attitude model (a
    module-level function per model, so solvers compile once)."""

    def g(params, t, direction, slit_index):
        normals = slit_normals_s4(params["gamma_deg"], params["sigma_deg"], params["epsilon_deg"])
        return normals[slit_index] @ (model.matrix(params, t) @ direction)

    g.__name__ = f"slit_constraint_{model.name}"
    return g


@lru_cache(maxsize=None)
def constraint_rate(model=FixedAxis):
    """Vectorised ``(g, dg/dt)`` at given times (jitted): ``rate(params, t, S, slit)``."""
    g = slit_constraint(model)

    def one(params, t, direction, slit_index):
        return jax.value_and_grad(g, argnums=1)(params, t, direction, slit_index)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))


@dataclass(frozen=True)
class SlitScanner:
    """Fixed instrument geometry (the estimable slit angles live in the params).

    >>> sc = SlitScanner()
    >>> round(sc.field_centre_zenith_deg(84.204), 2)
    64.3
    """

    slit_width_arcmin: float = 7.6
    field_halfwidth_deg: float = 15.0
    optical_axis_offset_deg: float = 19.90
    transit_sigma_us: float = 30.0
    kind = "slit-scanner"

    def field_centre_zenith_deg(self, sigma_deg: float) -> float:
        return sigma_deg - self.optical_axis_offset_deg

    def half_width_rad(self, sigma_deg: float) -> float:
        """zeta: the slit half-width on the sky, radians."""
        z_mid = np.radians(self.field_centre_zenith_deg(sigma_deg))
        return 0.5 * self.slit_width_arcmin * ARCMIN * np.sin(z_mid)

    # ------------------------------------------------------------------ geometry
    def crossing_azimuths_deg(self, params, directions):
        """Azimuth s at which each source crosses each slit, fixed-axis geometry.

        Returns ``(s_deg (N,3), off_axis_deg (N,3), visible (N,3))``: for each
        source and slit the spin azimuth s (mod 360) at which n_j . S = 0 on the
        physical slit (the root on the vertex side, nearest the optical axis),
        the angle of the source from the optical axis there, and whether that is
        inside the field. Closed form: with u = H S = (sin z cos a, sin z sin a,
        cos z) and phi = a - s, the constraint is
        A cos(phi) + B sin(phi) + C = 0 with A = -sin(rho) cos(sigma) sin z,
        B = cos(rho) sin z, C = sin(rho) sin(sigma) cos z.
        """
        directions = np.atleast_2d(np.asarray(directions, dtype=float))
        d = np.pi / 180.0
        x1, x2 = float(params["xi1_deg"]) * d, float(params["xi2_deg"]) * d
        c1, s1, c2, s2 = np.cos(x1), np.sin(x1), np.cos(x2), np.sin(x2)
        H = np.array([[c2, s1 * s2, -c1 * s2], [0.0, c1, s1], [s2, -s1 * c2, c1 * c2]])    # H_matrix, numpy
        u = directions @ H.T
        z = np.degrees(np.arccos(np.clip(u[:, 2], -1.0, 1.0)))
        a = np.degrees(np.arctan2(u[:, 1], u[:, 0]))[:, None]
        phi, off_axis, visible = slit_phase_deg(z, float(params["sigma_deg"]), float(params["gamma_deg"]),
                                                float(params["epsilon_deg"]), self.optical_axis_offset_deg,
                                                self.field_halfwidth_deg)
        s = (a - phi) % 360.0
        return s, off_axis, visible

    def predict_transits(self, params, directions, t_start: float, t_end: float, model=FixedAxis,
                         slits=SLITS, egress_offsets=None):
        """All transits of fixed sources across the slits in [t_start, t_end].

        ``directions`` (N, 3) unit vectors in S1 (constant over the window).
        ``egress_offsets`` (N,) optional: solve ``n_j . S = -offset`` instead
        of 0 (the Moon's trailing-edge egress: offset = sin(phi + zeta)).
        Returns a dict of arrays, one row per transit, sorted by time:
        ``t`` (s), ``source`` (row index into directions), ``slit`` (1..3),
        ``off_axis_deg``, ``rate`` (d(n.S)/dt, 1/s), ``width_s`` (pulse
        duration for a point source) and ``newton_step_s`` (last Newton step).
        Initial times come from the closed form of :meth:`crossing_azimuths_deg`
        and the cubic azimuth; Newton on the full constraint of ``model``
        (jax autodiff) then converges each to well under 1 ns.
        """
        directions = np.atleast_2d(np.asarray(directions, dtype=float))
        s_cross, off_axis, visible = self.crossing_azimuths_deg(params, directions)
        rows, cols = np.nonzero(visible)
        slit_idx = np.array(slits) - 1
        keep = np.isin(cols, slit_idx)
        rows, cols = rows[keep], cols[keep]
        if rows.size == 0:
            return _empty_transits()
        s_target = s_cross[rows, cols]
        azimuth = lambda t: np.asarray(model.azimuth_deg(params, t))  # noqa: E731
        s_lo, s_hi = float(azimuth(t_start)), float(azimuth(t_end))
        k_lo = np.floor((s_lo - s_target) / 360.0)
        k_hi = np.floor((s_hi - s_target) / 360.0) + 1
        counts = (k_hi - k_lo + 1).astype(int)
        rep = np.repeat(np.arange(rows.size), counts)
        offsets = np.arange(rep.size) - np.repeat(np.cumsum(counts) - counts, counts)
        targets_s = s_target[rep] + 360.0 * (k_lo[rep] + offsets)
        t0 = _invert_azimuth(model, params, targets_s, t_start, t_end)
        src, slit_col = rows[rep], cols[rep]
        offs = None if egress_offsets is None else -np.asarray(egress_offsets, dtype=float)[src]
        t, step = solve_events(slit_constraint(model), params, t0, directions[src], slit_col, offs)
        inside = np.isfinite(t) & (t >= t_start) & (t <= t_end)
        t, step, src, slit_col = t[inside], step[inside], src[inside], slit_col[inside]
        _, rate = self.constraint_and_rate(params, t, directions[src], slit_col + 1, model)
        width = 2.0 * np.sin(self.half_width_rad(float(params["sigma_deg"]))) / np.abs(rate)
        order = np.argsort(t, kind="stable")
        return {
            "t": t[order], "source": src[order], "slit": slit_col[order] + 1,
            "off_axis_deg": off_axis[src, slit_col][order], "rate": rate[order],
            "width_s": width[order], "newton_step_s": step[order],
        }

    def transit_times_near(self, params, directions, slits, t_guess, model=FixedAxis, egress_offsets=None):
        """Transit time of each (source, slit) nearest ``t_guess`` (Newton, jax).

        One row per event: ``directions`` (N, 3), ``slits`` (N,) numbered 1..3,
        ``t_guess`` (N,) within a quarter of a spin period of the transit (the
        constraint is a sinusoid of the azimuth; Newton converges from there).
        Returns ``(t, last_step_s)``.
        """
        t_guess = np.atleast_1d(np.asarray(t_guess, dtype=float))
        offs = None if egress_offsets is None else -np.asarray(egress_offsets, dtype=float)
        return solve_events(slit_constraint(model), params, t_guess, directions,
                            np.asarray(slits, dtype=np.int64) - 1, offs)

    @staticmethod
    def constraint_and_rate(params, t, directions, slits, model=FixedAxis):
        """``(n_j(t) . S, d(n_j . S)/dt)`` for each row (slits numbered 1..3)."""
        from spintrack.models.sensors.base import bucket_size, pad_rows

        t = np.asarray(t, dtype=float)
        n = t.shape[0]
        if n == 0:
            return np.zeros(0), np.zeros(0)
        size = bucket_size(n)
        fn = constraint_rate(model)
        p = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()}
        g, dg = fn(p, pad_rows(t, size), pad_rows(np.broadcast_to(directions, (n, 3)), size),
                   pad_rows(np.asarray(slits, dtype=np.int64) - 1, size))
        return np.asarray(g)[:n], np.asarray(dg)[:n]

    def moon_egress_offset(self, params, apparent_radius_deg):
        """sin(phi + zeta): the right-hand side of the egress condition, negated."""
        zeta = self.half_width_rad(float(params["sigma_deg"]))
        return np.sin(np.radians(np.asarray(apparent_radius_deg, dtype=float)) + zeta)


def _invert_azimuth(model, params, s_deg, t_start, t_end):
    """Times where the model's azimuth reaches ``s_deg`` (Newton on the polynomial)."""
    s_deg = np.asarray(s_deg, dtype=float)
    rate0 = float(model.spin_rate_deg_s(params, 0.5 * (t_start + t_end)))
    s_start = float(model.azimuth_deg(params, t_start))
    t = t_start + (s_deg - s_start) / rate0
    for _ in range(4):
        t = t - (np.asarray(model.azimuth_deg(params, t)) - s_deg) / np.asarray(model.spin_rate_deg_s(params, t))
    return t


def _empty_transits():
    z = np.zeros(0)
    zi = np.zeros(0, dtype=np.int64)
    return {"t": z, "source": zi, "slit": zi, "off_axis_deg": z, "rate": z, "width_s": z, "newton_step_s": z}
