"""The discretisation error of a shooting solution's cost, estimated.

The cost of `tdstar.solve` is the integrator's quadrature along its own discrete
flow, whose nodes solve the discrete shooting equations: both differ from the
exact extremal's by the integrator's error, and the residual (at round-off) says
nothing of it. The estimate here is a second, finer pass from the same nodes in the
same compiled program (no second solve): every segment flowed again on twice the
steps with explicit DOP853 (`tdstar.RungeKutta()`, order 8; an integrator of order 8
or more with itself, an adaptive one on tolerances 64 times tighter), which is
nearly the exact flow, and its cost corrected to first order for the defects that
this finer flow leaves at the nodes. (A problem so stiff that DOP853 on twice the
steps is unstable where the implicit integrator is not gives a wrong estimate, or
NaN.)

The correction (why the finer quadrature alone is not enough). Along an exact
extremal of `H` from `z_k = (x_k, p_k)` over a segment, the running cost is
`L = p.xdot - H` (`Hamiltonian.lagrangian`), so the segment's cost `C_k(z_k)`
varies as `dC_k = p(b).dx(b) - p(a).dx(a)` (the action's first variation, fixed
end times). The finer flows `e_k` from the discrete nodes leave the defects
`d_k = x(e_k) - x_(k+1)` (the last against the prescribed end). The exact solution
is `z_k + delta_k` with `Phi_k delta_k = delta_(k+1) - d_k` in `x`; summing the
variations, the interior terms telescope to `sum_k (p(e_k) - p_(k+1)).dx_(k+1)`,
a product of two errors (second order), and the ends give nothing (a fixed `x`
component does not move, a free one has `p = 0` there). What is left:

    J_exact = sum_k C_k(z_k) - sum_k p(e_k).d_k + O(err^2).

Measured on the obstacle at kappa = 0.01 (GL3, 8 segments of 4, 8, 16 steps,
against scipy's solve_bvp at tol 1e-8): the estimate is 1.006, 1.0007, 0.998 of
the true error (with GL3 itself as the finer pass, 0.89, 1.000, 0.998), where the
finer quadrature alone (`sum_k C_k(z_k)`) was -2.5, -0.16, 28 times it. With a
free final time the time terms `-H dt` are products of two errors too
(`H(z(t1)) = 0` is solved for); with `bc` the end terms are not known and left out
(then it is an estimate of the interior's error only).

Dividing by `1 - 2^-order` accounts for the finer flow's own error when it is the
same method (`err / 2^order` for a fixed-step method of that order).
"""

import dataclasses
from typing import ClassVar

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np

from .._core.results import RESULTS
from .._integrators.integrate import AbstractFixedStep, Adaptive


def _dense_tableau(tableau):
    """`(c, A, b)` of a diffrax Butcher tableau as dense numpy arrays (diffrax keeps
    `c` without its leading 0 and the strict lower triangle of `A` row by row)."""
    s = len(tableau.b_sol)
    c = np.concatenate([[0.0], np.asarray(tableau.c, float)])
    a = np.zeros((s, s))
    for i, row in enumerate(tableau.a_lower, start=1):
        a[i, : len(row)] = np.asarray(row, float)
    return c, a, np.asarray(tableau.b_sol, float)


# DOP853 (diffrax's `Dopri8` tableau: Hairer, Norsett and Wanner, Solving ODEs I,
# section II.10).
_DOP853 = _dense_tableau(dfx.Dopri8.tableau)


class ScannedDOP853(AbstractFixedStep):
    """DOP853 with fixed steps, its stages in a `lax.scan` (one copy of the vector
    field in the program, where `tdstar.RungeKutta` unrolls them): the finer pass
    of `cost_error`, cheap to compile. The same method as
    `tdstar.RungeKutta(diffrax.Dopri8())`, its stage sums as dense products."""

    order: ClassVar[int] = 8
    lockstep: ClassVar[bool] = True

    def step(self, hamiltonian, t, z, h, args, state, integrand=None):
        c, a, b = (jnp.asarray(x) for x in _DOP853)

        def stage(carry, i):
            ks, ls = carry
            zi = z + h * (a[i] @ ks)
            ti = t + c[i] * h
            ks = ks.at[i].set(hamiltonian.vector_field(ti, zi, args))
            if integrand is not None:
                ls = ls.at[i].set(integrand(ti, zi))
            return (ks, ls), None

        init = (jnp.zeros((b.shape[0],) + z.shape, z.dtype),
                jnp.zeros(b.shape, z.dtype))
        (ks, ls), _ = jax.lax.scan(stage, init, jnp.arange(b.shape[0]))
        return z + h * (b @ ks), RESULTS.successful, h * (b @ ls), state


# The order from which an integrator is its own finer pass; below it, DOP853's.
FINER_ORDER = 8
# How much tighter an adaptive integrator's tolerances are for its finer pass.
ADAPTIVE_TIGHTENING = 64.0


