"""The continuation root finder: Newton with a Jacobian carried from point to point.

`ContinuationNewton` is an `optimistix.AbstractRootFinder` (init / step / terminate /
postprocess, run by `optimistix.root_find`'s loop) whose linear algebra is
`jax.scipy.linalg`'s LU rather than lineax's, so that it also runs inside
`jax.shard_map`, where lineax's structure checks currently fail (lineax issue #185).
`continuation_newton` is how `tdstar.sweep` calls it on the shooting equations.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .._core.results import RESULTS
from .._integrators.base import first_failure
from .bounded import bounds_result
from .point import Point, point_from_solution, solve_from
from .shooting import final_pass, horizon_result, Shooting, shooting_residual


class _NewtonState(eqx.Module):
    k: Int[Array, ""]  # corrections applied so far
    age: Int[Array, ""]  # corrections applied since the Jacobian was computed
    lu: Float[Array, "n n"]
    piv: Array
    have_lu: Bool[Array, ""]  # whether `lu` is a Jacobian's (else a placeholder)
    du_norm: Float[Array, ""]  # scaled norm of the last correction
    stop: Bool[Array, ""]
    rejected: Bool[Array, ""]
    evaluated: Float[Array, " n"]  # the last iterate `fn` was evaluated at...
    iterations: Int[Array, ""]  # ...and the corrections applied to reach it
    polished: Float[Array, " n"]  # that iterate with its next correction applied


class ContinuationNewton(optx.AbstractRootFinder):
    """Newton's method with a Jacobian carried from one parameter value to the next.

    The default root finder of `tdstar.sweep`. Along a continuation path the shooting
    Jacobian changes little from one value to the next, and computing it (forward-mode
    autodiff through every segment) costs about two residual evaluations. This method
    reuses the previous point's factorised Jacobian (a chord iteration) and recomputes
    it at the current iterate only when the iteration contracts slowly,
    `|du_k| > refresh |du_(k-1)|` (for independent solves it starts with a Jacobian at
    the guess). In continuation, a step whose Newton iteration, with a Jacobian fresh
    from the previous iterate, still contracts by less than `max_contraction` is
    rejected (and halved by `tdstar.sweep`, reported as
    `RESULTS.continuation_step_rejected`): the monotonicity test of Deuflhard's
    continuation methods (P. Deuflhard, "Newton Methods for Nonlinear Problems",
    Springer 2004, section 5.1), which keeps the iteration from jumping to another
    branch of solutions.

    Convergence: the unknowns `u` are accepted when the correction the iteration
    would apply next, `du = J~^{-1} R(u)`, is below `atol + rtol |u|` componentwise
    (in `norm`, the max norm by default): an estimate of the error of `u` itself, so
    the residual and cost reported are those computed at the returned unknowns, and a
    predictor already within tolerance costs one residual evaluation (`iterations =
    0`). With the default tolerances the unknowns agree with `tdstar.solve`'s to
    ~1e-11 on the obstacle problem.

    It is an `optimistix.AbstractRootFinder`, so `optimistix.root_find(fn,
    tdstar.ContinuationNewton(), y0, options=...)` works for any `fn(y, args) -> R`
    with `y` and `R` one-dimensional arrays of one size. The `options`, all optional:
    `"jacobian"` (a callable `(y, args) -> dR/dy`, default `jax.jacfwd` of `fn`),
    `"lu"`, `"piv"` (a carried factorisation, as from `jax.scipy.linalg.lu_factor`)
    with `"have_lu": True`, `"guarded"` (turn on the rejection test; a rejected
    step ends with `optimistix.RESULTS.nonlinear_divergence`) and `"branchless"`
    (under `jax.vmap`: the Jacobian refresh as a select rather than a `lax.cond`,
    which a vmap turns into a select anyway; `tdstar.sweep` sets it for
    `Independent(vmap=True)`). The final state holds
    the factorisation to carry on (`sol.state.lu`, `.piv`).

    **Arguments:**

    - `rtol`, `atol`: the tolerances on the unknowns (default `1e-12`).
    - `norm`: the norm of the scaled correction (default `optimistix.max_norm`).
    - `refresh`: the contraction rate above which the Jacobian is recomputed.
    - `max_contraction`: the contraction rate above which a step is rejected.

    **Raises:** `ValueError` unless `0 < refresh <= max_contraction < 1` and the
    tolerances are positive.
    """

    rtol: float = 1e-12
    atol: float = 1e-12
    norm: Callable = optx.max_norm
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

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        if "lu" in options:
            lu, piv = options["lu"], options["piv"]
        else:
            lu, piv = identity_lu(y.shape[0])
        zero = jnp.asarray(0)
        return _NewtonState(
            k=zero,
            age=jnp.asarray(2),  # a carried Jacobian is stale
            lu=lu,
            piv=piv,
            have_lu=jnp.asarray(options.get("have_lu", False)),
            du_norm=jnp.asarray(jnp.inf, y.dtype),
            stop=jnp.asarray(False),
            rejected=jnp.asarray(False),
            evaluated=y,
            iterations=zero,
            polished=y,
        )

    def step(self, fn, y, args, options, state, tags):
        s = state
        guarded = options.get("guarded", False)
        jacobian = options.get("jacobian")
        if jacobian is None:

            def jacobian(y_, args_):
                return jax.jacfwd(lambda u: fn(u, args_)[0])(y_)

        def scaled(du):
            return self.norm(du / (self.atol + self.rtol * jnp.abs(y)))

        R, aux = fn(y, args)
        healthy = jnp.all(jnp.isfinite(R))
        du = jsl.lu_solve((s.lu, s.piv), R)
        norm = scaled(du)
        rate = norm / s.du_norm
        # The correction `du = J~^{-1} R(u)` estimates the error of `u` itself (to
        # first order, for a Jacobian approximation J~ under which the iteration
        # contracts): `u` is accepted, with `fn`'s values at it, when that estimate is
        # within tolerance. So a good predictor costs a single evaluation.
        small = healthy & s.have_lu & (norm <= 1)
        # Deuflhard's monotonicity test: the Jacobian is fresh from the previous
        # iterate, yet the simplified Newton correction did not shrink enough.
        reject = (
            guarded & healthy & ~small & (s.k >= 1) & (s.age == 1)
            & ~(rate <= self.max_contraction)
        )
        refresh = (
            healthy & ~small & ~reject
            & (~s.have_lu | ((s.k >= 1) & ~(rate <= self.refresh)))
        )

        def fresh(_):
            lu_, piv_ = jsl.lu_factor(jacobian(y, args))
            return lu_, piv_, jsl.lu_solve((lu_, piv_), R)

        if options.get("branchless", False):
            # Under `jax.vmap` a `cond` on a batched predicate runs both branches
            # anyway; written as that select, because XLA:CPU (jax 0.10.2) was seen to
            # hang, idle, on the batched `cond` (`tdstar.sweep` with
            # `Independent(vmap=True)`, 50 or more points of the obstacle problem).
            new = fresh(None)
            lu, piv, du = (jnp.where(refresh, a, b)
                           for a, b in zip(new, (s.lu, s.piv, du)))
        else:
            # Only one branch runs: the Jacobian is paid for only when needed.
            lu, piv, du = jax.lax.cond(refresh, fresh, lambda _: (s.lu, s.piv, du),
                                       None)
        norm = jnp.where(refresh, scaled(du), norm)
        converged = small | (refresh & (norm <= 1))
        stop = converged | ~healthy | reject
        new_state = _NewtonState(
            k=s.k + jnp.where(stop, 0, 1),
            age=jnp.where(refresh, 0, s.age) + 1,
            lu=lu,
            piv=piv,
            have_lu=s.have_lu | refresh,
            du_norm=norm,
            stop=stop,
            rejected=reject,
            evaluated=y,
            iterations=s.k,
            polished=y - du,
        )
        return jnp.where(stop, y, y - du), new_state, aux

    def terminate(self, fn, y, args, options, state, tags):
        result = optx.RESULTS.where(
            state.rejected, optx.RESULTS.nonlinear_divergence, optx.RESULTS.successful
        )
        return state.stop, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def shooting_jacobian(shooting: Shooting, u, args):
    # `shooting_residual`'s custom JVP gives the exact block Jacobian (one forward pass
    # with 2n tangents per segment), cheaper than differentiating `final_pass`, which
    # also carries the cost quadrature.
    return jax.jacfwd(lambda u_: shooting_residual(u_, args, shooting))(u)


def identity_lu(nu):
    """A placeholder factorisation (`have_lu=False` says it is not a Jacobian's)."""
    return jnp.eye(nu), jnp.arange(nu, dtype=jnp.int32)


def _residual_and_outcome(u, args, shooting: Shooting):
    R, cost, ends, result = final_pass(shooting, u, args)
    # A failing flow (stage solve, non-finite state) stops the iteration at once: the
    # root finder sees a non-finite residual, and the flows' own result rides along.
    ok = result == RESULTS.successful
    return jnp.where(ok, R, jnp.nan), (cost, ends[-1], result, jnp.max(jnp.abs(R)))


def continuation_newton(shooting, method: ContinuationNewton, u0, args, carried,
                        guarded, max_steps, branchless=False):
    """`method` on the shooting equations from `u0`, with the carried factorisation.

    Returns the `Point`, the factorisation to carry on and the unknowns with their
    next correction applied (the predictor's data). `guarded` turns on the rejection
    of slowly contracting steps (off for a cold start from a user's guess, where
    Newton may well need a few poorly contracting iterations).
    """
    lu, piv, have_lu = carried
    options = dict(lu=lu, piv=piv, have_lu=have_lu, guarded=guarded,
                   jacobian=eqx.Partial(shooting_jacobian, shooting),
                   branchless=branchless)
    # `max_steps` corrections, then one more evaluation to accept or reject the last.
    sol = optx.root_find(
        eqx.Partial(_residual_and_outcome, shooting=shooting), method, u0, args,
        options, has_aux=True, max_steps=max_steps + 1, throw=False,
    )
    state = sol.state
    cost, end, flows_result, residual = sol.aux
    root_result = RESULTS.promote(sol.result)
    result = RESULTS.where(
        root_result == RESULTS.nonlinear_max_steps_reached, RESULTS.shooting_max_steps,
        RESULTS.where(
            root_result == RESULTS.nonlinear_divergence,
            RESULTS.continuation_step_rejected, root_result,
        ),
    )
    result = first_failure(flows_result, result)
    result = horizon_result(shooting, state.evaluated, result)
    result = bounds_result(shooting.bvp.problem, shooting.bvp.hamiltonian,
                           shooting.nodes(state.evaluated), args, result)
    point = Point(u=state.evaluated, result=result, iterations=state.iterations,
                  residual=residual, cost=cost, end=end)
    return point, (state.lu, state.piv, state.have_lu), state.polished


def solve_point(shooting, root_finder, u0, args, carried, guarded, max_steps,
                branchless=False):
    """One solve from `u0` with either kind of root finder.

    `carried` is `(lu, piv, have_lu)`: the factorised Jacobian that a
    `ContinuationNewton` starts from. Returns the `Point`, the factorisation to carry
    on, and the unknowns to extrapolate from (with the last correction applied).
    An optimistix root finder carries nothing and starts from scratch each time.
    `branchless`: the solve runs under `jax.vmap` (see `ContinuationNewton`).
    """
    if isinstance(root_finder, ContinuationNewton):
        return continuation_newton(shooting, root_finder, u0, args, carried, guarded,
                                   max_steps, branchless)
    sol = solve_from(shooting, u0, args, root_finder, max_steps)
    point = point_from_solution(shooting, sol)
    return point, carried, point.u
