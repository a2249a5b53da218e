"""Parameter sweeps and continuation: one boundary-value problem over many `args`.

The paper chooses the obstacle strength `kappa` by solving for several values and
comparing costs (section 3.3); users of indirect methods live on continuation, since the
hardest part of shooting is the initial guess and a path of solutions from an easy
problem to a hard one is how they get it. `sweep` solves a `tdstar.BVP` for every value
of a parameter passed in `args` (any pytree of arrays with a common leading axis), in
one compiled call, and returns one `tdstar.Solution` with a leading batch axis:

- `mode="continuation"` (default): natural-parameter continuation along the values in
  the order given, in one `lax.scan`. Each solve starts from a predictor built from the
  previous solutions (polynomial extrapolation in the arc length of the parameter
  path, or the tangent from the implicit derivative), and the Newton iteration keeps
  its Jacobian from one value to the next, recomputing it only when the iteration
  contracts slowly (`ContinuationNewton`). A step that fails is halved towards the
  failing value and retried, up to `max_halvings` times.
- `mode="map"`: independent solves from one guess (or a batch of guesses), one after
  another on each device (`lax.map`).
- `mode="vmap"`: the same independent solves, vectorised with `jax.vmap`.

`map` and `vmap` shard the batch over all devices (`jax.shard_map` over a
`jax.sharding.Mesh`), padding it to a multiple of the device count and dropping the
padding from the result.

Every inner solve runs with `throw=False`: a failing point gets its own result code and
never aborts the sweep nor disturbs its neighbours.

`sensitivity` gives the derivatives of the cost and of the node states with respect to
`args` by implicit differentiation of the shooting equations (optimistix's
`ImplicitAdjoint`, through `tdstar.solve`'s own root find), for one solution or along a
sweep.
"""

import math
import sys
import time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.tree_util as jtu
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Float, Int, PyTree

from ._custom_types import Args
from ._results import RESULTS
from ._shooting import (
    BVP,
    DEFAULT_ROOT_FINDER,
    DEFAULT_SEGMENTS,
    DEFAULT_STEPS,
    ShootingError,
    Solution,
    final_pass,
    guess_nodes,
    plain_residual,
    prepare_guess,
    shooting_residual,
    result_from_value,
    Shooting,
    compiled_solve,
)
from ._integrate import (
    AbstractIntegrator,
    check_integrator,
    GaussLegendre,
)
from ._misc import check_int, check_x64, is_traced, traced_args

MODES = ("continuation", "map", "vmap")
# The degree of each predictor's polynomial extrapolation (the tangent is apart).
_PREDICTOR_DEGREE = {"none": 0, "secant": 1, "quadratic": 2, "cubic": 3, "quartic": 4,
                     "tangent": 0}
PREDICTORS = tuple(_PREDICTOR_DEGREE)
_HISTORY = 1 + max(_PREDICTOR_DEGREE.values())
_BATCH = "batch"  # the mesh axis the sweep is sharded over


# ---------------------------------------------------------------------------------
# The continuation root finder.
# ---------------------------------------------------------------------------------


class ContinuationNewton(eqx.Module):
    """Newton's method with a Jacobian carried from one parameter value to the next.

    The default root finder of `tdstar.sweep`. Along a continuation path the shooting
    Jacobian changes little from one value to the next, and computing it (forward-mode
    autodiff through every segment) costs about two residual evaluations. This method
    reuses the previous point's factorised Jacobian (a chord iteration) and recomputes
    it at the current iterate only when the iteration contracts slowly,
    `|du_k| > refresh |du_(k-1)|` (for independent solves it starts with a Jacobian at
    the guess). In continuation, a step whose Newton iteration, with a Jacobian fresh
    from the previous iterate, still contracts by less than `max_contraction` is
    rejected (and halved by `tdstar.sweep`): the monotonicity test of Deuflhard's
    continuation methods (P. Deuflhard, "Newton Methods for Nonlinear Problems",
    Springer 2004, section 5.1), which keeps the iteration from jumping to another
    branch of solutions.

    Convergence: the unknowns `u` are accepted when the correction the iteration
    would apply next, `du = J~^{-1} R(u)`, is below `atol + rtol |u|` componentwise:
    an estimate of the error of `u` itself, so the residual and cost reported are
    those computed at the returned unknowns, and a predictor already within tolerance
    costs one residual evaluation (`iterations = 0`). `iterations` counts the
    corrections applied. With the default tolerances the unknowns agree with
    `tdstar.solve`'s to ~1e-11 on the obstacle problem, and the reported residual is
    ~1e-11 (Newton's last quadratic step takes `solve`'s to ~1e-14).

    **Arguments:**

    - `rtol`, `atol`: the tolerances on the unknowns (default `1e-12`).
    - `refresh`: the contraction rate above which the Jacobian is recomputed.
    - `max_contraction`: the contraction rate above which a step is rejected.

    It uses no lineax (the linear algebra is `jax.scipy.linalg`'s LU), so it runs
    inside `jax.shard_map`, where optimistix's root finders currently cannot.

    **Raises:** `ValueError` unless `0 < refresh <= max_contraction < 1` and the
    tolerances are positive.
    """

    rtol: float = 1e-12
    atol: float = 1e-12
    refresh: float = 0.1
    max_contraction: float = 0.5

    def __check_init__(self):
        if not (self.rtol > 0 and self.atol > 0):
            raise ValueError(
                f"`rtol` and `atol` must be positive; got rtol={self.rtol!r}, "
                f"atol={self.atol!r}."
            )
        if not 0 < self.refresh <= self.max_contraction < 1:
            raise ValueError(
                "Need 0 < `refresh` <= `max_contraction` < 1; got "
                f"refresh={self.refresh!r}, max_contraction={self.max_contraction!r}."
            )


