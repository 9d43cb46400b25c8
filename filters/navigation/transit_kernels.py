"""The jax kernels shared by the orbit filter and the star-transit simulation (compiled once).

:func:`slit_rows`: ``g = n_j(t) . S`` of a slit normal (:func:`spintrack.models.orbit.measurements.slit_normal`)
and a direction, with ``dg/dt`` and ``dg/d(attitude)`` by autodiff, vmapped over rows;
:func:`interp_rows`: the state and transition matrix of a reference trajectory at given times.
Both run in fixed-size chunks (:data:`CHUNK` rows, padded) so that each compiles once. The
attitude vector is :data:`ATT9`.
"""
from __future__ import annotations

import numpy as np

ATT9 = ("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s", "sddot_deg_s2", "sdddot_deg_s3",
        "gamma_deg", "sigma_deg", "epsilon_deg")     # spintrack.models.orbit.measurements.ATTITUDE_KEYS
CHUNK = 128

_KERNELS = {}


def _kernels():
    """The jitted, vmapped kernels ``g`` (slit rows) and ``interp`` (trajectory rows), built on first use."""
    if _KERNELS:
        return _KERNELS
    from spintrack.models.jaxconfig import jax
    from spintrack.models.orbit.integrate import interpolate_state, interpolate_stm
    from spintrack.models.orbit.measurements import slit_normal

    def g_row(att, t, S, slit):
        def g(a, tt):
            return slit_normal(a, tt, slit) @ S
        val, (ga, gt) = jax.value_and_grad(g, argnums=(0, 1))(att, t)
        return val, gt, ga, slit_normal(att, t, slit)

    def interp_row(traj, t):
        return interpolate_state(traj, t), interpolate_stm(traj, t)

    _KERNELS["g"] = jax.jit(jax.vmap(g_row))
    _KERNELS["interp"] = jax.jit(jax.vmap(interp_row, in_axes=(None, 0)))
    return _KERNELS


def _chunked(fn, arrays, extra=()):
    from spintrack.models.sensors.base import pad_rows

    n = arrays[0].shape[0]
    outs = []
    for start in range(0, max(n, 1), CHUNK):
        part = [pad_rows(a[start:start + CHUNK], CHUNK) for a in arrays]
        outs.append([np.asarray(o) for o in fn(*extra, *part)])
    return tuple(np.concatenate([o[k] for o in outs])[:n] for k in range(len(outs[0])))


def slit_rows(att, t_rel, S, slit_index):
    """(g, dg/dt, dg/datt (N, 9), n (N, 3)) of n_j(t) . S per row (jax autodiff)."""
    return _chunked(_kernels()["g"], (np.asarray(att, float), np.asarray(t_rel, float), np.asarray(S, float),
                                      np.asarray(slit_index, np.int64)))


def interp_rows(traj, tau):
    """(X (N, 6), Phi (N, 6, 6)): the state and transition matrix of trajectory ``traj`` at ``tau``."""
    return _chunked(_kernels()["interp"], (np.asarray(tau, float),), extra=(traj,))
