"""The batch solver's residual kernels: jax functions of the parameters, one per row kind.

The model is the transit constraint of formats.md section 1, ``g = n_j(t) . S``
(:func:`spintrack.models.sensors.slit_scanner.slit_constraint`). As SCAT does (seed 001,
Chapter 3 I.B), each transit's residual is expressed in time::

    r_i = g(p, t_i, S_i, j_i) / (dg/dt)(p, t_i, S_i, j_i)    [s, observed - computed]

the first Newton step from the observed time to the predicted transit
(``newton_steps=2`` iterates once more; the difference is below 0.01 us at
30 us residuals). Jacobians ``dr/dp`` come from jax autodiff of that same
function (``jax.jacfwd`` over the parameter dict), vmapped over rows and
jitted once per model and power-of-two row bucket (:func:`_kernels`; the free
columns are picked from the full Jacobian, so a new free set does not
recompile).

Moore's observations (seed 000, Appendix IV) have a kernel per kind
(:func:`_kernels_sun_earth`): the solar transit time and the earth edge times
(horizon or terminator channel) with the same first-Newton-step time residual
of their constraints (:func:`spintrack.models.sensors.sun_sensor.sun_constraint`,
:func:`spintrack.models.sensors.earth_sensor.earth_constraint`), and the sun
amplitude, whose residual is in cosine units, ``k - s . o`` with k from the
calibration (Appendix IV, "Amplitude of sun signal").

Rows are laid out and evaluated by :class:`spintrack.filters.estimation.batch_problem.Evaluator`.
"""
from __future__ import annotations

from functools import lru_cache

from spintrack.filters.estimation.observations import (KIND_EARTH_HORIZON, KIND_EARTH_TERMINATOR,
                                                       KIND_SUN_AMPLITUDE, KIND_SUN_TIME)
from spintrack.models.attitude_explorer import ExplorerSpin
from spintrack.models.sensors.slit_scanner import slit_constraint


@lru_cache(maxsize=None)
def _row_residual(model, newton_steps: int):
    """r(p, t, S, slit_index, target): observed minus computed transit time (s)."""
    from spintrack.models.jaxconfig import jax

    g = slit_constraint(model)

    def residual(params, t, direction, slit_index, target):
        f = lambda tt: g(params, tt, direction, slit_index) - target  # noqa: E731
        tk = t
        for _ in range(newton_steps):
            value, rate = jax.value_and_grad(f)(tk)
            tk = tk - value / rate
        return t - tk

    return residual


@lru_cache(maxsize=None)
def _kernels(model, newton_steps: int):
    """Jitted, vmapped ``(residuals, (residuals, jacobians))`` over rows.

    Arguments: ``shared`` (dict of scalars: every parameter that is the same
    for all rows), ``chain`` (dict of per-row arrays: the azimuth terms of
    each row's data set about its reference time), then the rows ``t``
    (relative to that reference time), ``S``, slit index and target. The
    Jacobian is taken with respect to every parameter and the free columns
    are picked afterwards, so one compilation per model and row bucket
    serves every free set.
    """
    from spintrack.models.jaxconfig import jax

    row = _row_residual(model, newton_steps)

    def f(shared, chain, t, direction, slit_index, target):
        return row({**shared, **chain}, t, direction, slit_index, target)

    def f_and_jac(*args):
        return f(*args), jax.jacfwd(f, argnums=(0, 1))(*args)

    axes = (None, 0, 0, 0, 0, 0)
    return jax.jit(jax.vmap(f, in_axes=axes)), jax.jit(jax.vmap(f_and_jac, in_axes=axes))