# ---------------------------------------------------------------------------------
# One point: what every mode computes per parameter value.
# ---------------------------------------------------------------------------------


class _Point(eqx.Module):
    """The outcome of solving at one parameter value (the rows of the Solution)."""

    u: Float[Array, " nu"]  # the shooting unknowns
    result: RESULTS
    iterations: Int[Array, ""]
    residual: Float[Array, ""]
    cost: Float[Array, ""]
    end: Float[Array, " n2"]  # the end state of the last segment's flow


def _factorised_jacobian(shooting: Shooting, u, args):
    # `shooting_residual`'s custom JVP gives the exact block Jacobian (one forward pass with
    # 2n tangents per segment), so jacfwd here is the exact shooting matrix.
    jac = jax.jacfwd(lambda u_: shooting_residual(u_, args, shooting))(u)
    return jsl.lu_factor(jac)


class _NewtonState(eqx.Module):
    u: Array
    k: Array
    age: Array  # corrections applied since the Jacobian was computed
    lu: Array
    piv: Array
    have_lu: Array
    du_norm: Array  # scaled norm of the last correction
    stop: Array
    point: _Point
    polished: Array  # u - du at the last iterate: the predictor's data


def _continuation_newton(
    shooting, method: ContinuationNewton, u0, args, lu, piv, have_lu, guarded,
    max_steps,
):
    """Solve from `u0` with a carried (possibly stale) factorised Jacobian.

    Returns the `_Point` and the factorisation to carry on. `guarded` turns on the
    rejection of slowly contracting steps (off for a cold start from a user's guess,
    where Newton may well need a few poorly contracting iterations).
    """

    def scaled(du, u):
        return jnp.max(jnp.abs(du) / (method.atol + method.rtol * jnp.abs(u)))

    def body(s: _NewtonState):
        R, cost, ends, result = final_pass(shooting, shooting.nodes(s.u), args)
        healthy = result == RESULTS.successful
        du = jsl.lu_solve((s.lu, s.piv), R)
        norm = scaled(du, s.u)
        rate = norm / s.du_norm
        # The correction `du = J~^{-1} R(u)` estimates the error of `u` itself (to
        # first order, for a Jacobian approximation J~ under which the iteration
        # contracts): `u` is accepted, with the residual and cost just computed at it,
        # when that estimate is within tolerance. So a good predictor costs a single
        # evaluation.
        small = healthy & s.have_lu & (norm <= 1)
        # Deuflhard's monotonicity test: the Jacobian is fresh from the previous
        # iterate, yet the simplified Newton correction did not shrink enough.
        reject = (
            guarded & healthy & ~small & (s.k >= 1) & (s.age == 1)
            & ~(rate <= method.max_contraction)
        )
        refresh = (
            healthy & ~small & ~reject
            & (~s.have_lu | ((s.k >= 1) & ~(rate <= method.refresh)))
        )

        def fresh(_):
            lu_, piv_ = _factorised_jacobian(shooting, s.u, args)
            return lu_, piv_, jsl.lu_solve((lu_, piv_), R)

        # Outside vmap only one branch runs: the Jacobian is paid for only when needed.
        lu_, piv_, du = jax.lax.cond(
            refresh, fresh, lambda _: (s.lu, s.piv, du), None
        )
        norm = jnp.where(refresh, scaled(du, s.u), norm)
        converged = small | (refresh & (norm <= 1))
        out_of_steps = healthy & ~converged & (s.k >= max_steps)
        result = RESULTS.where(
            healthy,
            RESULTS.where(
                reject,
                RESULTS.shooting_diverged,
                RESULTS.where(
                    out_of_steps, RESULTS.shooting_max_steps, RESULTS.successful
                ),
            ),
            result,
        )
        stop = converged | ~healthy | reject | out_of_steps
        point = _Point(
            u=s.u, result=result, iterations=s.k, residual=jnp.max(jnp.abs(R)),
            cost=cost, end=ends[-1],
        )
        return _NewtonState(
            u=jnp.where(stop, s.u, s.u - du),
            k=s.k + jnp.where(stop, 0, 1),
            age=jnp.where(refresh, 0, s.age) + 1,
            lu=lu_,
            piv=piv_,
            have_lu=s.have_lu | refresh,
            du_norm=norm,
            stop=stop,
            point=point,
            polished=s.u - du,
        )

    init = _NewtonState(
        u=u0,
        k=jnp.asarray(0),
        age=jnp.asarray(2),  # a carried Jacobian is stale
        lu=lu,
        piv=piv,
        have_lu=jnp.asarray(have_lu),
        du_norm=jnp.asarray(jnp.inf, u0.dtype),
        stop=jnp.asarray(False),
        point=_Point(
            u=u0, result=RESULTS.successful, iterations=jnp.asarray(0),
            residual=jnp.asarray(jnp.inf, u0.dtype),
            cost=jnp.asarray(jnp.nan, u0.dtype), end=jnp.zeros(2 * shooting.bvp.n),
        ),
        polished=u0,
    )
    final = jax.lax.while_loop(lambda s: ~s.stop, body, init)
    return final.point, final.lu, final.piv, final.polished


