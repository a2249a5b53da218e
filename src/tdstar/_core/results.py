"""The result codes of every tdstar entry point.

`RESULTS` extends diffrax's enumeration (which itself extends optimistix's and
lineax's), so that a result coming back from an inner `diffrax.diffeqsolve` or
`optimistix.root_find` can be promoted into it without translation
(`RESULTS.promote(inner.result)`), and every message a user may see says what
happened and what to try.
"""

import diffrax as dfx
import jax.numpy as jnp
import jax.tree_util as jtu


class RESULTS(dfx.RESULTS):  # pyright: ignore[reportGeneralTypeIssues]
    successful = ""
    stage_solve_failed = (
        "The implicit stage equations of a symplectic integrator did not converge to "
        "round-off within the allowed iterations. The step is too large for the "
        "local stiffness of the Hamiltonian vector field: try more `steps`, or an "
        "adaptive integrator such as `tdstar.Adaptive(diffrax.Dopri8())`."
    )
    nonfinite_state = (
        "The state is non-finite (inf or nan): it started so (a NaN initial state, "
        "guess or parameter), or became so during the integration, where the "
        "Hamiltonian is probably singular on the path (for example a trajectory "
        "through the centre of the obstacle's navigation function) or the integration "
        "blew up. Try another initial state or guess, more steps, or a tighter "
        "tolerance."
    )
    shooting_max_steps = (
        "The shooting root finder reached `max_steps` without matching the boundary "
        "conditions. Try more `segments`, a better `guess` (a path or a previous "
        "Solution), a globalised root finder (`optimistix.LevenbergMarquardt` or "
        "`optimistix.Dogleg`), or continuation from an easier problem "
        "(`tdstar.sweep`)."
    )
    shooting_diverged = (
        "The shooting Newton iteration diverged. The guess is too far from a solution: "
        "try more `segments`, a better `guess`, `optimistix.LevenbergMarquardt`, or "
        "continuation from an easier problem (`tdstar.sweep`)."
    )
    singular_jacobian = (
        "The shooting Jacobian is singular (or not finite), so Newton's step is "
        "undefined. A common cause is a guess at rest for a nonholonomic system: with "
        "zero velocities the flow's Jacobian loses rank in the constrained directions. "
        "Give the guess velocities consistent with the path (a callable `guess` "
        "`t -> (q, y)` with `y` the path's adapted velocities), or use "
        "`optimistix.LevenbergMarquardt(rtol, atol)`, whose damped steps tolerate a "
        "singular Jacobian."
    )
    invalid_interval = (
        "The time interval is invalid: `t0` and `t1` must be finite with `t1 > t0`. "
        "(This is checked when the problem is built with concrete times; this code "
        "appears when they were traced, inside `jax.jit`.)"
    )
    arc_order_lost = (
        "Multi-arc shooting converged to arcs of which one has a duration that is not "
        "positive: the junctions changed order, so the structure given (or read off "
        "the guess) is not that of this extremal. Start from a guess closer to the "
        "bounded problem (a smaller `epsilon` of the homotopy) or give another "
        "`structure`."
    )
    nonpositive_horizon = (
        "The free final time converged to a horizon T = t1 - t0 that is not positive "
        "(or not finite): the shooting equations have a root there, but it is no "
        "trajectory forward in time. Start from another `tdstar.FreeTime(guess)` (or "
        "a guess Solution closer to the expected motion), check that the running "
        "cost does not vanish (a minimum-time problem needs `L = 1 + ...`), or "
        "continue in a parameter from a problem whose optimal horizon is known."
    )

    continuation_step_rejected = (
        "A continuation step was rejected: even with a Jacobian fresh from the "
        "previous iterate, the Newton iteration from the predictor contracted too "
        "slowly (Deuflhard's monotonicity test), so the step towards this value was "
        "halved until `Continuation(max_halvings=...)` was spent. The solutions change "
        "fast here, or a fold (turning point) is near: give a finer sequence of "
        "values, raise `max_halvings`, try another `predictor`, or raise "
        "`ContinuationNewton(max_contraction=...)`."
    )
    arclength_step_failed = (
        "An arclength continuation step failed at every step size down to "
        "`Arclength(ds_min=...)`: even from a short predictor along the tangent, the "
        "corrector's Newton iteration contracted too slowly. The branch ends here "
        "(a sharp turn, or a singular point the tangent cannot pass): lower `ds_min` "
        "or `ds_max`, or raise `ContinuationNewton(max_contraction=...)`."
    )
    branch_ended = (
        "Not a point of the branch: the arclength continuation had ended before it "
        "(the parameter left [p_min, p_max], or a step failed down to `ds_min`). "
        "Outside `jax.jit`, `tdstar.sweep` returns only the branch's points."
    )
    sweep_interrupted = (
        "Not solved: the sweep was interrupted (Ctrl-C, a `KeyboardInterrupt`) "
        "before this point's chunk finished. The finished points are those of "
        "`tdstar.SweepInterrupted`'s `solution` before it (`error.finished` of "
        "them): sweep the remaining values, in continuation from the last converged "
        "point as `guess`."
    )
    controls_saturated = (
        "The shooting failed (a singular Jacobian, a non-finite flow, or a root finder "
        "that stalled) with every "
        "control at one of its bounds at most shooting nodes: where the controls are "
        "at their bounds the flow does not depend on the costates, so Newton's step "
        "is undefined there. The usual cause is end conditions that the bounded "
        "controls cannot reach in this time, and then the problem has no solution: "
        "widen `bounds`, lengthen the horizon, or solve for the shortest time with "
        "`tdstar.FreeTime`. If they can be reached, start from a guess whose controls "
        "lie inside the box (the solution with wider bounds, followed with "
        "`tdstar.sweep` as they narrow)."
    )
    infeasible_bounds = (
        "The control bounds are empty at these `args`: `u_min >= u_max` (or NaN) for "
        "some control of `bounds(args)`, so the maximum condition has no solution "
        "and what the solve returned means nothing. (With concrete bounds this is a "
        "`ValueError` before anything is compiled; this code appears where the "
        "bounds were traced: inside `jax.jit`, or in a sweep over their `args`.)"
    )
    not_regular = (
        "The problem is not regular: the Hessian d^2L/dydot^2 of its Lagrangian is "
        "singular at the guess, so the Legendre map pA = dL/dydot^A cannot be "
        "inverted (paper, section 4.3): neither the Hamiltonian nor the discrete "
        "problem's costates are defined. Every control must enter the cost with a "
        "non-singular Hessian. (Outside `jax.jit` this is a `ValueError` before the "
        "result is returned; this code appears where the values were traced.)"
    )
    state_constraint_unsolved = (
        "The state-constrained extremal was not found: the interior-penalty seed shows "
        "a boundary arc that `tdstar.solve_constrained` does not solve (two "
        "components active on overlapping intervals, an order above 3, or control "
        "bounds with it), or the solution with the seed's touch points and boundary "
        "arcs crosses the boundary between them or has a negative touch multiplier. "
        "The seed (`.seed`, the barrier problem's solution at "
        "the smallest `mu`) is the best answer available: feasible at its "
        "quadrature points, its cost within O(mu) and O(h^2) of the constrained one."
    )


