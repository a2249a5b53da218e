"""Bounded controls: the maximum condition on a box `u_min <= u <= u_max`.

With bounds the maximum condition of Pontryagin's principle,
`u* = argmax_{u in box} (w.u - C(q, y, u))` (`w = B^T py`, see
`OptimalControlProblem.optimal_controls`), has two standard treatments, both here:

- **`"clip"`, exact saturation**, for a cost quadratic in `u` whose Hessian in `u` is
  diagonal (a separable cost, as the paper's `|u|^2 / 2`): the box maximiser of a
  separable concave quadratic is the unconstrained maximiser clipped to the box, one
  component at a time. (For a non-diagonal Hessian it is not, and clipping would give
  a wrong Hamiltonian silently: refused at trace time.) The Hamiltonian is then `C^1`
  with a kink in its second derivatives where a bound becomes active.
- **`"barrier"`, a smoothing homotopy**, for any cost convex in `u`, including costs
  that do not depend on `u` at all (minimum time, bang-bang extremals): the cost gets
  the logarithmic barrier `epsilon * b(u)` of the box, with the weight `epsilon` from
  `args["epsilon"]` (traced, so a sweep in `epsilon` compiles once), which makes the
  maximiser unique, interior and smooth; it is found by the damped Newton iteration of
  the unbounded case, started inside the box, with implicit derivatives. As
  `epsilon -> 0` the extremals tend to those of the bounded problem.

The barrier of one control with both bounds finite is
`-log(4 (u - a) (b - u) / (b - a)^2)`, zero at the midpoint and positive elsewhere,
so that it adds nothing to the cost on a symmetric arc near the middle; with one finite
bound it is `-log(u - a)` (or `-log(b - u)`); an infinite pair adds nothing.

The switching function `sigma = w - dC/du (q, y, u*)` (with `C` the cost without the
barrier) is the multiplier of the box: zero where no bound is active, positive where
`u_max` is, negative where `u_min` is (for a cost without `u`, `sigma = w`: the
classical switching function of bang-bang control, whose sign gives the bound).
"""

import math
from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._core.checks import is_traced


SATURATIONS = ("clip", "barrier")


def convert_bounds(bounds):
    """`bounds` as given, an array pair made float arrays (shapes checked later)."""
    if bounds is None or callable(bounds):
        return bounds
    if not isinstance(bounds, tuple | list) or len(bounds) != 2:
        raise ValueError(
            "`bounds` must be a pair `(u_min, u_max)` of arrays (one entry per "
            "control, -inf/inf allowed), a function `bounds(args) -> (u_min, u_max)`, "
            f"or None; got {bounds!r}."
        )
    return tuple(jnp.asarray(b, dtype=float) for b in bounds)


def check_bounds(u_min, u_max, ny: int, saturation: str, where: str = "bounds"):
    """Shapes always; values (`u_min < u_max`, no NaN) when they are concrete.

    The order is strict for both saturations: an empty box has no maximiser, and a
    control with `u_min = u_max` is no control (the shooting Jacobian is singular in
    its direction; fix it in the system instead). Traced bounds are checked when
    the solve runs (`empty_box`, the result `infeasible_bounds`). `saturation` is
    unused now that both orders are strict, kept for the callers.

    **Raises:** `ValueError` naming `where` and the offending entries.
    """
    # A scalar bound is the same for every control.
    u_min, u_max = (jnp.broadcast_to(b, (ny,)) if jnp.ndim(b) == 0 else b
                    for b in (u_min, u_max))
    for name, b in (("u_min", u_min), ("u_max", u_max)):
        if jnp.shape(b) != (ny,):
            raise ValueError(
                f"`{where}`: `{name}` must be a scalar or have shape ({ny},), one "
                f"entry per control; got shape {jnp.shape(b)}."
            )
    if not is_traced((u_min, u_max)):
        lo, hi = np.asarray(u_min), np.asarray(u_max)
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise ValueError(f"`{where}` must not contain NaN; got {lo}, {hi}.")
        bad = lo >= hi
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(
                f"`{where}` must have u_min < u_max for every control (an empty box "
                "has no maximiser, and a control with u_min = u_max is fixed: put it "
                f"in the system instead); control {i} has u_min = {lo[i]} and u_max "
                f"= {hi[i]}."
            )
    return u_min, u_max


