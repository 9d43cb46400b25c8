"""The slit geometry of the search: crossing azimuths about the spin axis (closed form).

A source at co-latitude z from the spin axis crosses slit j at spin azimuth ``a - phi_j(z)``
(:func:`spintrack.models.sensors.slit_scanner.slit_phase_deg`). From that closed form come SIMAT's
triplet spacing bounds (HDTMIN, HDTMAX of Table 3-II, here derived from the field of view), IDONT's
co-latitude from the slit-1/slit-3 spacing (seed 001, Chapter 3 I.B steps 4-5), and the band of the
sky the field sweeps about an axis.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from spintrack.models.sensors.slit_scanner import slit_phase_deg


@dataclass(frozen=True)
class Geometry:
    """Slit geometry used by the search (nominal configuration values)."""

    sigma_deg: float
    gamma_deg: float
    epsilon_deg: float
    offset_deg: float
    halfwidth_deg: float
    slit_width_arcmin: float
    transit_sigma_s: float

    @classmethod
    def from_config(cls, config):
        s = config.sensor
        return cls(s.sigma_deg, s.gamma_deg, s.epsilon_deg, s.optical_axis_offset_deg, s.field_halfwidth_deg,
                   s.slit_width_arcmin, s.transit_sigma_us * 1e-6)

    def phases(self, z_deg, sigma_deg=None, epsilon_deg=None, egress_offset=0.0):
        return slit_phase_deg(z_deg, self.sigma_deg if sigma_deg is None else sigma_deg, self.gamma_deg,
                              self.epsilon_deg if epsilon_deg is None else epsilon_deg, self.offset_deg,
                              self.halfwidth_deg, egress_offset)

    @property
    def zenith_centre_deg(self) -> float:
        return self.sigma_deg - self.offset_deg


@lru_cache(maxsize=16)
def spacing_table(geometry: Geometry):
    """(z grid, phi grid (N,3), all-visible mask) over co-latitudes 35-88 deg."""
    z = np.arange(35.0, 88.0, 0.005)
    phi, _, vis = geometry.phases(z)
    return z, phi, vis.all(axis=1)


def triplet_spacing_bounds_deg(geometry: Geometry, margin_deg: float = 1.0):
    """(min, max) of the slit-1 to slit-2 azimuth spacing over co-latitudes
    where all three slits are in the field, widened by ``margin_deg`` of
    co-latitude (SIMAT's HDTMIN, HDTMAX derived from the geometry)."""
    z, phi, ok = spacing_table(geometry)
    zs = z[ok]
    lo_z, hi_z = zs.min() - margin_deg, zs.max() + margin_deg
    sel = (z >= lo_z) & (z <= hi_z)
    d12 = phi[sel, 0] - phi[sel, 1]
    return float(d12.min()), float(d12.max())


def colatitude_from_spacing(geometry: Geometry, d13_deg):
    """IDONT: co-latitude z (deg) from the slit-1/slit-3 azimuth spacing."""
    z, phi, _ = spacing_table(geometry)
    d13 = phi[:, 0] - phi[:, 2]
    order = np.argsort(d13)
    return np.interp(d13_deg, d13[order], z[order], left=np.nan, right=np.nan)


def band_mask(pool_dirs, axis, geometry, margin_deg):
    z = np.degrees(np.arccos(np.clip(pool_dirs @ axis, -1.0, 1.0)))
    return np.abs(z - geometry.zenith_centre_deg) <= geometry.halfwidth_deg + margin_deg