@lru_cache(maxsize=None)
def _row_residual_sun_earth(model, kind: int, newton_steps: int):
    """r(p, t, vector, target, extra) of one of Moore's observations (Appendix IV, "Examination").

    * sun time: ``g = j4 . S`` (the fan plane, :func:`~spintrack.models.sensors.sun_sensor.sun_constraint`;
      Moore's ``s . do/dt = 0``), r = observed - computed time (s);
    * earth horizon / terminator: :func:`~spintrack.models.sensors.earth_sensor.earth_constraint`
      channel 0 / 1 with ``vector`` = spacecraft -> Earth (Earth radii) and
      ``extra`` = the Sun unit, r in s as above (horizon: Moore's
      ``Delta t = (cos rho - e . o) / (e . do/dt)`` up to the sign convention
      and the field radius);
    * sun amplitude: ``r = k - S . o`` in cosine units, k = the calibration's
      inverse at the raw amplitude ``target`` (unclipped, so that noise above
      full scale keeps its information and its derivative).
    """
    from spintrack.models.jaxconfig import jax, jnp
    from spintrack.models.sensors.earth_sensor import HORIZON, TERMINATOR, earth_constraint
    from spintrack.models.sensors.sun_sensor import calibration_gain, sun_constraint

    if kind == KIND_SUN_AMPLITUDE:
        def residual(params, t, vector, target, extra):
            ratio = target / calibration_gain(params, t)
            k = jnp.sign(ratio) * jnp.abs(ratio) ** (1.0 / params["sun_cal_exponent"])
            return k - model.matrix(params, t)[0] @ vector

        return residual
    if kind == KIND_SUN_TIME:
        g, channel = sun_constraint(model), 0
    elif kind == KIND_EARTH_HORIZON:
        g, channel = earth_horizon_constraint(model), HORIZON
    elif kind == KIND_EARTH_TERMINATOR:
        g, channel = earth_constraint(model), TERMINATOR
    else:
        raise ValueError(f"kind {kind} is not a sun/earth observation")

    def residual(params, t, vector, target, extra):
        p = {**params, "sun_unit": extra}
        f = lambda tt: g(p, tt, vector, channel)  # noqa: E731
        tk = t
        for _ in range(newton_steps):
            # forward-mode time derivative: under the parameter jacfwd a forward-over-forward graph
            # compiles several times faster than value_and_grad's forward-over-reverse one
            value, rate = jax.jvp(f, (tk,), (jnp.ones_like(tk),))
            tk = tk - value / rate
        return t - tk

    return residual


@lru_cache(maxsize=None)
def earth_horizon_constraint(model=ExplorerSpin):
    """Channel 0 of :func:`spintrack.models.sensors.earth_sensor.earth_constraint` alone,
    ``o . e - cos(rho + alpha)`` (that function evaluates both channels and
    selects one; the terminator's 64-point circle would otherwise be traced,
    compiled and run for every horizon row). Same signature."""
    from spintrack.models.jaxconfig import jnp

    def g(params, t, d, channel):
        M = model.matrix(params, t)
        D = jnp.sqrt(d @ d)
        rho = jnp.arcsin(1.0 / D)
        return M[0] @ (d / D) - jnp.cos(rho + jnp.radians(params["earth_field_radius_deg"]))

    g.__name__ = f"earth_horizon_constraint_{model.name}"
    return g


@lru_cache(maxsize=None)
def _kernels_sun_earth(model, kind: int, newton_steps: int):
    """As :func:`_kernels` for the rows of one sun/earth ``kind``: arguments
    ``fixed, free, chain, t, vector, target, extra`` (``fixed`` and ``free``
    dicts of scalars). The Jacobian is taken with respect to ``free`` and
    ``chain`` only: the model has 17 parameters and the terminator row a
    64-point circle, so differentiating the fixed ones would cost ~4x the
    run time; jit compiles once per free set (the dict structure)."""
    from spintrack.models.jaxconfig import jax

    row = _row_residual_sun_earth(model, kind, newton_steps)

    def f(fixed, free, chain, t, vector, target, extra):
        return row({**fixed, **free, **chain}, t, vector, target, extra)

    def f_and_jac(*args):
        return f(*args), jax.jacfwd(f, argnums=(1, 2))(*args)

    axes = (None, None, 0, 0, 0, 0, 0)
    return jax.jit(jax.vmap(f, in_axes=axes)), jax.jit(jax.vmap(f_and_jac, in_axes=axes))