def _solve_from(shooting: Shooting, u0, args, root_finder, max_steps) -> Solution:
    """`tdstar.solve`'s compiled solve, started from the shooting unknowns `u0`."""
    nodes = shooting.nodes(u0)
    # `compiled_solve` takes node states (the last row, the end state, is not an unknown).
    return compiled_solve(shooting, jnp.concatenate([nodes, nodes[-1:]]), args, root_finder,
                  max_steps)


def _point_from_solution(shooting: Shooting, sol: Solution) -> _Point:
    return _Point(
        u=shooting.unknowns(sol.zs[:-1]),
        result=sol.result,
        iterations=sol.iterations,
        residual=sol.residual,
        cost=sol.cost,
        end=sol.zs[-1],
    )


def _identity_lu(nu):
    return jnp.eye(nu), jnp.arange(nu, dtype=jnp.int32)


def _independent_point(shooting, method, u0, args, max_steps) -> _Point:
    if isinstance(method, ContinuationNewton):
        lu, piv = _identity_lu(u0.shape[0])
        point, _, _, _ = _continuation_newton(
            shooting, method, u0, args, lu, piv, False, False, max_steps
        )
        return point
    return _point_from_solution(
        shooting, _solve_from(shooting, u0, args, method, max_steps)
    )


# ---------------------------------------------------------------------------------
# Independent solves: map or vmap, sharded over devices.
# ---------------------------------------------------------------------------------


def _local_independent(shooting, method, fixed, max_steps, mode, u0, dyn):
    def one(u, d):
        return _independent_point(
            shooting, method, u, eqx.combine(d, fixed), max_steps
        )

    if mode == "vmap":
        return jax.vmap(one)(u0, dyn)
    return jax.lax.map(lambda x: one(*x), (u0, dyn))


@eqx.filter_jit
def _independent(shooting, method, fixed, u0, dyn, *, max_steps, mode, mesh):
    # `u0` is always a batch (one guess is broadcast), so that one guess or many use
    # the same compiled program.
    if mesh is None:
        return _local_independent(shooting, method, fixed, max_steps, mode, u0, dyn)
    # `shard_map`, not the SPMD partitioner: each device runs its own points with no
    # communication at all. (Partitioned, the batched while loops all-reduce their
    # predicates at every iteration; with 4 host devices on 2 cores that was seen to
    # deadlock.) shard_map takes arrays only, split into what is replicated and what
    # is split over the batch axis; the static parts (the Hamiltonian's code, the
    # integrator's configuration) are closed over.
    rep_dynamic, rep_static = eqx.partition((shooting, method, fixed), eqx.is_array)

    def body(rep_dynamic, u0, dyn):
        shooting_, method_, fixed_ = eqx.combine(rep_dynamic, rep_static)
        return _local_independent(shooting_, method_, fixed_, max_steps, mode, u0, dyn)

    split = PartitionSpec(_BATCH)
    return jax.shard_map(
        body, mesh=mesh, in_specs=(PartitionSpec(), split, split), out_specs=split,
        check_vma=False,
    )(rep_dynamic, u0, dyn)


# ---------------------------------------------------------------------------------
# Continuation.
# ---------------------------------------------------------------------------------


class _Path(eqx.Module):
    """What continuation carries from one value to the next."""

    us: Float[Array, "H nu"]  # the last H converged unknowns, newest first
    ss: Float[Array, " H"]  # their arc-length coordinates along the parameter path
    count: Int[Array, ""]  # how many of them are valid (0 before the first success)
    a: PyTree  # the newest converged parameter value (the swept leaves only)
    direction: PyTree  # the last step between converged values, a_newest - a_before
    lu: Array
    piv: Array
    have_lu: Array
    u_guess: Float[Array, " nu"]


def _tree_select(pred, a, b):
    return jtu.tree_map(lambda x, y: jnp.where(pred, x, y), a, b)


def _dot(a, b):
    return sum(jtu.tree_leaves(jtu.tree_map(lambda x, y: jnp.sum(x * y), a, b)))


def _distance(a, b):
    leaves = jtu.tree_leaves(jtu.tree_map(lambda x, y: jnp.sum((x - y) ** 2), a, b))
    return jnp.sqrt(sum(leaves))