def check_bounds_at(problem, args) -> None:
    """Check a problem's bounds at concrete `args` before anything is traced: for
    bounds given as a function `bounds(args)` (the `ValueError`s of
    `check_bounds`, naming `bounds(args)`), which inside the compiled solve see
    only traced values. Does nothing for a problem without bounds, array bounds
    (checked when the problem was built) or traced `args`.

    For the barrier saturation, also the weight `args["epsilon"]` (`epsilon_from`).

    **Raises:** `ValueError` for `bounds(args)` that are not a pair, of the wrong
    shape, with NaN or with `u_min >= u_max`, and for a barrier weight that is not
    positive.
    """
    if problem is None or problem.bounds is None or is_traced(args):
        return
    if problem._saturation == "barrier":
        epsilon_from(args)  # concrete here: a weight <= 0 is refused
    if not callable(problem.bounds):
        return
    bounds = problem.bounds(args)
    if not isinstance(bounds, tuple | list) or len(bounds) != 2:
        raise ValueError(
            "`bounds(args)` must return a pair `(u_min, u_max)`; got "
            f"{type(bounds).__name__}."
        )
    u_min, u_max = (jnp.asarray(b, dtype=float) for b in bounds)
    check_bounds(u_min, u_max, problem.nu, problem._saturation, "bounds(args)")


def empty_box(u_min, u_max):
    """Traced: whether the box is empty for some control (`u_min >= u_max`, or NaN):
    the run-time side of `check_bounds`, for bounds that were traced."""
    return ~jnp.all(u_min < u_max)


def at_bounds(u, u_min, u_max) -> Array:
    """Traced: whether every control of `u` (shape `(ny,)`) is at one of its
    bounds, to `AT_BOUND` of the box's width (a barrier's maximiser never reaches a
    bound; one within that of it is pressed against it)."""
    width = u_max - u_min
    tol = jnp.where(jnp.isfinite(width), AT_BOUND * width, 0.0)
    near = ((jnp.isfinite(u_max) & (u >= u_max - tol))
            | (jnp.isfinite(u_min) & (u <= u_min + tol)))
    return jnp.all(near)


# A control within this fraction of the box's width from a bound is at it (for
# `at_bounds`): far below a converged barrier solution's distance at epsilon >= 1e-6
# (about epsilon over the switching function), far above the clip route's, exactly 0.
AT_BOUND = 1e-8


def epsilon_from(args) -> Float[Array, ""]:
    """The barrier weight `args["epsilon"]`, which must be positive: the barrier
    problem tends to the bounded one as `epsilon -> 0+`, and at `epsilon <= 0` it is
    no barrier (zero: the maximiser is not interior; negative: a concave maximand
    becomes convex), so a solve there would converge to a meaningless cost.

    A traced weight (a sweep in `epsilon`) that is not positive makes the
    Hamiltonian NaN there, so that the solve fails (`nonfinite_state`).

    **Raises:** `ValueError` if `args` has no `"epsilon"`, or a concrete one is not a
    positive finite scalar.
    """
    if not isinstance(args, dict) or "epsilon" not in args:
        raise ValueError(
            "A problem with `saturation='barrier'` takes the barrier weight through "
            f"`args`: pass `args={{'epsilon': value, ...}}`; got {args!r}."
        )
    eps = jnp.asarray(args["epsilon"])
    if eps.shape != ():
        raise ValueError(f'`args["epsilon"]` must be a scalar; got shape {eps.shape}.')
    if not is_traced(eps):
        value = float(np.asarray(eps))
        if not (math.isfinite(value) and value > 0):
            raise ValueError(
                f'`args["epsilon"]` (the barrier weight) must be positive and finite; '
                f"got {value}. The barrier problem approaches the bounded one as "
                "epsilon -> 0+."
            )
        return eps
    return jnp.where(eps > 0, eps, jnp.nan)


