"""The batch solution of an identified tape, as ``spintrack solve`` and a campaign's solve stage run it.

The start comes from the identification (:func:`~spintrack.filters.identify.starting_values.starting_values`,
the azimuth polynomial fitted over every identified set); with the configuration's default free set the
free set is widened when the residuals show it does not fit
(:func:`~spintrack.filters.estimation.free_set.solve_with_default_free`, issue 14).
"""
from __future__ import annotations


def solve_identified(obs, config, model, ident, rotation, free, widen, sigma_us, reject_k, joint=False):
    """``(solution, free, start)``: :func:`spintrack.filters.estimation.batch.solve` of ``obs`` with the free
    parameters ``free`` (widened when ``widen`` and the fit shows a misfit: its one-line note is appended to
    the solution's warnings), and the starting values of the final free set."""
    from spintrack.filters.estimation import batch, parameters
    from spintrack.filters.estimation.free_set import solve_with_default_free
    from spintrack.filters.identify.starting_values import starting_values

    def solve_free(names):
        start = starting_values(obs, config, model, ident, rotation, list(names), azimuth_history=True)
        return batch.solve(obs, start, list(names), model=model, sigma_us=sigma_us, reject_k=reject_k, joint=joint)

    free = list(free)
    if widen:
        sol, chosen, note = solve_with_default_free(solve_free, free, parameters.model_parameters(model))
        free = list(chosen)
        if note:
            sol.warnings.append(note)
    else:
        sol = solve_free(free)
    return sol, free, starting_values(obs, config, model, ident, rotation, free, azimuth_history=True)