def _extrapolate(path: _Path, s, degree: int):
    """Lagrange extrapolation of the unknowns to arc length `s`, through the newest
    `min(degree, count - 1) + 1` converged points."""
    ss = path.ss

    def weights(d):
        # Lagrange basis on the nodes ss[0..d], at s.
        w = []
        for j in range(d + 1):
            wj = jnp.ones(())
            for m in range(d + 1):
                if m != j:
                    den = ss[j] - ss[m]
                    # Unselected degrees may have repeated (unfilled) nodes.
                    wj = wj * (s - ss[m]) / jnp.where(den == 0, 1.0, den)
            w.append(wj)
        return jnp.stack(w + [jnp.zeros(())] * (_HISTORY - d - 1))

    actual = jnp.minimum(path.count - 1, degree)
    w = weights(0)
    for d in range(1, degree + 1):
        w = jnp.where(actual == d, weights(d), w)
    return w @ path.us


def _push(path: _Path, u, s, a, lu, piv) -> _Path:
    # A repeated value (the padding of a chunk, or a user's repeated value) replaces
    # the newest point instead of making two points at the same arc length.
    moved = (path.count == 0) | (s != path.ss[0])
    us = jnp.where(moved, jnp.concatenate([u[None], path.us[:-1]]),
                   path.us.at[0].set(u))
    ss = jnp.where(moved, jnp.concatenate([s[None], path.ss[:-1]]),
                   path.ss.at[0].set(s))
    count = jnp.where(moved, jnp.minimum(path.count + 1, _HISTORY), path.count)
    direction = _tree_select(
        moved & (path.count > 0),
        jtu.tree_map(lambda x, y: x - y, a, path.a), path.direction,
    )
    return _Path(us=us, ss=ss, count=count, a=a, direction=direction, lu=lu, piv=piv,
                 have_lu=jnp.asarray(True), u_guess=path.u_guess)


class _TargetState(eqx.Module):
    t: Array  # the fraction of the way from the last converged value to the target
    failures: Array
    done: Array
    path: _Path
    record: _Point
    iterations: Array


@eqx.filter_jit
def _continuation(shooting, method, fixed, targets, path, max_halvings, *, predictor,
                  max_steps):
    degree = _PREDICTOR_DEGREE[predictor]

    def attempt(u_pred, a, path: _Path, guarded):
        args = eqx.combine(a, fixed)
        if isinstance(method, ContinuationNewton):
            return _continuation_newton(
                shooting, method, u_pred, args, path.lu, path.piv, path.have_lu,
                guarded, max_steps,
            )
        sol = _solve_from(shooting, u_pred, args, method, max_steps)
        point = _point_from_solution(shooting, sol)
        return point, path.lu, path.piv, point.u

    def predict(path: _Path, a, s):
        u = _extrapolate(path, s, degree)
        if predictor == "tangent":
            # du = -J^{-1} (dR/da) da, with the carried factorisation of J (fresh at
            # or near the newest converged point): the implicit derivative.
            delta = jtu.tree_map(lambda x, y: x - y, a, path.a)
            _, dR = jax.jvp(
                lambda d: plain_residual(
                    path.us[0], eqx.combine(d, fixed), shooting
                ),
                (path.a,), (delta,),
            )
            u = u - jsl.lu_solve((path.lu, path.piv), dR)
        return jnp.where(path.count == 0, path.u_guess, u)

    def one_target(path: _Path, a_target):
        def body(st: _TargetState):
            p = st.path
            direct = (st.t == 1.0) | (p.count == 0)
            a = _tree_select(
                direct, a_target,
                jtu.tree_map(lambda x, y: x + st.t * (y - x), p.a, a_target),
            )
            # Extrapolation is in arc length, which only grows: where the sweep turns
            # back, the points before the turn would mislead it, so the history
            # restarts from the newest point.
            turn = _dot(jtu.tree_map(lambda x, y: x - y, a, p.a), p.direction) < 0
            p = eqx.tree_at(lambda q: q.count, p,
                            jnp.where(turn & (p.count > 1), 1, p.count))
            s = jnp.where(p.count == 0, 0.0, p.ss[0] + _distance(a, p.a))
            u_pred = predict(p, a, s)
            point, lu, piv, polished = attempt(u_pred, a, p, p.count > 0)
            ok = point.result == RESULTS.successful
            # The point reported for the target is the last attempt made at the
            # target value itself (converged or not), never an intermediate one.
            record = _tree_select(direct, point, st.record)
            # The history keeps the converged unknowns with their last correction
            # applied (more accurate than the reported ones by the contraction
            # rate), so that high-degree extrapolation does not amplify the
            # tolerance-sized errors of the reported points.
            path_ = _tree_select(ok, _push(p, polished, s, a, lu, piv), p)
            failures = st.failures + jnp.where(ok, 0, 1)
            # Only failures are counted: between two failures the fraction doubles
            # back to 1 in at most `max_halvings` successes, so the loop is bounded.
            done = jnp.where(ok, direct, (failures > max_halvings) | (p.count == 0))
            t = jnp.where(ok, jnp.minimum(1.0, 2 * st.t), st.t / 2)
            return _TargetState(t=t, failures=failures, done=done, path=path_,
                                record=record,
                                iterations=st.iterations + point.iterations)

        nu = path.us.shape[1]
        init = _TargetState(
            t=jnp.asarray(1.0), failures=jnp.asarray(0), done=jnp.asarray(False),
            path=path,
            record=_Point(u=jnp.zeros(nu), result=RESULTS.successful,
                          iterations=jnp.asarray(0), residual=jnp.asarray(jnp.inf),
                          cost=jnp.asarray(jnp.nan),
                          end=jnp.zeros(2 * shooting.bvp.n)),
            iterations=jnp.asarray(0),
        )
        final = jax.lax.while_loop(lambda st: ~st.done, body, init)
        record = eqx.tree_at(lambda r: r.iterations, final.record, final.iterations)
        # A value given up on leaves no trace: the path goes on from where it was
        # before it (its sub-steps, if any, are dropped), so that a failing point
        # does not steer its neighbours.
        reached = record.result == RESULTS.successful
        return _tree_select(reached, final.path, path), record

    path, points = jax.lax.scan(one_target, path, targets)
    return points, path


