"""State constraints `g(q, y, args) >= 0` along the path, and their interior penalty.

A problem built with `constraints=g` asks that every component of `g(q(t), y(t), args)`
stays non-negative for all `t`. tdstar treats it, as interior-point methods do, by a
homotopy: the running cost gets the logarithmic barrier

    C_mu(q, y, u) = C(q, y, u) + mu b(g(q, y)),   b(g) = -sum_i log g_i,

with the weight `mu = args["mu"]` (traced: a continuation in `mu` compiles once). The
barrier does not depend on `u`, so that the maximum condition, the Legendre transform
and the Hamiltonian are built from `C_mu` exactly as for the unconstrained problem
(section 4.4), and every extremal of `C_mu` stays strictly inside the admissible set.
Along it `mu / g_i` is the density of the multiplier of `g_i >= 0`: the costates
obey `pq' = ... - (mu / g_i) dg_i/dq`, so that as `mu -> 0` the integral of `mu / g_i`
across a touch point tends to the jump `nu_i` of the costate there,
`p(t+) = p(t-) - nu_i dg_i/d(q, y)` (`nu_i >= 0`), which `tdstar.solve_constrained`
then solves for exactly.

From a path that crosses the forbidden set (the straight line of the default guess)
`log g` is not defined. The direct seed therefore starts with Hauser and Saccon's
relaxed barrier (2006, "A barrier function method for the optimization of trajectory
functionals with constraints", CDC): `b_delta(g) = -log g` for `g >= delta` and the
quadratic `-log delta + ((g - 2 delta) / delta)^2 / 2 - 1 / 2` below, which agrees with
`-log g` to second order at `g = delta` (value `-log delta`, slope `-1/delta`, curvature
`1/delta^2`), so that the cost stays `C^2`, and is finite everywhere: it pushes an
infeasible path out. `delta = args["delta"]`; once the path is strictly feasible with
`g > delta` everywhere, `b_delta = b` along it.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core.checks import is_traced


def check_constraints(constraints) -> None:
    """`constraints` is `None` or a callable `g(q, y, args)`.

    **Raises:** `ValueError` naming `constraints`.
    """
    if constraints is not None and not callable(constraints):
        raise ValueError(
            "`constraints` must be a function `g(q, y, args)` returning an array of "
            "shape (m,) (or a scalar) whose components must stay >= 0 along the "
            f"path, or None; got {type(constraints).__name__}."
        )


def check_eager(entry: str, bvp, args) -> None:
    """The constrained solves run eagerly: their schedule of barrier subproblems and
    the structure read off the seed (touch points, boundary arcs) are decided on
    concrete numbers, and the structure fixes the compiled shooting's shape.

    **Raises:** `ValueError` naming `entry` and the traced argument (`bvp`, `args`),
    or saying that the call is inside a transformation (`jax.jit`, `jax.vmap`, ...).
    """
    traced = [name for name, x in (("bvp", bvp), ("args", args)) if is_traced(x)]
    # Under `jax.jit` every operation is staged, even on concrete inputs.
    inside = isinstance(jnp.zeros(()), jax.core.Tracer)
    if traced or inside:
        which = (f"`{'` and `'.join(traced)}` traced" if traced
                 else "called inside a transformation")
        raise ValueError(
            f"{entry} on a problem with `constraints` or control `bounds` runs "
            f"eagerly, not under jax.jit, jax.vmap or jax.grad ({which}): the "
            "barrier schedule and the arcs read off the seed are decided on "
            "concrete numbers. Call it outside the transformation (a new `args` "
            "reuses the compiled programs)."
        )


def constraint_values(constraints: Callable, q, y, args):
    """`g(q, y, args)` as a 1-D float array, its shape and type checked.

    **Raises:** `ValueError` naming `constraints` for an output that is not a real
    array of rank 0 or 1, or is empty.
    """
    g = constraints(q, y, args)
    if isinstance(g, tuple | list) or not hasattr(g, "shape"):
        try:
            g = jnp.asarray(g)
        except TypeError:
            raise ValueError(
                "`constraints(q, y, args)` must return a real array of shape (m,) or a "
                f"scalar; got {type(g).__name__}."
            ) from None
    if g.ndim > 1 or g.size == 0:
        raise ValueError(
            "`constraints(q, y, args)` must return a real array of shape (m,) (m >= 1) "
            f"or a scalar; got shape {g.shape}."
        )
    if not (jnp.issubdtype(g.dtype, jnp.floating)
            or jnp.issubdtype(g.dtype, jnp.integer)):
        raise ValueError(
            "`constraints(q, y, args)` must return real values; got dtype "
            f"{g.dtype}."
        )
    return jnp.atleast_1d(g).astype(float)


def count(constraints: Callable, nq: int, ny: int, args) -> int:
    """The number `m` of constraint components (their shape checked by tracing)."""
    q, y = jax.ShapeDtypeStruct((nq,), float), jax.ShapeDtypeStruct((ny,), float)
    out = jax.eval_shape(lambda q, y: constraint_values(constraints, q, y, args), q, y)
    return int(out.shape[0])


def check_ends(constraints: Callable, ends, args) -> None:
    """The constraints at the prescribed ends: an end that violates one admits no
    path at all.

    `ends` is a sequence of `(name, q, y)`, `q` and `y` concrete (or `None` where not
    fully prescribed: skipped). An end on the boundary (`g_i = 0`) is allowed; the
    interior penalty is then infinite at the end and only a path that leaves it can be
    followed (the constraint component is not checked by the barrier there).

    **Raises:** `ValueError` naming the end, the component and its value.
    """
    if is_traced(args):
        return
    for name, q, y in ends:
        if q is None or y is None or is_traced((q, y)):
            continue
        g = np.asarray(constraint_values(constraints, jnp.asarray(q, float),
                                        jnp.asarray(y, float), args))
        bad = ~(g >= 0)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(
                f"The `{name}` violates the state constraint: `constraints` component "
                f"{i} is {g[i]:.6g} < 0 there (q = {np.asarray(q)}, y = "
                f"{np.asarray(y)}); no admissible path starts or ends outside the set "
                "`g >= 0`."
            )


def relaxed_barrier(g, delta):
    """`sum_i b_delta(g_i)` (module docstring): `-log g` above `delta`, its quadratic
    extension below, finite everywhere."""
    safe = jnp.where(g > delta, g, 1.0)
    log_part = -jnp.log(safe)
    quad = -jnp.log(delta) + 0.5 * ((g - 2 * delta) / delta) ** 2 - 0.5
    return jnp.sum(jnp.where(g > delta, log_part, quad))


def _weight(args, key):
    if not isinstance(args, dict) or key not in args:
        raise ValueError(
            "The interior penalty of `constraints` takes its weight through `args`: "
            f"pass `args={{'{key}': value, ...}}` (tdstar.solve_constrained does); "
            f"got {args!r}."
        )
    return jnp.asarray(args[key])


class InteriorCost(eqx.Module):
    """`C(q, y, u) + mu b_delta(g(q, y))`, `mu = args["mu"]`, `delta = args["delta"]`
    (module docstring). With `delta` below the smallest `g` on the path it is the
    plain logarithmic barrier."""

    cost: Callable
    constraints: Callable

    def __call__(self, q, y, u, args):
        g = constraint_values(self.constraints, q, y, args)
        mu, delta = _weight(args, "mu"), _weight(args, "delta")
        return self.cost(q, y, u, args) + mu * relaxed_barrier(g, delta)


class BoxInteriorCost(eqx.Module):
    """`C(q, y, u) + mu b_delta(gaps)` for control bounds, the gaps `(u - u_min) / w`
    and `(u_max - u) / w` of each finite bound, `w` the box's width (1 where a bound
    is infinite), `mu = args["mu"]`, `delta = args["delta_u"]`: the relaxed barrier
    of the box, in the box's own units, finite outside it (a path whose controls leave
    the box is a starting point). An infinite bound adds nothing."""

    cost: Callable
    bounds: Callable  # args -> (u_min, u_max)

    def __call__(self, q, y, u, args):
        u_min, u_max = self.bounds(args)
        lo_f, hi_f = jnp.isfinite(u_min), jnp.isfinite(u_max)
        width = jnp.where(lo_f & hi_f, u_max - u_min, 1.0)
        # Safe stand-ins where a bound is infinite (no inf - inf, no NaN gradient),
        # and a gap of 1 there, whose barrier is -log 1 = 0.
        lo = jnp.where(lo_f, (u - jnp.where(lo_f, u_min, 0.0)) / width, 1.0)
        hi = jnp.where(hi_f, (jnp.where(hi_f, u_max, 0.0) - u) / width, 1.0)
        mu, delta = _weight(args, "mu"), _weight(args, "delta_u")
        gaps = jnp.concatenate([lo, hi])
        return self.cost(q, y, u, args) + mu * relaxed_barrier(gaps, delta)


class _AsFourArgs(eqx.Module):
    """A kinematic problem's `cost(q, u, args)` in the mechanical form (`y` empty),
    for the wrappers above (`tdstar._model.kinematic`)."""

    cost: Callable

    def __call__(self, q, y, u, args):
        return self.cost(q, u, args)


class _AsThreeArgs(eqx.Module):
    """The wrapped cost back in a kinematic problem's form `cost(q, u, args)`."""

    cost: Callable

    def __call__(self, q, u, args):
        return self.cost(q, jnp.zeros(0), u, args)


def interior_problem(problem):
    """The problem with the interior penalty of its `constraints` and of its control
    `bounds` in its cost, and neither field: an ordinary `OptimalControlProblem`
    whose Hamiltonian and direct transcription are the barrier problem's. (With
    bounds the barrier makes the cost non-quadratic in `u`: `quadratic=False`.)"""
    import dataclasses

    kinematic = problem.ny == 0  # its cost is `cost(q, u, args)`
    cost, changes = problem.cost, {"constraints": None}
    if kinematic:
        cost = _AsFourArgs(cost)
    if problem.constraints is not None:
        cost = InteriorCost(cost, problem.constraints)
    if problem.bounds is not None:
        cost = BoxInteriorCost(cost, problem.control_bounds)
        changes.update(bounds=None, saturation=None, quadratic=False)
    if kinematic:
        cost = _AsThreeArgs(cost)
    return dataclasses.replace(problem, cost=cost, **changes)


def unconstrained_problem(problem):
    """The problem without its `constraints` (the Hamiltonian of the arcs between
    touch points)."""
    import dataclasses

    return dataclasses.replace(problem, constraints=None)
