"""Orbit physics for the Chapter 4 navigation (seed 001) and Moore's App. I (seed 000).

- :mod:`spintrack.models.orbit.forces`: EGM96 4x4 gravity in the rotating Earth, DE421
  Sun/Moon as Chebyshev series, cannonball SRP with the conical shadow.
- :mod:`spintrack.models.orbit.integrate`: fixed-step DOP853 with the state transition
  matrix (variational equations) and Hermite dense output.
- :mod:`spintrack.models.orbit.probe`: the closed-form probe motion, eqs. (18)-(19).
- :mod:`spintrack.models.orbit.mean_elements`: orbit from mean elements with J2 rates.
- :mod:`spintrack.models.orbit.geostationary`: ATS-3's idealized station at 47 deg W.

Equations and references: docs/orbit.md.
"""
