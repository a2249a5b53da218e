"""Sensitivities: derivatives of a solution, or of a sweep, with respect to `args`.

By implicit differentiation of the shooting equations (optimistix's
`ImplicitAdjoint`, through `tdstar.solve`'s own root find).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
from jaxtyping import PyTree

from .._bvp.bvp import BVP
from .._bvp.solution import Solution
from .._core.checks import check_instance, check_x64
from .point import solve_from
from .shooting import DEFAULT_ROOT_FINDER, Shooting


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


@eqx.filter_jit
def _sensitivity(shooting, u, args, converged, root_finder, max_steps, batched):
    def one(u, args, converged):
        diff, rest = eqx.partition(args, eqx.is_inexact_array)

        def outputs(d):
            # Newton restarts at the converged unknowns (one iteration), and
            # optimistix's ImplicitAdjoint differentiates the root implicitly:
            # du/da = -(dR/du)^{-1} dR/da, then the cost's and nodes' total
            # derivatives follow by the chain rule.
            sol = solve_from(shooting, u, eqx.combine(d, rest), root_finder,
                              max_steps)
            return sol.cost, sol.zs, sol.ts[-1]

        d_cost, d_zs, d_t1 = jax.jacfwd(outputs)(diff)
        # A point that did not converge has no derivative.
        nan = lambda x: jnp.where(converged, x, jnp.nan)  # noqa: E731
        return Sensitivity(cost=jtu.tree_map(nan, d_cost), zs=jtu.tree_map(nan, d_zs),
                           t1=jtu.tree_map(nan, d_t1))

    if batched:
        return jax.lax.map(lambda x: one(*x), (u, args, converged))
    return one(u, args, converged)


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
    without one), or does not match `bvp`.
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
    return _sensitivity(shooting, u, sol.args, sol.converged, root_finder,
                        int(max_steps), batched)
