"""Sensitivities: derivatives of a solution, or of a sweep, with respect to `args`.

By implicit differentiation of the shooting equations (optimistix's
`ImplicitAdjoint`, through `tdstar.solve`'s own root find).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import PyTree

from .._bvp.bvp import BVP
from .._bvp.solution import Solution
from .._core.checks import check_instance, check_x64
from .._core.tracing import persistent_jit
from .defaults import DEFAULT_ROOT_FINDER
from .point import solve_from
from .shooting import plain_residual, Shooting


class Sensitivity(eqx.Module):
    """Derivatives of a solution with respect to its `args` (`tdstar.sensitivity`).

    **Attributes:** each a pytree with the structure of `args` (derivatives with
    respect to its floating-point leaves; `None` for the others), with a leading batch
    axis for a sweep:

    - `cost`: `d cost / d args`; for a scalar leaf such as `kappa`, shape `()` per
        point.
    - `zs`: `d zs / d args`, shape `(segments + 1, 2 (nq + ny)) + leaf shape` per
        point. The initial costates' derivatives are `zs[..., 0, nq + ny:]`. (For a
        free final time the nodes move with `t1`: these are the total derivatives of
        the states at the moving nodes `t0 + s_k T`.)
    - `t1`: `d t1 / d args`, the derivative of the final time: for a free final
        time (`tdstar.FreeTime`) `dT/d args` by implicit differentiation; zero for a
        fixed one.
    """

    cost: PyTree
    zs: PyTree
    t1: PyTree


@persistent_jit
def _sensitivity(shooting, u, args, converged, reached, root_finder, max_steps,
                 batched):
    def one(u, args, converged, reached):
        diff, rest = eqx.partition(args, eqx.is_inexact_array)

        def outputs(d):
            # Newton restarts at the converged unknowns (one iteration), and
            # optimistix's ImplicitAdjoint differentiates the root implicitly:
            # du/da = -(dR/du)^{-1} dR/da, then the cost's and nodes' total
            # derivatives follow by the chain rule.
            sol = solve_from(shooting, u, eqx.combine(d, rest), root_finder,
                              max_steps)
            return sol.cost, sol.zs, sol.ts[-1]

        def derivatives(diff):
            d_cost, d_zs, d_t1 = jax.jacfwd(outputs)(diff)
            return Sensitivity(cost=d_cost, zs=d_zs, t1=d_t1)

        def nan(diff):
            return jtu.tree_map(lambda x: jnp.full(x.shape, jnp.nan, x.dtype),
                                jax.eval_shape(derivatives, diff))

        # The residual of these equations at the solution given: a solution of
        # another problem (`tdstar.sensitivity(bvp, sol)` with the wrong `bvp`) has
        # its root elsewhere, and its derivative would be the other root's. The
        # solve stopped at its tolerances (Newton's: 1e-8 relative) and the same
        # equations at the same unknowns give the same residual: anything far above
        # is another problem.
        residual = jnp.max(jnp.abs(plain_residual(u, args, shooting)))
        matches = residual <= jnp.maximum(100 * reached, 1e-6)
        # A point that did not converge, or does not solve these equations, has no
        # derivative: it is not differentiated at all (its implicit linear solve
        # would fail, and lineax raises for a non-finite solution, which would take
        # a sweep's good points with it), and gets NaN.
        sens = jax.lax.cond(converged & matches, derivatives, nan, diff)
        return sens, jnp.where(converged, residual, 0.0)

    if batched:
        return jax.lax.map(lambda x: one(*x), (u, args, converged, reached))
    return one(u, args, converged, reached)


def sensitivity(
    bvp: BVP,
    sol: Solution,
    *,
    root_finder=None,
    max_steps: int = 64,
) -> Sensitivity:
    """The derivatives of the cost, node states and final time with respect to
    `args`.

    By implicit differentiation of the shooting equations `R(u, args) = 0` at the
    solution: `du/dargs = -(dR/du)^{-1} dR/dargs` (optimistix's `ImplicitAdjoint`
    through `tdstar.solve`'s root find, restarted at the converged unknowns), then the
    chain rule through the cost's quadrature and the last segment's flow. The same as
    `jax.jacfwd` of `tdstar.solve(...).cost` with respect to `args`.

    **Arguments:**

    - `bvp`: the problem `sol` solves.
    - `sol`: a `tdstar.Solution` from `tdstar.solve`, or a batched one from
        `tdstar.sweep` (then the derivatives have a leading batch axis).
    - `root_finder`, `max_steps`: for the restarted root find; default
        `tdstar.solve`'s default (`optimistix.Newton`).

    **Returns:** a `tdstar.Sensitivity` with `cost`, `zs` and `t1` (for a free final
    time, `dT/d args`), pytrees like `args`.
    Points that did not converge get `nan`.

    **Raises:** `ValueError` if `sol` has no Hamiltonian or integrator (loaded
    without one), does not match `bvp`'s sizes, or is not a solution of `bvp`
    (its shooting residual under `bvp`, at a converged point, is more than 100 times
    the one the solve reached, and above 1e-6: another Hamiltonian, other times or
    other boundary values).
    """
    check_x64("tdstar.sensitivity")
    check_instance("bvp", bvp, BVP, "tdstar.BVP")
    check_instance("sol", sol, Solution, "tdstar.Solution")
    if sol.hamiltonian is None or sol.integrator is None:
        raise ValueError(
            "`sol` has no Hamiltonian or integrator (loaded with "
            "`tdstar.load(path)`?): load it with its Hamiltonian."
        )
    batched = jnp.ndim(sol.zs) == 3
    n2 = 2 * bvp.n
    if jnp.shape(sol.zs)[-1] != n2:
        raise ValueError(
            f"`sol` has states of size {jnp.shape(sol.zs)[-1]}, but `bvp` has "
            f"2 (nq + ny) = {n2}."
        )
    segments = jnp.shape(sol.ts)[-1] - 1
    if root_finder is None:
        root_finder = DEFAULT_ROOT_FINDER
    shooting = Shooting(bvp, sol.integrator, sol.steps, int(segments))
    unknowns = jax.vmap(shooting.unknowns) if batched else shooting.unknowns
    u = unknowns(sol.zs[..., :-1, :], sol.ts[..., -1] - sol.ts[..., 0])
    sens, residual = _sensitivity(shooting, u, sol.args, sol.converged, sol.residual,
                                  root_finder, int(max_steps), batched)
    reached = jnp.where(sol.converged, sol.residual, 0.0)
    mismatch = np.asarray(residual > jnp.maximum(100 * reached, 1e-6))
    if np.any(mismatch):
        worst = float(jnp.max(residual))
        raise ValueError(
            "`sol` does not solve `bvp`: the shooting residual of `bvp` at `sol` is "
            f"{worst:.3e} (the solve reached {float(jnp.max(reached)):.3e}). Pass the "
            "BVP that `sol` was solved for (same Hamiltonian, times and boundary "
            "values)."
        )
    return sens
