"""The batch of `tdstar.sweep`: which leaves of `args` are swept, a batch of guesses
for independent solves, and the points solved, back as one batched `Solution`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu

from .._bvp.solution import Solution
from .._core.checks import traced_args
from .._core.results import RESULTS
from .._core.tracing import persistent_jit
from .._shooting.cost_error import cost_error
from .._shooting.point import Point


def split_args(args, in_axes, interpolated: bool):
    """Split `args` into the swept leaves (leading axis) and the fixed ones.

    `interpolated`: whether the sweep interpolates between values (continuation), so
    that the swept leaves must be floating point. Returns `(dyn, fixed, batch)`: two
    pytrees like `args` (`None` where the other has the leaf) and the sweep's size.
    """
    is_none = lambda x: x is None  # noqa: E731
    try:
        axes = jtu.tree_map(
            lambda ax, sub: jtu.tree_map(lambda _: ax, sub), in_axes, args,
            is_leaf=is_none,
        )
    except ValueError as e:
        raise ValueError(
            "`in_axes` must be 0, None, or a pytree prefix of `args` with leaves 0 or "
            f"None (as for `jax.vmap`); got {in_axes!r} for args {args!r}."
        ) from e
    for ax in jtu.tree_leaves(axes, is_leaf=is_none):
        if ax not in (0, None):
            raise ValueError(
                f"`in_axes` leaves must be 0 (swept) or None (fixed); got {ax!r}."
            )
    paths_axes = jtu.tree_leaves_with_path(axes, is_leaf=is_none)
    leaves = jtu.tree_leaves(args, is_leaf=is_none)
    treedef = jtu.tree_structure(args, is_leaf=is_none)
    dyn, fixed, sizes = [], [], {}
    for (path, ax), leaf in zip(paths_axes, leaves):
        name = "args" + jtu.keystr(path)
        if ax == 0 and leaf is not None:
            x = jnp.asarray(leaf)
            if x.ndim == 0:
                raise ValueError(
                    f"`{name}` is swept (in_axes 0) but is a scalar: give it a leading "
                    "axis of parameter values, or `in_axes=None` for it to be fixed."
                )
            if interpolated and not jnp.issubdtype(x.dtype, jnp.floating):
                raise ValueError(
                    f"`{name}` has dtype {x.dtype}; continuation interpolates between "
                    "values, so swept leaves must be floating point."
                )
            if jnp.issubdtype(x.dtype, jnp.floating):
                x = x.astype(float)
            sizes[name] = x.shape[0]
            dyn.append(x)
            fixed.append(None)
        else:
            dyn.append(None)
            fixed.append(traced_args(leaf))
    if not sizes:
        raise ValueError(
            "`args` has nothing to sweep over: give at least one array leaf with a "
            "leading axis of parameter values (e.g. `{'kappa': jnp.linspace(0.5, 0.01, "
            "100)}`), swept by `in_axes=0`."
        )
    if len(set(sizes.values())) != 1:
        raise ValueError(
            "The swept leaves of `args` must share their leading axis; got sizes "
            + ", ".join(f"{k}: {v}" for k, v in sizes.items()) + "."
        )
    batch = next(iter(sizes.values()))
    if batch == 0:
        raise ValueError("`args` has zero parameter values to sweep over.")
    return (jtu.tree_unflatten(treedef, dyn), jtu.tree_unflatten(treedef, fixed),
            batch)


def batched_guess(bvp, guess, ts, segments, batch):
    """Node states of a batch of guesses, shape (batch, segments + 1, 2n), or None."""
    n2 = 2 * bvp.n
    if isinstance(guess, Solution) and jnp.ndim(guess.zs) == 3:
        zs = guess.zs
        # A free final time's batch brings its own horizons: only the segments count.
        if zs.shape[1:] != (segments + 1, n2) or not (bvp.free_time or bool(
            jnp.all(guess.ts == ts[None])
        )):
            raise ValueError(
                f"A batched `guess` Solution must be on this sweep's {segments} "
                f"segments; got node states of shape {zs.shape[1:]}."
            )
    elif eqx.is_array_like(guess) and jnp.ndim(guess) == 3:
        zs = jnp.asarray(guess, dtype=float)
        if zs.shape[1:] != (segments + 1, n2):
            raise ValueError(
                "A batched array `guess` must have shape (batch, segments + 1, "
                f"2 (nq + ny)) = ({batch}, {segments + 1}, {n2}); got {zs.shape}."
            )
    else:
        return None
    if zs.shape[0] != batch:
        raise ValueError(
            f"`guess` holds {zs.shape[0]} guesses but `args` sweeps over {batch} "
            "values."
        )
    return zs


def _nonfinite_as_state(points: Point) -> Point:
    """A point whose root finder met non-finite unknowns, read as every other
    non-finite point is: `RESULTS.nonfinite_state`, NaN cost, residual and end state.

    `optimistix.root_find` stops with its `nonfinite` code, without evaluating
    anything, at unknowns that are not finite (a NaN `guess`, or the tangent
    predictor towards a NaN parameter value): its loop's values are then the zeros
    it starts from, a cost and residual of 0.0 that no solve computed. A NaN
    parameter value otherwise reaches the flows (the other predictors, independent
    solves) and reads `nonfinite_state` with NaN cost: now in every mode. (The
    unknowns `u` are kept: they are the non-finite ones the solve was given.)
    """
    bad = points.result == RESULTS.nonfinite
    nan = lambda x: jnp.where(bad, jnp.nan, x)  # noqa: E731
    return Point(
        u=points.u, result=RESULTS.where(bad, RESULTS.nonfinite_state, points.result),
        iterations=points.iterations, residual=nan(points.residual),
        cost=nan(points.cost), end=nan(points.end),
    )


# Compiled: op by op (the vmapped node times and states, the Hamiltonian's leaves
# broadcast) it cost a sizeable fraction of a short sweep's compiled solves
# (BENCHMARKS.md, bench_bounds).
@persistent_jit
def to_solution(shooting, points: Point, dyn, fixed, batch) -> Solution:
    points = jax.vmap(_nonfinite_as_state)(points)
    nodes = jax.vmap(shooting.nodes)(points.u)
    zs = jnp.concatenate([nodes, points.end[:, None]], axis=1)
    # Per point: for a free final time each has its own horizon.
    ts = jax.vmap(shooting.node_times)(points.u)

    def broadcast(x):
        if not eqx.is_array_like(x):
            return x  # a function inside a user's Hamiltonian
        return jnp.broadcast_to(jnp.asarray(x), (batch,) + jnp.shape(x))

    # Every array gets the leading batch axis, as `jax.vmap` would give: then
    # `jax.tree.map(lambda x: x[i], sol)` is point i's Solution, and the batch can
    # itself be vmapped over.
    ham = jtu.tree_map(broadcast, shooting.bvp.hamiltonian)
    fixed_b = jtu.tree_map(broadcast, fixed)

    # Each point's cost error, as `tdstar.solve` estimates it (issue 32), in this
    # program: one finer pass over every point's segments.
    def error(u, d, cost):
        return cost_error(shooting.bvp, shooting.integrator, shooting.steps,
                          shooting.nodes(u), shooting.node_times(u),
                          eqx.combine(d, fixed), cost)

    errors = jax.vmap(error)(points.u, dyn, points.cost)
    return Solution(
        converged=points.result == RESULTS.successful,
        result=points.result,
        iterations=points.iterations,
        residual=points.residual,
        cost=points.cost,
        ts=ts,
        zs=zs,
        hamiltonian=ham,
        args=eqx.combine(dyn, fixed_b),
        integrator=shooting.integrator,
        steps=shooting.steps,
        cost_error=errors,
    )