def _finer(integrator, steps):
    """The finer integrator and steps, and its error relative to the solve's."""
    if isinstance(integrator, Adaptive) and steps is None:
        finer = dataclasses.replace(
            integrator, rtol=integrator.rtol / ADAPTIVE_TIGHTENING,
            atol=integrator.atol / ADAPTIVE_TIGHTENING)
        return finer, None, 1 / ADAPTIVE_TIGHTENING
    order = integrator.order if isinstance(integrator, AbstractFixedStep) else None
    if order is not None and order < FINER_ORDER:
        # Explicit DOP853 on twice the steps: its error is orders of magnitude
        # below a lower-order method's, and without stage solves it costs a
        # fraction of them (obstacle, 8 x 8: 0.25 ms against GL3's 2.1 ms on twice
        # the steps, beside a 10 ms warm solve). Its stages in a loop
        # (`ScannedDOP853`): `tdstar.RungeKutta()` unrolls them, twelve copies
        # of the vector field, which added 2.5 s to the default solve's compilation.
        return ScannedDOP853(), 2 * steps, 0.0
    if order is None and isinstance(integrator, Adaptive):
        try:
            order = int(integrator.solver.order(None))
        except Exception:  # a solver whose order needs its terms: no rescaling
            order = None
    ratio = 0.0 if order is None else 2.0 ** -order
    return integrator, 2 * steps, ratio


def cost_error(bvp, integrator, steps, nodes, ts, args, cost):
    """An estimate of `|cost - exact cost|` for the solution with left nodes `nodes`
    (shape `(segments, 2n)`) at the node times `ts`, whose cost is `cost` (module
    docstring). NaN where the finer pass fails or is not finite. Not differentiated
    (a diagnostic: its derivative is zero).

    **Arguments:** the `tdstar.BVP`, the solve's integrator and steps, the nodes,
    the node times, `args` and the solve's cost.

    **Returns:** a non-negative scalar, or NaN.
    """
    nodes, ts, args, cost = jax.lax.stop_gradient((nodes, ts, args, cost))
    ham = bvp.hamiltonian
    n = bvp.n
    finer, finer_steps, ratio = _finer(integrator, steps)
    ends, results, costs = finer.segments(
        ham, nodes, ts[:-1], ts[1:], args, finer_steps,
        lambda t, z: ham.lagrangian(z, args))
    interior = ends[:-1, :n] - nodes[1:, :n]
    if bvp.end is not None:
        mask = bvp.end._masks(ham.nq, ham.ny, "end")
        values = bvp.end._values(ham.nq, ham.ny)
        last = jnp.where(mask, ends[-1, :n] - values, 0.0)
    else:
        last = jnp.zeros((n,), ends.dtype)
    defects = jnp.concatenate([interior, last[None]])
    exact = jnp.sum(costs) - jnp.sum(ends[:, n:] * defects)
    estimate = jnp.abs(cost - exact) / (1 - ratio)
    ok = jnp.all(results == RESULTS.successful) & jnp.isfinite(estimate)
    return jnp.where(ok, estimate, jnp.nan)


# `solve(..., rtol=...)`: the most steps per segment it will choose.
MAX_STEPS = 4096


def check_rtol(rtol, integrator, steps):
    """`rtol` as a float (or `None`), checked for `tdstar.solve`.

    **Raises:** `ValueError` for an `rtol` that is not a finite positive number, or
    one given with an adaptive integrator adapting its steps (`steps=None`: its
    tolerances choose the steps instead).
    """
    if rtol is None:
        return None
    if isinstance(rtol, bool) or not isinstance(rtol, int | float):
        raise ValueError(f"`rtol` must be a positive float or None; got {rtol!r}.")
    if not 0 < rtol < float("inf"):
        raise ValueError(f"`rtol` must be a finite float > 0; got {rtol!r}.")
    if steps is None:
        raise ValueError(
            "`rtol` chooses the steps of a fixed-step integrator; "
            f"`{type(integrator).__name__}` with `steps=None` adapts its own steps "
            "to its `rtol` and `atol`: set those instead (or give `steps`)."
        )
    return float(rtol)


def refined_steps(integrator, steps: int, error, cost, rtol: float) -> int | None:
    """The steps per segment for the next solve of `solve(..., rtol=...)`, or `None`
    when `error <= rtol |cost|` (done), the error is unknown (NaN), or `MAX_STEPS`
    is reached.

    The error of a method of order `p` scales as `steps^-p`: the steps are scaled by
    `(error / (rtol |cost|))^(1/p)`, rounded up to a power of two times the
    `steps` given (the rounding is the margin: a few step counts, each one
    compiled program, serve every tolerance), at least doubled. Where that falls
    short (kinks of bounded controls lower the order) the next solve refines
    again.
    """
    error, cost = float(error), float(cost)
    target = rtol * abs(cost)
    if not error > target or steps >= MAX_STEPS:  # (NaN: not greater)
        return None
    order = integrator.order if isinstance(integrator, AbstractFixedStep) else 1
    factor = max(2.0, (error / target) ** (1.0 / order))
    new = steps
    while new < steps * factor and new < MAX_STEPS:
        new *= 2
    return min(new, MAX_STEPS)
