"""Natural-parameter continuation: the `tdstar.Continuation` mode of `tdstar.sweep`.

The values are followed in the order given, in one `lax.scan`. Each solve starts
from a predictor built from the previous solutions (polynomial extrapolation in the
arc length of the parameter path, or the tangent from the implicit derivative), and
a step that fails is halved towards the failing value and retried.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.tree_util as jtu
from jaxtyping import Array, Float, Int, PyTree

from .._core.checks import check_int
from .._core.results import RESULTS
from .._core.tracing import persistent_jit
from .._shooting.continuation_newton import identity_lu, solve_point
from .._shooting.point import empty_point, Point, tree_select
from .._shooting.shooting import plain_residual
from .batching import in_chunks, pad, slice_tree


# The degree of each predictor's polynomial extrapolation (the tangent is apart).
PREDICTOR_DEGREE = {"none": 0, "secant": 1, "quadratic": 2, "cubic": 3, "quartic": 4,
                    "tangent": 0}
PREDICTORS = tuple(PREDICTOR_DEGREE)
_HISTORY = 1 + max(PREDICTOR_DEGREE.values())
# The most halvings of a step: 52, the bits of float64's significand after the
# leading one. After k halvings the sub-step is 2^-k of the step `b - a` from the
# newest value `a` towards `b`. For a step no larger than the value itself
# (`|b - a| <= |a|`, every continuation worth the name), past k = 52 it is at most
# `2^-53 |a|`, less than the spacing of float64 numbers at `a`: the sub-step's value
# rounds to `a` itself or to its neighbour, and no shorter step exists to try.
MAX_HALVINGS = 52


class Continuation(eqx.Module):
    """Natural-parameter continuation along the values of `args`, in the order given.

    The mode of `tdstar.sweep` for an ordered sequence of values (the default, and
    the fastest there). Each solve is warm-started by a `predictor` from the previous
    solutions, in one compiled loop. A step that fails is halved towards the failing
    value and retried, up to `max_halvings` times; a value still not reached is
    reported failed, and the path goes on from where it was before that value (its
    sub-steps dropped), so that a failing point does not steer its neighbours.

    **Arguments:**

    - `predictor`: the starting point of each solve, extrapolated from the newest
        converged points in the arc length of the path of parameter values:
        `"quartic"` (default, through the last five; the fastest in
        BENCHMARKS.md), `"cubic"`, `"quadratic"`, `"secant"` (through the last
        two), `"none"` (the previous solution); or `"tangent"` (the implicit
        derivative `du = -J^{-1} dR/da da` with the carried Jacobian; needs the
        root finder `tdstar.ContinuationNewton`). Where the sweep turns back, the
        extrapolation restarts from the newest point.
    - `max_halvings`: the most failed attempts towards one value (each halves the
        step); `0` disables sub-stepping. Default 8, at most 52: after 52 halvings
        the sub-step is float64's `eps = 2^-52` times the step, and past that (for
        a step no larger than the parameter's value `|a|`) it is shorter than the
        spacing of float64 numbers at `a`: there is no shorter step to try.

    **Raises:** `ValueError` for an unknown `predictor` or a `max_halvings` that is
    not an int in `[0, 52]`.
    """

    predictor: str = "quartic"
    max_halvings: int = 8

    def __check_init__(self):
        if not isinstance(self.predictor, str) or self.predictor not in PREDICTORS:
            raise ValueError(
                f"`predictor` must be one of {PREDICTORS}; got {self.predictor!r}."
            )
        check_int("max_halvings", self.max_halvings, 0)
        if self.max_halvings > MAX_HALVINGS:
            raise ValueError(
                f"`max_halvings` must be at most {MAX_HALVINGS}; got "
                f"{self.max_halvings!r}. After {MAX_HALVINGS} halvings a sub-step is "
                "float64's eps = 2^-52 times the step; past that (for a step no "
                "larger than the parameter's value) it is shorter than float64's "
                "spacing at the value, so there is no shorter step to try. Give a "
                "finer sequence of values instead."
            )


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


def _push(path: _Path, u, s, a, carried) -> _Path:
    # A repeated value (the padding of a chunk, or a user's repeated value) replaces
    # the newest point instead of making two points at the same arc length.
    moved = (path.count == 0) | (s != path.ss[0])
    us = jnp.where(moved, jnp.concatenate([u[None], path.us[:-1]]),
                   path.us.at[0].set(u))
    ss = jnp.where(moved, jnp.concatenate([s[None], path.ss[:-1]]),
                   path.ss.at[0].set(s))
    count = jnp.where(moved, jnp.minimum(path.count + 1, _HISTORY), path.count)
    direction = tree_select(
        moved & (path.count > 0),
        jtu.tree_map(lambda x, y: x - y, a, path.a), path.direction,
    )
    lu, piv, have_lu = carried
    return _Path(us=us, ss=ss, count=count, a=a, direction=direction, lu=lu, piv=piv,
                 have_lu=have_lu, u_guess=path.u_guess)


class _TargetState(eqx.Module):
    t: Array  # the fraction of the way from the last converged value to the target
    failures: Array
    done: Array
    path: _Path
    record: Point
    iterations: Array


def _predict(shooting, fixed, path: _Path, a, s, predictor):
    u = _extrapolate(path, s, PREDICTOR_DEGREE[predictor])
    if predictor == "tangent":
        # du = -J^{-1} (dR/da) da, with the carried factorisation of J (fresh at or
        # near the newest converged point): the implicit derivative.
        delta = jtu.tree_map(lambda x, y: x - y, a, path.a)
        _, dR = jax.jvp(
            lambda d: plain_residual(path.us[0], eqx.combine(d, fixed), shooting),
            (path.a,), (delta,),
        )
        u = u - jsl.lu_solve((path.lu, path.piv), dR)
    return jnp.where(path.count == 0, path.u_guess, u)


def _to_target(shooting, root_finder, fixed, path: _Path, a_target, max_halvings, *,
               predictor, max_steps):
    """From the newest converged point to `a_target`, halving failed steps; the new
    path and the point reported for the target."""

    def body(st: _TargetState):
        p = st.path
        direct = (st.t == 1.0) | (p.count == 0)
        a = tree_select(
            direct, a_target,
            jtu.tree_map(lambda x, y: x + st.t * (y - x), p.a, a_target),
        )
        # Extrapolation is in arc length, which only grows: where the sweep turns
        # back, the points before the turn would mislead it, so the history restarts
        # from the newest point.
        turn = _dot(jtu.tree_map(lambda x, y: x - y, a, p.a), p.direction) < 0
        p = eqx.tree_at(lambda q: q.count, p,
                        jnp.where(turn & (p.count > 1), 1, p.count))
        s = jnp.where(p.count == 0, 0.0, p.ss[0] + _distance(a, p.a))
        u_pred = _predict(shooting, fixed, p, a, s, predictor)
        point, carried, polished = solve_point(
            shooting, root_finder, u_pred, eqx.combine(a, fixed),
            (p.lu, p.piv, p.have_lu), p.count > 0, max_steps,
        )
        ok = point.result == RESULTS.successful
        # The point reported for the target is the last attempt made at the target
        # value itself (converged or not), never an intermediate one.
        record = tree_select(direct, point, st.record)
        # The history keeps the converged unknowns with their last correction applied
        # (more accurate than the reported ones by the contraction rate), so that
        # high-degree extrapolation does not amplify the tolerance-sized errors of
        # the reported points.
        path_ = tree_select(ok, _push(p, polished, s, a, carried), p)
        failures = st.failures + jnp.where(ok, 0, 1)
        # Only failures are counted: between two failures the fraction doubles back
        # to 1 in at most `max_halvings` successes, so the loop is bounded.
        done = jnp.where(ok, direct, (failures > max_halvings) | (p.count == 0))
        t = jnp.where(ok, jnp.minimum(1.0, 2 * st.t), st.t / 2)
        return _TargetState(t=t, failures=failures, done=done, path=path_,
                            record=record, iterations=st.iterations + point.iterations)

    init = _TargetState(
        t=jnp.asarray(1.0), failures=jnp.asarray(0), done=jnp.asarray(False),
        path=path, record=empty_point(shooting, path.us.shape[1]),
        iterations=jnp.asarray(0),
    )
    final = jax.lax.while_loop(lambda st: ~st.done, body, init)
    record = eqx.tree_at(lambda r: r.iterations, final.record, final.iterations)
    # A value given up on leaves no trace: the path goes on from where it was before
    # it (its sub-steps, if any, are dropped), so that a failing point does not steer
    # its neighbours.
    reached = record.result == RESULTS.successful
    return tree_select(reached, final.path, path), record


@persistent_jit
def _continuation(shooting, root_finder, fixed, targets, path, max_halvings, *,
                  predictor, max_steps):
    def one_target(path, a_target):
        return _to_target(shooting, root_finder, fixed, path, a_target, max_halvings,
                          predictor=predictor, max_steps=max_steps)

    path, points = jax.lax.scan(one_target, path, targets)
    return points, path


@persistent_jit
def _initial_path(u_guess, dyn) -> _Path:
    """The path before the first point, whose parameter value is the first of
    `dyn`'s. (Compiled: op by op it would dispatch each of its small operations.)"""
    a_first = jtu.tree_map(lambda x: x[0], dyn)
    nu = u_guess.shape[0]
    lu, piv = identity_lu(nu)
    return _Path(
        us=jnp.zeros((_HISTORY, nu)), ss=jnp.zeros(_HISTORY), count=jnp.asarray(0),
        a=a_first, direction=jtu.tree_map(jnp.zeros_like, a_first), lu=lu, piv=piv,
        have_lu=jnp.asarray(False), u_guess=u_guess,
    )


