"""Orbit from transits of the Moon's limb and of an ejected probe (seed 001 Chapter 4)."""