def _initial_path(u_guess, a_first) -> _Path:
    nu = u_guess.shape[0]
    lu, piv = _identity_lu(nu)
    return _Path(
        us=jnp.zeros((_HISTORY, nu)), ss=jnp.zeros(_HISTORY), count=jnp.asarray(0),
        a=a_first, direction=jtu.tree_map(jnp.zeros_like, a_first), lu=lu, piv=piv,
        have_lu=jnp.asarray(False), u_guess=u_guess,
    )


# ---------------------------------------------------------------------------------
# Arguments, guesses, padding, progress.
# ---------------------------------------------------------------------------------


def _split_args(args, in_axes, mode):
    """Split `args` into the swept leaves (leading axis) and the fixed ones."""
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
            if mode == "continuation" and not jnp.issubdtype(x.dtype, jnp.floating):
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


def _batched_guess(bvp, guess, ts, segments, batch):
    """Node states of a batch of guesses, shape (batch, segments + 1, 2n), or None."""
    n2 = 2 * bvp.n
    if isinstance(guess, Solution) and jnp.ndim(guess.zs) == 3:
        zs = guess.zs
        if zs.shape[1:] != (segments + 1, n2) or not bool(
            jnp.all(guess.ts == ts[None])
        ):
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


def _pad(tree, size):
    """Pad the leading axis to `size` by repeating the last entry."""

    def pad(x):
        extra = size - x.shape[0]
        if extra == 0:
            return x
        return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])

    return jtu.tree_map(pad, tree)


def _slice(tree, start, stop):
    return jtu.tree_map(lambda x: x[start:stop], tree)


class _Progress:
    """A progress bar: tqdm if installed, else one line rewritten on stderr."""

    def __init__(self, total, desc):
        self.total, self.desc, self.done, self.failed = total, desc, 0, 0
        self.start = time.perf_counter()
        try:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="pt")
        except ImportError:
            self.bar = None

    def update(self, n, failed):
        self.done += n
        self.failed += failed
        if self.bar is not None:
            self.bar.update(n)
            self.bar.set_postfix(failed=self.failed)
        else:
            seconds = time.perf_counter() - self.start
            sys.stderr.write(
                f"\r{self.desc}: {self.done}/{self.total} points, "
                f"{self.failed} failed, {seconds:.1f} s"
            )
            sys.stderr.flush()

    def close(self):
        if self.bar is not None:
            self.bar.close()
        else:
            sys.stderr.write("\n")


def _stack_points(chunks):
    return jtu.tree_map(lambda *xs: jnp.concatenate(xs), *chunks)


# ---------------------------------------------------------------------------------
# The entry point.
# ---------------------------------------------------------------------------------