def continuation_points(shooting, root_finder, fixed, dyn, u0, max_halvings, *,
                        predictor, max_steps) -> Point:
    """Every point of a continuation along `dyn` from the unknowns `u0`, in one call
    (one chunk, nothing reported between the points): traced into its caller's
    program by `tdstar.sweep`, which compiles it with the guess's unknowns and the
    Solution around it."""
    points, _ = _continuation(shooting, root_finder, fixed, dyn, _initial_path(u0, dyn),
                              max_halvings, predictor=predictor, max_steps=max_steps)
    return points


def run_continuation(mode: Continuation, shooting, root_finder, fixed, dyn, u0, batch,
                     chunk_size, progress_meter, max_steps) -> Point:
    """The points of a continuation along `dyn` (the swept leaves of `args`), in
    chunks of `chunk_size` compiled calls, the path carried from one to the next."""
    path = _initial_path(u0, dyn)
    # An array, so that another `max_halvings` does not recompile.
    max_halvings = jnp.asarray(int(mode.max_halvings))

    def run(start, stop):
        nonlocal path  # the path goes on from one chunk to the next
        targets = pad(slice_tree(dyn, start, stop), chunk_size)
        points, path = _continuation(shooting, root_finder, fixed, targets, path,
                                     max_halvings, predictor=mode.predictor,
                                     max_steps=max_steps)
        return points

    return in_chunks(run, batch, chunk_size, progress_meter,
                     lambda: empty_point(shooting, u0.shape[0]))
