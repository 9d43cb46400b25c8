"""What every transit sensor shares: a constraint that vanishes at the event.

A sensor channel (a slit of the star scanner, the fan of a sun sensor, the
field edge of a horizon sensor) sees an event at time t when a scalar
constraint ``g(t) = 0``; for the slit scanner ``g = n_j(t) . S`` (seed 001,
Chapter 3 I.A, eq. 4). This module solves ``g(t) = target`` by Newton's
method in jax with derivatives from autodiff, vectorised over events and
compiled once per model and padded batch size (no retrace per call).
"""
from __future__ import annotations

from functools import lru_cache
from typing import Protocol

import numpy as np

from spintrack.models.jaxconfig import jax, jnp

NEWTON_ITERATIONS = 6


class TransitSensor(Protocol):
    """What a transit sensor provides (the slit scanner now; a sun sensor's
    fan and an earth-horizon sensor's field edge, Moore 1960, fit the same):

    * ``kind``: the tape's sensor name;
    * a jax constraint ``g(params, t, direction, channel)`` that is zero at
      the event (e.g. :func:`spintrack.models.sensors.slit_scanner.slit_constraint`);
    * ``predict_transits(params, directions, t_start, t_end, model)``: every
      event in a window, as a dict of arrays with ``t`` and ``source``;
    * ``transit_times_near(params, directions, channels, t_guess, model)``:
      the event nearest a guess, for sequential filters.
    """

    kind: str

    def predict_transits(self, params, directions, t_start, t_end, model=...): ...

    def transit_times_near(self, params, directions, channels, t_guess, model=...): ...


def bucket_size(n: int, minimum: int = 16, steps: int = 1) -> int:
    """Next power of two >= n (jit compiles once per bucket, not per length); with ``steps`` > 1
    the next of ``steps`` sizes evenly spaced in each octave (``steps=4``: 2^k x 1, 1.25, 1.5, 1.75),
    which wastes at most 1/steps of the rows on padding for ``steps`` times as many shapes."""
    size = minimum
    while size < n:
        size *= 2
    if steps > 1 and size > minimum:
        half = size // 2
        for j in range(1, steps):
            candidate = half + (half * j) // steps
            if candidate >= n:
                return candidate
    return size


def pad_rows(array, size: int):
    """Pad the first axis of ``array`` to ``size`` by repeating its last row."""
    array = np.asarray(array)
    n = array.shape[0]
    if n == size:
        return array
    if n == 0:
        return np.zeros((size,) + array.shape[1:], dtype=array.dtype)
    reps = np.repeat(array[-1:], size - n, axis=0)
    return np.concatenate([array, reps], axis=0)


@lru_cache(maxsize=None)
def newton_solver(constraint):
    """A jitted, vmapped Newton solver for ``constraint(params, t, direction, channel)``.

    Returns ``solve(params, t0, directions, channels, targets) -> (t, last_step)``
    that iterates ``t <- t - (g(t) - target) / g'(t)`` a fixed number of times.
    ``constraint`` must be a hashable (module-level) function.
    """

    def one(params, t0, direction, channel, target):
        g = lambda t: constraint(params, t, direction, channel) - target  # noqa: E731
        dg = jax.grad(g)

        def step(_, state):
            t, _last = state
            dt = g(t) / dg(t)
            return t - dt, dt

        return jax.lax.fori_loop(0, NEWTON_ITERATIONS, step, (t0, jnp.asarray(1.0)))

    batched = jax.vmap(one, in_axes=(None, 0, 0, 0, 0))
    return jax.jit(batched)


def solve_events(constraint, params, t0, directions, channels, targets=None):
    """Times near ``t0`` where ``constraint(params, t, direction, channel) == target``.

    All arrays have one row per event. Returns ``(t, last_step_s)`` as numpy
    float64 arrays; ``|last_step_s|`` is the size of the final Newton step, a
    bound on the remaining error once converged (quadratic convergence).
    """
    t0 = np.asarray(t0, dtype=float)
    n = t0.shape[0]
    if n == 0:
        return np.zeros(0), np.zeros(0)
    directions = np.broadcast_to(np.asarray(directions, dtype=float), (n, 3))
    channels = np.broadcast_to(np.asarray(channels, dtype=np.int64), (n,))
    targets = np.zeros(n) if targets is None else np.broadcast_to(np.asarray(targets, dtype=float), (n,))
    size = bucket_size(n)
    solve = newton_solver(constraint)
    params = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()}
    t, step = solve(params, pad_rows(t0, size), pad_rows(directions, size),
                    pad_rows(channels, size), pad_rows(targets, size))
    return np.asarray(t)[:n], np.asarray(step)[:n]
