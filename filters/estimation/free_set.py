"""The free set when the configuration's default does not fit (issue 14: defaults that work).

SCAT solved four unknowns with the slit angles held at their nominal values
(seed 001, Chapter 3 II.B); SCOOT freed the slit angles because the
instrument was not its nominal description. The residuals say which case a
tape is: under the model the variance factor v of a fit with ``dof`` degrees
of freedom is chi-square(dof)/dof, so a v whose chi-square tail probability
``chi2.sf(v dof, dof)`` is below ``P_MISFIT`` means the model does not fit.
Then SCOOT's extra unknowns (s̈, σ, ε) are freed and the refit is kept when
it fits significantly better: the F-test of the drop in chi-square,
``F = ((chi2_a - chi2_b) / k) / (chi2_b / dof_b)`` with ``k`` the added
unknowns (Bevington & Robinson ch. 11), below ``P_MISFIT``. The two fits may
keep slightly different transits after 2-sigma rejection, so the F-test is
an approximation; with ~1,000 transits and a v of 7 against 1 it is not a
close call.

>>> round(misfit_probability(1.0, 1000), 2), misfit_probability(6.9, 1000) < 1e-300
(0.49, True)
>>> widened(("xi1_deg", "xi2_deg", "s0_deg", "sdot_deg_s"))
('xi1_deg', 'xi2_deg', 's0_deg', 'sdot_deg_s', 'sddot_deg_s2', 'sigma_deg', 'epsilon_deg')
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

SCOOT_EXTRA = ("sddot_deg_s2", "sigma_deg", "epsilon_deg")
P_MISFIT = 1e-3


def misfit_probability(variance_factor: float, dof: int) -> float:
    """Chi-square tail probability of a variance factor over ``dof`` degrees of freedom."""
    from scipy.stats import chi2

    return float(chi2.sf(variance_factor * dof, dof))


def widened(free: Sequence[str], extra: Sequence[str] = SCOOT_EXTRA) -> tuple:
    """``free`` with SCOOT's extra unknowns added (those not already free), in that order."""
    return tuple(free) + tuple(name for name in extra if name not in free)


def f_test_probability(chi2_a: float, dof_a: int, chi2_b: float, dof_b: int) -> float:
    """Probability of a chi-square drop this large from fit a to fit b (b has ``dof_a - dof_b`` more unknowns)
    if the added unknowns were not needed."""
    from scipy.stats import f

    k = dof_a - dof_b
    if k <= 0 or dof_b <= 0 or chi2_b <= 0:
        return 1.0
    return float(f.sf(((chi2_a - chi2_b) / k) / (chi2_b / dof_b), k, dof_b))


def solve_with_default_free(solve: Callable, free: Sequence[str], known: Sequence[str]):
    """``(solution, free, note)``: ``solve(free)`` with the configuration's default ``free``; when its variance
    factor shows a misfit, also with SCOOT's unknowns added (those in ``known``), keeping the refit if the
    F-test says it fits significantly better. ``note`` is one line for the user (None when nothing was
    changed and nothing is wrong)."""
    free = tuple(free)
    sol = solve(free)
    dof = sol.n_used - len(free)
    vf = sol.variance_factor
    if dof <= 0 or not math.isfinite(vf) or misfit_probability(vf, dof) >= P_MISFIT:
        return sol, free, None
    wide = widened(free, [name for name in SCOOT_EXTRA if name in known])
    misfit = f"variance factor {vf:.2f} with the configuration's free set (chi-square p {misfit_probability(vf, dof):.1e})"
    if wide == free:
        return sol, free, f"{misfit}: the model does not fit, or the a-priori timing sigma is too small"
    refit = solve(wide)
    dof_w = refit.n_used - len(wide)
    usable = refit.converged and not refit.rank.get("deficient") and math.isfinite(refit.variance_factor)
    if usable and f_test_probability(vf * dof, dof, refit.variance_factor * dof_w, dof_w) < P_MISFIT:
        added = ", ".join(wide[len(free):])
        return refit, wide, (f"{misfit}; freed {added} (SCOOT's set): variance factor {refit.variance_factor:.3f}; "
                             f"give --free to choose")
    return sol, free, f"{misfit}; freeing {', '.join(wide[len(free):])} did not fit better: give --free"
