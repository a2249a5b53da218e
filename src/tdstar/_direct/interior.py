"""`tdstar.direct` with state constraints and control bounds: interior-point
subproblems.

For a problem with `constraints=g` (`tdstar._model.constraints`) or control `bounds`,
the discrete problem's inequality constraints, `g(q, y) >= 0` and
`u_min <= u <= u_max` at the transcription's quadrature points (the midpoints for
`GaussLegendre(1)`, the Gauss points otherwise: where the running cost is sampled),
are handled as an interior-point method's outer loop does
(Wachter and Biegler 2006, section 2): a sequence of barrier subproblems, the cost plus
`mu b_delta(g)` and `mu b_delta` of the box's relative gaps (`interior_problem`;
`args["delta"]` and `args["delta_u"]`), each solved by `tdstar.direct`'s Newton-KKT
iteration and warm started from the previous one, down the schedule `SCHEDULE` of
`(mu, delta)`: first the relaxed barrier's `delta` shrinks at a fixed `mu` (from the
straight line, which may cross the forbidden set, it pushes the path out), then `mu`.
The last subproblem's solution is the answer, strictly feasible at the quadrature
points, its cost that of the barrier problem (within `O(mu)` of the constrained
discrete optimum); `tdstar.solve_constrained` takes it on to the exact extremal.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .._bvp.bvp import BVP
from .._bvp.solution import Solution
from .._core.checks import is_traced
from .._core.results import ShootingError
from .._model.bounds import check_bounds_at
from .._model.constraints import (
    check_eager,
    check_ends,
    constraint_values,
    count,
    interior_problem,
)


# The subproblems' `(mu, delta / g_scale)`, `g_scale` each component's largest |g|
# at the ends (so that `delta` is measured in each constraint's own units): `delta`
# shrinks first (the path leaves the forbidden set), then `mu`. Measured on the
# sleigh about a disc: each step converges in 4-12 Newton iterations; below
# mu = 1e-4 the multipliers on 64 intervals no longer change and the KKT system
# becomes ill-conditioned (mu = 1e-5 did not converge in 100 iterations).
SCHEDULE = ((1e-1, 2e-3), (1e-2, 2e-4), (1e-2, 2e-6), (3e-3, 2e-6), (1e-3, 2e-7),
            (1e-4, 2e-8))


class NodePath(eqx.Module):
    """`t -> (q, y)` interpolated linearly between a direct solution's nodes: the warm
    start of the next subproblem. (A `Solution` guess would compile its dense output
    of the barrier Hamiltonian for nothing: the nodes are the same.) Its arrays are
    traced, so that one compiled path serves every step."""

    ts: Array
    zs: Array
    nq: int = eqx.field(static=True)
    ny: int = eqx.field(static=True)

    def __call__(self, t):
        z = jax.vmap(lambda c: jnp.interp(t, self.ts, c), in_axes=1)(self.zs)
        return z[:self.nq], z[self.nq:self.nq + self.ny]


def check_constrained_bvp(bvp: BVP, args) -> float:
    """The checks of a BVP with state constraints before anything is solved: the
    constraint's shape and type, and the prescribed ends inside the admissible set.

    **Returns:** `g_scale`, shape `(m,)`: each component's largest `|g_i|` at the
    fully prescribed ends (1 where none or zero).

    **Raises:** `ValueError` naming `constraints`, or the end (`start`, `end`) that
    violates a component; for a BVP with a `terminal_cost`.
    """
    problem = bvp.problem
    if getattr(bvp, "terminal_cost", None) is not None:
        # The subproblems and the touch-point shooting rebuild the BVP without it.
        raise ValueError(
            "A `terminal_cost` together with `constraints` or control `bounds` is not "
            "supported by tdstar.direct's interior-point subproblems (nor by "
            "tdstar.solve_constrained) yet."
        )
    check_bounds_at(problem, args)
    constraints, nq, ny = problem.constraints, problem.nq, problem.ny
    if constraints is None:  # control bounds only
        return np.ones(0)
    m = count(constraints, nq, ny, args)  # shape and type, at trace time
    ends, scale = [], np.zeros(m)
    for name, end in (("start", bvp.start), ("end", bvp.end)):
        mask = end._masks(nq, ny, name)
        values = end._values(nq, ny)
        if not bool(np.all(mask)) or is_traced((values, args)):
            continue
        values = np.asarray(values)
        ends.append((name, values[:nq], values[nq:]))
    check_ends(constraints, ends, args)
    for _, q, y in ends:
        g = np.asarray(constraint_values(constraints, jnp.asarray(q), jnp.asarray(y),
                                         args))
        scale = np.maximum(scale, np.abs(g))
    return np.where(scale > 0, scale, 1.0)


def interior_direct(direct, bvp: BVP, args, *, nodes, guess=None, integrator=None,
                    max_steps=100, tol=1e-11, throw=True, schedule=SCHEDULE,
                    previous=None):
    """The barrier subproblems of `bvp` down `schedule` (module docstring), each
    solved by `direct` (`tdstar.direct`, passed in: it dispatches here).

    **Returns:** `(solution, (mu, delta))`: the last converged subproblem's
    `tdstar.Solution` (with the barrier problem's Hamiltonian and `args` holding its
    `mu` and `delta`) and its weights (each solved to `max(tol, 1e-9)`); the first
    subproblem's failed solution and `None` if that did not converge. With
    `previous` a list, the converged subproblems' solutions are appended to it.

    **Raises:** the `ValueError`s of `check_constrained_bvp`, and
    `tdstar.ShootingError` with `throw=True` if the first subproblem fails.
    """
    check_eager("tdstar.direct", bvp, args)
    args = {} if args is None else dict(args)
    g_scale = check_constrained_bvp(bvp, args)
    interior = BVP(interior_problem(bvp.problem), bvp.t0, bvp.t1, bvp.start, bvp.end)
    nq, ny = bvp.problem.nq, bvp.problem.ny
    options = {} if integrator is None else {"integrator": integrator}
    best, weights = None, None
    # The subproblems' KKT residual stalls at the round-off of the barrier's terms
    # (mu / g up to 1e3 on the sleigh at mu = 1e-4): measured 1e-11 to 1e-12 there,
    # so that a tolerance of 1e-11 failed the last step on some runs. A seed needs
    # no more than 1e-9.
    tol = max(float(tol), 1e-9)
    for mu, delta in schedule:
        a = dict(args, mu=mu, delta=delta * g_scale, delta_u=delta)
        sol = direct(interior, a, nodes=nodes, guess=guess, max_steps=max_steps,
                     tol=tol, throw=False, **options)
        if not bool(sol.converged):
            break
        best, weights = sol, (mu, delta * g_scale)
        if previous is not None:
            previous.append(sol)
        guess = NodePath(sol.ts, sol.zs, nq, ny)
    if best is None and throw:
        raise ShootingError(
            "tdstar.direct with inequality constraints: the first barrier subproblem "
            f"(mu = {schedule[0][0]:g}) did not converge: {sol.result}. What to try: "
            "more `nodes`, or a guess path outside the forbidden set."
        )
    return (sol, None) if best is None else (best, weights)


def interior_solution(direct, bvp: BVP, args, **options) -> Solution:
    """`interior_direct`'s solution alone (what `tdstar.direct` returns)."""
    sol, _ = interior_direct(direct, bvp, args, **options)
    return sol