def sweep(
    bvp: BVP,
    args: Args,
    *,
    guess=None,
    mode: str = "continuation",
    in_axes: Any = 0,
    segments: int = DEFAULT_SEGMENTS,
    integrator: AbstractIntegrator = GaussLegendre(3),
    steps: int | None = None,
    root_finder=None,
    max_steps: int = 64,
    predictor: str = "quartic",
    max_halvings: int = 8,
    devices=None,
    chunk_size: int | None = None,
    progress: bool = False,
    throw: bool = False,
) -> Solution:
    """Solve a boundary-value problem for many values of a parameter in `args`.

    **Arguments:**

    - `bvp`: a `tdstar.BVP`.
    - `args`: the parameter values: a pytree (e.g. `{"kappa": jnp.linspace(0.5, 0.01,
        1000)}`) whose swept leaves share a leading axis, one entry per point.
    - `guess`: as for `tdstar.solve` (`None`, a path `t -> (q, y[, pq, py])`, a
        `Solution`, or an array of node states), for the first point in continuation
        and for every point in `map`/`vmap`. In `map`/`vmap` it may also be a batch: a
        batched `Solution` (e.g. an earlier sweep) on the same segments, or an array
        of shape `(batch, segments + 1, 2 (nq + ny))`.
    - `mode`:
        - `"continuation"` (default, the fastest for an ordered sweep): the values
            are followed in the order given, each solve warm-started by a `predictor`
            from the previous solutions, in one compiled loop. A step that fails is
            halved towards the failing value and retried, up to `max_halvings`
            times; a value still not reached is reported failed, and the path goes
            on from where it was before that value (its sub-steps dropped), so that
            a failing point does not steer its neighbours.
        - `"map"`: independent solves from `guess`, one after another on each device.
        - `"vmap"`: the same, vectorised with `jax.vmap`. A vmapped loop runs until
            its slowest lane ends and turns early exits into run-every-branch
            selects: on a CPU it was measured several times slower than `"map"`
            (`benchmarks/RESULTS_sweep.md`); it is meant for accelerators.
    - `in_axes`: which leaves of `args` are swept, as for `jax.vmap`: `0` (default,
        all) or a pytree prefix of `args` with `0` (swept) and `None` (fixed) leaves.
    - `segments`, `integrator`, `steps`, `max_steps`: as for `tdstar.solve`.
    - `root_finder`: `None` (default) means `tdstar.ContinuationNewton()` (Newton
        with its Jacobian carried from point to point and recomputed only when the
        iteration contracts slowly). An optimistix root finder (e.g.
        `optimistix.Newton(rtol=1e-8, atol=1e-8)`, then each point is exactly what
        `tdstar.solve` returns from the same start) may be given in any mode, on one
        device.
    - `predictor`: for continuation, the starting point of each solve, extrapolated
        from the newest converged points in the arc length of the path of parameter
        values: `"quartic"` (default, through the last five; measured the fastest,
        `benchmarks/RESULTS_sweep.md`), `"cubic"`, `"quadratic"`, `"secant"` (through
        the last two), `"none"` (the previous solution); or `"tangent"` (the implicit
        derivative `du = -J^{-1} dR/da da` with the carried Jacobian; needs
        `ContinuationNewton`). Where the sweep turns back, the extrapolation restarts
        from the newest point.
    - `max_halvings`: the most failed attempts towards one value in continuation
        (each halves the step); `0` disables sub-stepping.
    - `devices`: for `map`/`vmap`, the devices to shard the batch over; default all
        of `jax.devices()` (every local device, and every host's under
        `jax.distributed`). Each device solves its share with no communication
        (`jax.shard_map`). The batch is padded to a multiple of the device count
        and the padding dropped from the result.
    - `chunk_size`: run the sweep in chunks of this many points, one compiled call
        each (the same compiled function for every chunk; the last is padded). By
        default one call for the whole sweep, or chunks of about 2% with `progress`.
    - `progress`: show a progress bar (tqdm if installed, else a line on stderr),
        updated after every chunk. Off by default; not available inside `jax.jit`.
    - `throw`: if `True`, raise `tdstar.ShootingError` when any point failed (the
        Solution is attached to the error as `error.solution`). Default `False`: a
        sweep's partial results are always returned, with per-point status.

    **Returns:** a `tdstar.Solution` in which every array has a leading batch axis, one
    entry per parameter value: per-point `converged`, `result`, `iterations` (in
    continuation, the total over the point's sub-steps and rejected attempts),
    `residual`, `cost`, node states `zs`, and `args` (that point's values). Point `i`
    as a Solution of its own: `jax.tree.map(lambda x: x[i], sol)`; dense output of
    all points: `eqx.filter_vmap(lambda s: s.evaluate(ts))(sol)`. For `map`/`vmap` on
    several devices the arrays are sharded over them. Derivatives along the sweep:
    `tdstar.sensitivity(bvp, sol)`.

    **Raises:**

    - `ValueError` for an unknown `mode` or `predictor`, swept leaves of `args` with
        different leading sizes or no swept leaf, a batch of guesses in
        continuation, a `"tangent"` predictor with an optimistix root finder, an
        optimistix root finder on several devices (lineax cannot yet run inside
        `jax.shard_map`), `devices` in continuation, or `progress` inside `jax.jit`
        or with several processes (`jax.distributed`); and as `tdstar.solve` for a
        malformed problem or guess.
    - `tdstar.ShootingError` with `throw=True` if any point failed.
    """
    check_x64("tdstar.sweep")
    if not isinstance(bvp, BVP):
        raise ValueError(f"`bvp` must be a `tdstar.BVP`; got {type(bvp).__name__}.")
    if mode not in MODES:
        raise ValueError(f"`mode` must be one of {MODES}; got {mode!r}.")
    if predictor not in PREDICTORS:
        raise ValueError(f"`predictor` must be one of {PREDICTORS}; got {predictor!r}.")
    segments = check_int("segments", segments)
    max_halvings = check_int("max_halvings", max_halvings, 0)
    max_steps = check_int("max_steps", max_steps)
    chunk_size = check_int("chunk_size", chunk_size, optional=True)
    check_x64("tdstar.sweep")
    integrator, steps = check_integrator(integrator, steps, DEFAULT_STEPS)
    if root_finder is None:
        root_finder = ContinuationNewton()
    if predictor == "tangent" and not isinstance(root_finder, ContinuationNewton):
        raise ValueError(
            "`predictor='tangent'` uses the Jacobian carried by "
            "`tdstar.ContinuationNewton`; with `root_finder` "
            f"{type(root_finder).__name__} use 'secant' or 'quadratic'."
        )
    if mode == "continuation" and devices is not None:
        raise ValueError(
            "`devices` shards independent solves (`mode='map'` or `'vmap'`); a "
            "continuation path is sequential and runs on one device."
        )
    dyn, fixed, batch = _split_args(args, in_axes, mode)
    traced = is_traced((dyn, fixed))
    if progress and traced:
        raise ValueError(
            "`progress=True` needs concrete `args`: inside `jax.jit` the sweep is one "
            "traced call and there is nothing to report until it ends."
        )
    if progress and jax.process_count() > 1:
        raise ValueError(
            "`progress=True` reads each chunk's results on this host, which under "
            f"`jax.distributed` ({jax.process_count()} processes) holds only its own "
            "devices' shards: use `progress=False` (and `chunk_size` if needed)."
        )

    shooting = Shooting(bvp, integrator, steps, int(segments))
    ts = shooting.node_times()
    guesses = _batched_guess(bvp, guess, ts, int(segments), batch)
    if guesses is not None:
        if mode == "continuation":
            raise ValueError(
                "Continuation starts from one `guess` (for its first value); a batch "
                "of guesses is for `mode='map'` or `'vmap'`."
            )
        u0 = jax.vmap(shooting.unknowns)(guesses[:, :-1])
    else:
        nodes = guess_nodes(bvp, prepare_guess(bvp, guess, int(segments)), ts)
        u0 = shooting.unknowns(nodes[:-1])
        if mode != "continuation":
            u0 = jnp.broadcast_to(u0, (batch,) + u0.shape)

    if chunk_size is None:
        chunk_size = max(1, math.ceil(batch / 50)) if progress else batch
    chunk_size = min(chunk_size, batch)

    if mode == "continuation":
        points = _run_continuation(
            shooting, root_finder, fixed, dyn, u0, batch, chunk_size, progress,
            predictor=predictor, max_halvings=jnp.asarray(int(max_halvings)),
            max_steps=int(max_steps),
        )
    else:
        points = _run_independent(
            shooting, root_finder, fixed, dyn, u0, batch, chunk_size, progress,
            mode=mode, max_steps=int(max_steps),
            devices=devices,
        )
    sol = _to_solution(shooting, points, dyn, fixed, batch)
    if throw:
        sol = _raise_if_any_failed(sol)
    return sol


