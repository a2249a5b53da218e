"""One parameter value's outcome, what every sweep mode computes per point."""

import equinox as eqx
import jax.numpy as jnp
import jax.tree_util as jtu
from jaxtyping import Array, Float, Int

from .._bvp.solution import Solution
from .._core.results import RESULTS
from .shooting import compiled_solve, Shooting


class Point(eqx.Module):
    """The outcome of solving at one parameter value (the rows of the Solution)."""

    u: Float[Array, " nu"]  # the shooting unknowns
    result: RESULTS
    iterations: Int[Array, ""]
    residual: Float[Array, ""]
    cost: Float[Array, ""]
    end: Float[Array, " n2"]  # the end state of the last segment's flow


def empty_point(shooting: Shooting, nu: int) -> Point:
    """A placeholder of the right shapes (the initial carry of a loop)."""
    return Point(
        u=jnp.zeros(nu), result=RESULTS.successful, iterations=jnp.asarray(0),
        residual=jnp.asarray(jnp.inf), cost=jnp.asarray(jnp.nan),
        end=jnp.zeros(2 * shooting.bvp.n),
    )


def solve_from(shooting: Shooting, u0, args, root_finder, max_steps) -> Solution:
    """`tdstar.solve`'s compiled solve, started from the shooting unknowns `u0`."""
    nodes = shooting.nodes(u0)
    # A free final time's solve starts from the FreeTime guess: `u0`'s horizon.
    shooting = shooting.with_horizon(shooting.horizon(u0))
    # `compiled_solve` takes node states (the last row, the end state, is not an
    # unknown).
    return compiled_solve(shooting, jnp.concatenate([nodes, nodes[-1:]]), args,
                          root_finder, max_steps)


def point_from_solution(shooting: Shooting, sol: Solution) -> Point:
    return Point(
        u=shooting.unknowns(sol.zs[:-1], sol.ts[-1] - sol.ts[0]),
        result=sol.result,
        iterations=sol.iterations,
        residual=sol.residual,
        cost=sol.cost,
        end=sol.zs[-1],
    )


def tree_select(pred, a, b):
    """`jnp.where(pred, a, b)` leaf by leaf."""
    return jtu.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)