class IntegrationError(RuntimeError):
    """Raised by `tdstar.flow` and `tdstar.integrate(..., throw=True)` when the
    integration fails, outside `jax.jit`; its message is the result's, with what to
    try. (Inside a user's `jit` the same failure raises equinox's runtime error with
    the result's message: there are no concrete numbers to report.)"""


class ShootingError(RuntimeError):
    """Raised by `tdstar.solve(..., throw=True)` when the solve fails."""


def result_code(result: RESULTS):
    """The integer code of a `RESULTS` item (or batch of them), for saving to a file.

    A `RESULTS` item is a pytree with one integer leaf; reading it as a leaf keeps us
    off equinox's private attribute."""
    (code,) = jtu.tree_leaves(result)
    return code


def result_from_code(code) -> RESULTS:
    """The `RESULTS` item with the integer `code` (the inverse of `result_code`)."""
    return jtu.tree_map(lambda _: jnp.asarray(code), RESULTS.successful)


def result_at(result: RESULTS, index) -> RESULTS:
    """Entry `index` of a batch of `RESULTS` items."""
    return jtu.tree_map(lambda code: code[index], result)


def first_failure_among(results: RESULTS) -> RESULTS:
    """The first non-successful item of a batch of `RESULTS` (e.g. one per segment),
    else `successful`."""
    ok = jnp.all(results == RESULTS.successful)
    first = jnp.argmax(~(results == RESULTS.successful))
    return RESULTS.where(ok, RESULTS.successful, result_at(results, first))
