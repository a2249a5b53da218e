"""The verdict of the second-order test, and when the test does not apply.

The conjugate-point test (`tdstar.conjugate_points`) is the classical one for a
*regular* extremal: the strong Legendre condition holds along it, so that the Jacobi
fields leave the start's manifold and their `(q, y)` block vanishes only at isolated
times, the conjugate times. Outside those hypotheses its zeros are no conjugate times
and its verdict would be meaningless, so it reports that the test does not apply
instead of a verdict:

- **A degenerate Legendre condition.** The Hessian in the controls (of the cost, for
  a problem built from a `tdstar.OptimalControlProblem`; else `d^2 H / dpy^2`) is
  singular somewhere along the extremal: its smallest eigenvalue is zero, to
  `LEGENDRE_TOLERANCE` of its largest in size. (For example a kinematic problem
  carried with a dummy velocity that `H` does not depend on: `y` never moves, the
  fields' `(q, y)` block is singular at every time, and each step point would read as
  a conjugate time.) A clearly negative eigenvalue is another matter: the Legendre
  condition fails, and the extremal is no minimum (a necessary condition).
- **Degenerate Jacobi fields.** With the Legendre condition strong, the test function
  `sigma_min` stays below `TOUCH_TOLERANCE` at every point of `(t0, t1]`: some
  direction of `(q, y)` is moved by no field (a component that the dynamics never
  change), so no time is separated from `t0` by a non-conjugate one.

Either way `locally_optimal` is `None` (no verdict), `applies` is `False`, and
`verdict` says why.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


# The Legendre Hessian is singular at a point where its smallest eigenvalue is within
# this fraction of its largest in size: eigenvalues of a symmetric matrix carry a
# round-off of a few ulps of its norm (~1e-16), so a structurally zero eigenvalue
# lands far below this, and a regular problem's (the sleigh's: 1/100 of the largest)
# far above.
LEGENDRE_TOLERANCE = 1e-12
# A minimum of `sigma_min` (which lies in [0, 1]) below this is a conjugate point of
# even multiplicity: at one, sigma_min is |t - t*| times a slope of order one, so its
# located minimum is round-off; away from one it is of the order of the distance of
# closest approach of the fields' span to the vertical.
TOUCH_TOLERANCE = 1e-9


def legendre_eigenvalues(problem, ham, zs, args):
    """At each state of `zs`: the smallest eigenvalue of the Legendre Hessian, and
    that eigenvalue over the largest in size (`0` where the Hessian is zero).

    The Hessian is the cost's in `u` at the optimal controls for a BVP built from an
    `OptimalControlProblem` (`problem`), else `d^2 H / dpy^2`.
    """

    def one(z):
        q, y, pq, py = ham.split(z)
        if problem is not None:
            # (A kinematic problem's controls are those of `pq`: `ny = 0`.)
            u = (problem.controls_at(q, pq, args) if problem.ny == 0
                 else problem.optimal_controls(q, y, py, args))
            hess = jax.hessian(problem.C, argnums=2)(q, y, u, args)
        else:
            # H = max over ydot of (py.ydot + pq.rho y - L): d^2H/dpy^2 is the inverse
            # of d^2L/dydot^2, positive definite exactly when L is strictly convex in
            # ydot, the strong Legendre condition for a minimum.
            hess = jax.hessian(lambda py_: ham.H(q, y, pq, py_, args))(py)
        eig = jnp.linalg.eigvalsh((hess + hess.T) / 2)
        scale = jnp.max(jnp.abs(eig))
        ratio = eig[0] / jnp.where(scale > 0, scale, 1.0)
        return eig[0], ratio

    return jax.vmap(one)(zs)


class Verdict(NamedTuple):
    """What the host concludes: whether the test applies, the conjugate times it
    located (empty where it does not apply), the Legendre condition, the verdict
    (`None` where the test does not apply) and its reason in words."""

    applies: bool
    times: np.ndarray
    legendre: bool
    locally_optimal: bool | None
    text: str


def _hessian_name(from_problem: bool) -> str:
    return ("the cost's Hessian in the controls, d^2C/du^2," if from_problem
            else "d^2H/dpy^2")


def second_order_verdict(min_eig, ratio, flows_ok: bool, from_problem: bool, ts,
                         sigma, search) -> Verdict:
    """The verdict from the Legendre eigenvalues (`min_eig`, the smallest met, and
    `ratio`, the smallest over the largest in size), whether the fields' flows
    succeeded, and the test function `sigma` on the sorted times `ts` (or `None` when
    the grid had nothing to search, which rules out degenerate fields). `search()`
    locates the conjugate times; it is called only where the test applies.
    """
    what = _hessian_name(from_problem)
    min_eig, ratio = float(min_eig), float(ratio)
    none = np.zeros((0,))
    legendre = ratio > LEGENDRE_TOLERANCE
    if not flows_ok:
        # As before this module: a failed flow is no verdict of optimality, and its
        # fields (often non-finite) say nothing about the hypotheses either.
        return Verdict(False, none, legendre, False, (
            "No verdict: a flow of the Jacobi fields failed (`result` says why), so "
            "the extremal is not shown locally optimal."))
    if not np.isfinite(ratio):
        return Verdict(False, none, False, None, (
            f"The test does not apply: {what} is not finite along the extremal, so "
            "the strong Legendre condition cannot be checked."))
    if abs(ratio) <= LEGENDRE_TOLERANCE:
        return Verdict(False, none, False, None, (
            "The test does not apply: the strong Legendre condition is degenerate, "
            f"{what} is singular along the extremal (smallest eigenvalue "
            f"{min_eig:.3g}, {ratio:.1e} of the largest in size; the test needs it "
            f"positive definite, above {LEGENDRE_TOLERANCE:.0e} of it). The (q, y) "
            "block of the Jacobi fields may then be singular at every time (it is "
            "for a dummy velocity), and its zeros are no conjugate times. A "
            "Hamiltonian that does not depend, strictly convexly, on every momentum "
            "py (a kinematic problem carried with a dummy velocity, a control that "
            "the cost does not weigh) is outside the classical test: state the "
            "problem without the dummy components to test it."))
    if legendre and sigma is not None:
        after = np.asarray(sigma)[1:][np.asarray(ts)[1:] > ts[0]]
        if after.size and np.all(after < TOUCH_TOLERANCE):
            return Verdict(False, none, True, None, (
                "The test does not apply: the Jacobi fields are degenerate, their "
                "(q, y) block is singular at every point of (t0, t1] (the test "
                f"function sigma_min stays below {TOUCH_TOLERANCE:.0e}, at most "
                f"{float(np.max(after)):.1e}), so its zeros are no isolated conjugate "
                "times. Some direction of (q, y) is moved by no field: a component "
                "that the dynamics never change, whose end value the problem cannot "
                "choose. State the problem without it to test it."))
    times = np.asarray(search(), dtype=float)
    if not legendre:
        return Verdict(True, times, False, False, (
            f"Not locally optimal: the Legendre condition fails, {what} has the "
            f"eigenvalue {min_eig:.3g} < 0 along the extremal (it must be positive "
            "semi-definite at a minimum)."))
    if times.size:
        return Verdict(True, times, True, False, (
            f"Not locally optimal: {times.size} conjugate time(s) on (t0, t1], the "
            f"first at t = {times[0]:.12g}; past it the extremal is no local "
            "minimum."))
    return Verdict(True, times, True, True, (
        "Locally optimal: the strong Legendre condition holds along the extremal "
        f"(smallest eigenvalue {min_eig:.3g}) and no time on (t0, t1] is conjugate "
        "to t0: a strict local minimum for fixed ends."))