def _run_continuation(shooting, method, fixed, dyn, u0, batch, chunk_size, progress,
                      *, max_halvings, **static):
    path = _initial_path(u0, jtu.tree_map(lambda x: x[0], dyn))

    def run(start, stop):
        nonlocal path  # the path goes on from one chunk to the next
        targets = _pad(_slice(dyn, start, stop), chunk_size)
        points, path = _continuation(shooting, method, fixed, targets, path,
                                     max_halvings, **static)
        return points

    return _in_chunks(run, batch, chunk_size, progress)


def _in_chunks(run, batch, chunk_size, progress):
    """`run(start, stop)` over the chunks of the batch (each result possibly padded),
    with the progress bar; the points, stacked and unpadded."""
    chunks = []
    bar = _Progress(batch, "tdstar.sweep") if progress else None
    for start in range(0, batch, chunk_size):
        stop = min(start + chunk_size, batch)
        points = run(start, stop)
        if jnp.shape(points.cost)[0] != stop - start:
            points = _slice(points, 0, stop - start)
        chunks.append(points)
        if bar is not None:
            bar.update(stop - start, int(np.sum(
                np.asarray(points.result._value) != RESULTS.successful._value
            )))
    if bar is not None:
        bar.close()
    return chunks[0] if len(chunks) == 1 else _stack_points(chunks)


def _run_independent(shooting, method, fixed, dyn, u0, batch, chunk_size, progress,
                     *, mode, max_steps, devices):
    if devices is None:
        devices = jax.devices()
    devices = list(devices)
    if not devices:
        raise ValueError("`devices` is empty.")
    if len(devices) > 1 and not isinstance(method, ContinuationNewton):
        # lineax's structure checks reject the shapes of `jax.shard_map`'s manual mesh
        # (lineax issue #185, open for lineax 0.1 with jax 0.10), and every optimistix
        # root finder solves its linear systems with lineax.
        raise ValueError(
            f"`root_finder` {type(method).__name__} (optimistix, through lineax) "
            f"cannot run sharded over {len(devices)} devices with this lineax version: "
            "use the default `tdstar.ContinuationNewton()`, or `devices=[one device]`."
        )
    mesh = Mesh(np.asarray(devices), (_BATCH,)) if len(devices) > 1 else None
    per_call = math.ceil(chunk_size / len(devices)) * len(devices)

    def run(start, stop):
        chunk_dyn = _pad(_slice(dyn, start, stop), per_call)
        chunk_u0 = _pad(u0[start:stop], per_call)
        if mesh is not None and not is_traced((chunk_dyn, chunk_u0)):
            # Built shard by shard from the (identical) values every process holds, so
            # that under `jax.distributed` each process places only its own devices'
            # shards of the global batch.
            split = NamedSharding(mesh, PartitionSpec(_BATCH))
            chunk_dyn, chunk_u0 = jtu.tree_map(
                lambda x: jax.make_array_from_callback(
                    x.shape, split, lambda index, x=np.asarray(x): x[index]
                ),
                (chunk_dyn, chunk_u0),
            )
        return _independent(
            shooting, method, fixed, chunk_u0, chunk_dyn, max_steps=max_steps,
            mode=mode, mesh=mesh,
        )

    return _in_chunks(run, batch, chunk_size, progress)


