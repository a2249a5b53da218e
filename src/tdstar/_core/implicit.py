"""One implicit solve with implicit derivatives, for every implicit equation in tdstar.

The stage equations of the implicit integrators and the Legendre inversion of a
problem built from mechanics are both `F(x, params) = 0`, solved for `x` by an
iteration whose number of steps depends on the data. Differentiating through that
iteration would make derivatives depend on the starting point and on when the loop
stopped; instead `implicit_solve` differentiates the solution by the implicit function
theorem, `dx = -F_x^{-1} F_p dp` at the converged `x`, for any iteration.
"""

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import jax.tree_util as jtu

from .tracing import jvp_nonzero


@eqx.filter_custom_jvp
def implicit_solve(params, x0, *, solve: Callable, residual: Callable,
                   linear_solve: Callable):
    """Solve `residual(x, params) = 0` for `x`; returns `(x, converged)`.

    **Arguments:**

    - `params`: what `F` depends on (a pytree); differentiated.
    - `x0`: the starting point of the iteration (its tangent is ignored: the solution
        does not depend on where the iteration started).
    - `solve`: `solve(params, x0) -> (x, converged)`, any iteration.
    - `residual`: `residual(x, params) -> F`, with the shape of `x`.
    - `linear_solve`: `linear_solve(x, params, b) -> F_x^{-1} b` with the *exact*
        Jacobian `F_x` at `x` (not the approximation the iteration used), for `b` of
        the shape of `x`. It is called once per tangent direction under `jacfwd`
        (batched by vmap), so a factorisation inside it is shared by all of them.

    The derivative rule is itself differentiable (it calls `implicit_solve` again),
    so higher derivatives (the Hessian of a built Hamiltonian) work.
    """
    return solve(params, x0)


@implicit_solve.def_jvp
def _implicit_solve_jvp(primals, tangents, *, solve, residual, linear_solve):
    params, x0 = primals
    t_params, _ = tangents
    x, ok = implicit_solve(
        params, x0, solve=solve, residual=residual, linear_solve=linear_solve
    )
    if t_params is None or not jtu.tree_leaves(t_params):
        return (x, ok), (jnp.zeros_like(x), None)
    F_p_dp = jvp_nonzero(lambda p: residual(x, p), params, t_params)
    return (x, ok), (-linear_solve(x, params, F_p_dp), None)


def dense_linear_solve(linearise: Callable) -> Callable:
    """`linear_solve` for `implicit_solve` from `linearise(x, params) -> F_x` (a
    matrix on the flattened `x`), solved by LU (transposable, so reverse mode works).
    """

    def linear_solve(x, params, b):
        F_x = linearise(x, params)
        return jnp.linalg.solve(F_x, b.reshape(-1, 1)).reshape(x.shape)

    return linear_solve




@eqx.filter_custom_jvp
def known_only_if(ok, x, inputs):
    """`x`, a function of `inputs` found by a solve, whose derivative is NaN where
    `ok` (the solve converged) is False.

    The outputs of a solve that did not converge are not the solution of anything,
    and the implicit function theorem at them gives a finite derivative of nothing
    (a `jax.grad` through a failed `tdstar.solve(..., throw=False)` returned one):
    NaN says so, as the value of a failed solve's derivative.

    The NaN does not pass through the solve's own derivative: there the tangent is
    multiplied by 0 (a linear solve refuses a non-finite right-hand side, in either
    mode), and the NaN comes by a term of its own, `nan * sum(d inputs)`, linear in
    the inputs' tangents, so that reverse mode transposes it straight to them.
    """
    del ok, inputs
    return x


@known_only_if.def_jvp
def _known_only_if_jvp(primals, tangents):
    ok, x, inputs = primals
    _, t_x, t_inputs = tangents
    dtype = jnp.result_type(x)
    keep = jnp.where(ok, 1.0, 0.0).astype(dtype)
    out = jnp.zeros_like(x) if t_x is None else t_x * keep
    t_leaves = [t for t in jtu.tree_leaves(t_inputs) if t is not None]
    if t_leaves:
        total = sum(jnp.sum(t) for t in t_leaves)
        out = out + jnp.where(ok, 0.0, jnp.nan).astype(dtype) * total
    return x, out