def _finite(a):
    return jnp.isfinite(a)


def barrier(u, u_min, u_max) -> Float[Array, ""]:
    """The box's logarithmic barrier `b(u)` (module docstring); `inf` outside the box,
    so that a Newton line search on it stays inside."""
    lo_f, hi_f = _finite(u_min), _finite(u_max)
    both = lo_f & hi_f
    # Safe stand-ins where a bound is infinite, so that no inf - inf reaches a log or
    # its derivative (a `where` does not stop a NaN gradient from the other branch).
    a = jnp.where(lo_f, u_min, u - 1.0)
    b = jnp.where(hi_f, u_max, u + 1.0)
    half = jnp.where(both, 0.5 * (b - a), 1.0)
    lo_gap, hi_gap = (u - a) / half, (b - u) / half
    # Outside the box a gap is negative: the barrier is +inf there, not NaN.
    term = lambda gap, on: jnp.where(  # noqa: E731
        on, jnp.where(gap > 0, -jnp.log(jnp.where(gap > 0, gap, 1.0)), jnp.inf), 0.0
    )
    return jnp.sum(term(lo_gap, lo_f) + term(hi_gap, hi_f))


def interior_point(u_min, u_max) -> Float[Array, " ny"]:
    """A starting point strictly inside the box: its centre, or one unit inside a
    single finite bound, or zero."""
    lo_f, hi_f = _finite(u_min), _finite(u_max)
    lo = jnp.where(lo_f, u_min, 0.0)
    hi = jnp.where(hi_f, u_max, 0.0)
    return jnp.where(
        lo_f & hi_f, 0.5 * (lo + hi),
        jnp.where(lo_f, lo + 1.0, jnp.where(hi_f, hi - 1.0, 0.0)),
    )


def bang(v, u_min, u_max) -> Float[Array, " ny"]:
    """The maximiser of `v.u` on the box: `u_max` where `v > 0`, `u_min` where `v < 0`
    (the centre where `v = 0`, a singular arc's point)."""
    centre = interior_point(u_min, u_max)
    return jnp.where(v > 0, u_max, jnp.where(v < 0, u_min, centre))


def affine_barrier_maximiser(v, u_min, u_max, eps) -> Float[Array, " ny"]:
    """The maximiser of `v.u - eps b(u)` on a box with finite bounds, in closed form.

    With `u = m + h s` (centre `m`, half-width `h`), `b = -log(1 - s^2)` and
    `omega = h v`, the condition `omega - 2 eps s / (1 - s^2) = 0` is the quadratic
    `omega s^2 + 2 eps s - omega = 0`, whose root in (-1, 1) is
    `s = omega / (eps + sqrt(eps^2 + omega^2))` (the form without cancellation), which
    tends to `sign(omega)` as `eps -> 0`: bang-bang. The root is by `hypot`, which does
    not overflow: `omega^2` does beyond 1e154, and then `s` read 0, the centre of the
    box, for a control pressed against its bound.
    """
    m, h = 0.5 * (u_min + u_max), 0.5 * (u_max - u_min)
    omega = h * v
    return m + h * omega / (eps + jnp.hypot(eps, omega))


class BarrierCost(eqx.Module):
    """`C(q, y, u) + epsilon b(u)`, the cost the barrier route maximises against."""

    cost: Callable
    bounds: Callable  # args -> (u_min, u_max)

    def __call__(self, q, y, u, args):
        u_min, u_max = self.bounds(args)
        return self.cost(q, y, u, args) + epsilon_from(args) * barrier(u, u_min, u_max)
