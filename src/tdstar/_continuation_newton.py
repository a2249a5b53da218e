"""The continuation root finder: Newton with a Jacobian carried from point to point."""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array

from ._point import empty_point, Point, point_from_solution, solve_from
from ._results import RESULTS
from ._shooting import final_pass, Shooting, shooting_residual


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


def factorised_jacobian(shooting: Shooting, u, args):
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
    point: Point
    polished: Array  # u - du at the last iterate: the predictor's data


def continuation_newton(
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
            lu_, piv_ = factorised_jacobian(shooting, s.u, args)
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
                RESULTS.continuation_step_rejected,
                RESULTS.where(
                    out_of_steps, RESULTS.shooting_max_steps, RESULTS.successful
                ),
            ),
            result,
        )
        stop = converged | ~healthy | reject | out_of_steps
        point = Point(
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
        point=Point(
            u=u0, result=RESULTS.successful, iterations=jnp.asarray(0),
            residual=jnp.asarray(jnp.inf, u0.dtype),
            cost=jnp.asarray(jnp.nan, u0.dtype), end=jnp.zeros(2 * shooting.bvp.n),
        ),
        polished=u0,
    )
    final = jax.lax.while_loop(lambda s: ~s.stop, body, init)
    return final.point, final.lu, final.piv, final.polished


def identity_lu(nu):
    """A placeholder factorisation (`have_lu=False` says it is not a Jacobian's)."""
    return jnp.eye(nu), jnp.arange(nu, dtype=jnp.int32)


def solve_point(shooting, root_finder, u0, args, carried, guarded, max_steps):
    """One solve from `u0` with either kind of root finder.

    `carried` is `(lu, piv, have_lu)`: the factorised Jacobian that a
    `ContinuationNewton` starts from. Returns the `Point`, the factorisation to carry
    on, and the unknowns to extrapolate from (with the last correction applied).
    An optimistix root finder carries nothing and starts from scratch each time.
    """
    lu, piv, have_lu = carried
    if isinstance(root_finder, ContinuationNewton):
        point, lu, piv, polished = continuation_newton(
            shooting, root_finder, u0, args, lu, piv, have_lu, guarded, max_steps
        )
        return point, (lu, piv, jnp.asarray(True)), polished
    sol = solve_from(shooting, u0, args, root_finder, max_steps)
    point = point_from_solution(shooting, sol)
    return point, (lu, piv, have_lu), point.u
