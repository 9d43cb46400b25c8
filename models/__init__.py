"""Pure, jax-traceable physics of spinning-spacecraft attitude sensing.

Importing a module of this package that uses jax goes through
:mod:`spintrack.models.jaxconfig`, which enables 64-bit floats before any jax array
exists (transit times need float64: 30 us at 637 deg/s is 0.005 deg).
"""
