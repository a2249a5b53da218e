"""What a solve of a bounded-control problem reports when its bounds are the cause.

Two failures of a problem with `bounds` come from the bounds themselves, and the
generic codes would send the user the wrong way (`singular_jacobian` advises against
a guess at rest, `nonfinite_state` suspects a singular Hamiltonian):

- **An empty box** (`u_min >= u_max`, or NaN, for some control). Concrete bounds are
  refused with a `ValueError` before anything is compiled (`check_bounds`,
  `check_bounds_at`); bounds traced with their `args` (inside `jax.jit`, or a sweep
  over them) can only be seen when the solve runs: `infeasible_bounds`, whatever the
  root finder said, since nothing it found means anything.
- **Controls at their bounds.** Where every control is at a bound the flow does not
  depend on the costates, so the shooting Jacobian is singular there (the clip
  route), or the costates grow without bound as the barrier's maximiser is pressed
  against the box (the barrier route). End conditions that the bounded controls
  cannot reach in the given time end that way, as does a guess whose costates put
  every control at a bound. When a solve fails with `singular_jacobian` or
  `nonfinite_state` (or, with the default root finder, which damps a singular
  Jacobian and stalls, `shooting_max_steps` or `shooting_diverged`) and its last
  point has every control at a bound at `SATURATED_NODES` of the shooting nodes or
  more, it reports `controls_saturated`,
  whose message names both causes: the test is what the solve saw, not a proof that
  the problem is infeasible. (Where the maximiser is in closed form: the clip route,
  or the barrier of a cost affine in `u`; the barrier's Newton maximiser keeps the
  generic codes.)
"""

import jax
import jax.numpy as jnp

from .._core.results import RESULTS
from .._model.bounds import at_bounds, empty_box
from .._model.problem import cost_is_affine


# The fraction of the shooting nodes at which every control is at a bound, for a
# failure to be reported as `controls_saturated`. (Out of reach, the last point of a
# solve has the controls at a bound everywhere but near its switches: 8 of 9 nodes
# for the double integrator asked to cover twice its reach, one of them at the
# switch.) A guess at rest with zero costates has its controls inside the box.
SATURATED_NODES = 0.5


def bounds_result(problem, ham, nodes, args, result: RESULTS) -> RESULTS:
    """`result`, or what the bounds say of it (module docstring): `infeasible_bounds`
    for an empty box at these `args`, `controls_saturated` for a failure from a point
    whose controls are at their bounds at most `nodes` (the shooting nodes' states).
    `result` unchanged for a problem without bounds (nothing is traced then)."""
    if problem is None or problem.bounds is None:
        return result
    u_min, u_max = problem.control_bounds(args)
    if problem._saturation == "clip" or (problem.quadratic
                                         and cost_is_affine(problem, args)):
        # The maximiser in closed form (clipped, bang-bang, or the affine cost's
        # barrier maximiser): a few operations per node. (Otherwise it is a damped
        # Newton iteration with implicit derivatives, whose second copy in the
        # program cost 1.5-3.5 s of compilation per solve, measured on the double
        # integrator: those failures keep their generic codes.)
        nodes = jax.lax.stop_gradient(nodes)
        at = jax.vmap(lambda z: at_bounds(ham.optimal_controls(z, args), u_min,
                                          u_max))
        saturated = jnp.mean(at(nodes)) >= SATURATED_NODES
        # The default root finder (`GlobalNewton`) damps a singular Jacobian and
        # then stalls: its failure there is `shooting_max_steps` (or diverged).
        generic = ((result == RESULTS.singular_jacobian)
                   | (result == RESULTS.nonfinite_state)
                   | (result == RESULTS.shooting_max_steps)
                   | (result == RESULTS.shooting_diverged))
        result = RESULTS.where(generic & saturated, RESULTS.controls_saturated,
                               result)
    return RESULTS.where(empty_box(u_min, u_max), RESULTS.infeasible_bounds, result)