def _to_solution(shooting, points: _Point, dyn, fixed, batch) -> Solution:
    nodes = jax.vmap(shooting.nodes)(points.u)
    zs = jnp.concatenate([nodes, points.end[:, None]], axis=1)
    ts = shooting.node_times()

    def broadcast(x):
        if not eqx.is_array_like(x):
            return x  # a function inside a user's Hamiltonian
        return jnp.broadcast_to(jnp.asarray(x), (batch,) + jnp.shape(x))

    # Every array gets the leading batch axis, as `jax.vmap` would give: then
    # `jax.tree.map(lambda x: x[i], sol)` is point i's Solution, and the batch can
    # itself be vmapped over.
    ham = jtu.tree_map(broadcast, shooting.bvp.hamiltonian)
    fixed_b = jtu.tree_map(broadcast, fixed)
    args = eqx.combine(dyn, fixed_b)
    return Solution(
        converged=points.result == RESULTS.successful,
        result=points.result,
        iterations=points.iterations,
        residual=points.residual,
        cost=points.cost,
        ts=broadcast(ts),
        zs=zs,
        hamiltonian=ham,
        args=args,
        integrator=shooting.integrator,
        steps=shooting.steps,
    )


def _raise_if_any_failed(sol: Solution) -> Solution:
    if isinstance(sol.converged, jax.core.Tracer):
        return eqx.error_if(
            sol, ~jnp.all(sol.converged),
            "tdstar.sweep: some points failed (pass `throw=False` to get them).",
        )
    converged = np.asarray(sol.converged)
    if not converged.all():
        failed = np.flatnonzero(~converged)
        first = int(failed[0])
        shown = ", ".join(str(i) for i in failed[:10]) + (
            ", ..." if failed.size > 10 else ""
        )
        message = RESULTS[result_from_value(sol.result._value[first])]
        error = ShootingError(
            f"tdstar.sweep: {failed.size} of {converged.size} points failed (indices "
            f"{shown}). The first, point {first}: {message}\n"
            "The partial results are attached as `error.solution`; pass `throw=False` "
            "to get them returned. In continuation, try a finer sequence of values, "
            "more `max_halvings`, or another `predictor`."
        )
        error.solution = sol
        raise error
    return sol


# ---------------------------------------------------------------------------------
# Sensitivities.
# ---------------------------------------------------------------------------------


class Sensitivity(eqx.Module):
    """Derivatives of a solution with respect to its `args` (`tdstar.sensitivity`).

    **Attributes:** each a pytree with the structure of `args` (derivatives with
    respect to its floating-point leaves; `None` for the others), with a leading batch
    axis for a sweep:

    - `cost`: `d cost / d args`; for a scalar leaf such as `kappa`, shape `()` per
        point.
    - `zs`: `d zs / d args`, shape `(segments + 1, 2 (nq + ny)) + leaf shape` per
        point. The initial costates' derivatives are `zs[..., 0, nq + ny:]`.
    """

    cost: PyTree
    zs: PyTree


@eqx.filter_jit
def _sensitivity(shooting, u, args, converged, root_finder, max_steps, batched):
    def one(u, args, converged):
        diff, rest = eqx.partition(args, eqx.is_inexact_array)

        def outputs(d):
            # Newton restarts at the converged unknowns (one iteration), and
            # optimistix's ImplicitAdjoint differentiates the root implicitly:
            # du/da = -(dR/du)^{-1} dR/da, then the cost's and nodes' total
            # derivatives follow by the chain rule.
            sol = _solve_from(shooting, u, eqx.combine(d, rest), root_finder,
                              max_steps)
            return sol.cost, sol.zs

        d_cost, d_zs = jax.jacfwd(outputs)(diff)
        # A point that did not converge has no derivative.
        nan = lambda x: jnp.where(converged, x, jnp.nan)  # noqa: E731
        return Sensitivity(cost=jtu.tree_map(nan, d_cost), zs=jtu.tree_map(nan, d_zs))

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
    """The derivatives of the cost and node states with respect to `args`.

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

    **Returns:** a `tdstar.Sensitivity` with `cost` and `zs`, pytrees like `args`.
    Points that did not converge get `nan`.

    **Raises:** `ValueError` if `sol` has no Hamiltonian or integrator (loaded
    without one), or does not match `bvp`.
    """
    check_x64("tdstar.sensitivity")
    if not isinstance(bvp, BVP):
        raise ValueError(f"`bvp` must be a `tdstar.BVP`; got {type(bvp).__name__}.")
    if not isinstance(sol, Solution):
        raise ValueError(
            f"`sol` must be a `tdstar.Solution`; got {type(sol).__name__}."
        )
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
    u = unknowns(sol.zs[..., :-1, :])
    return _sensitivity(shooting, u, sol.args, sol.converged, root_finder,
                        int(max_steps), batched)
