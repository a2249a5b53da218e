"""The corrector of pseudo-arclength continuation: Newton's method on the bordered
system `R(u, lam) = 0, row . (x - x_base) = sigma`, with `ContinuationNewton`'s
chord and rejection rules, and the exact bordered Jacobian at its solution.
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, Bool, Float, Int

from .._core.results import RESULTS
from .._core.tracing import block_jacobian
from .._shooting.continuation_newton import ContinuationNewton
from .._shooting.point import Point
from .._shooting.shooting import final_pass
from .parameter import _with


# ---------------------------------------------------------------------------------
# One evaluation: a corrector solve and the bordered Jacobian at its solution.
# ---------------------------------------------------------------------------------


class _Context(eqx.Module):
    """What every evaluation along the branch shares."""

    shooting: Any
    method: ContinuationNewton
    args: Any  # with the parameter's starting value (replaced at each evaluation)
    path: tuple = eqx.field(static=True)
    weights: Float[Array, " nu1"]  # the diagonal of W
    max_steps: Int[Array, ""]  # corrections per solve (an array: no recompile)

    def at(self, lam):
        return _with(self.args, self.path, lam)

    def jacobian(self, x):
        """`[R_u, R_lam]` at `x = (u, lam)`, exact: one forward pass per segment with
        `2n + 1` tangents (the flow's block and its derivative in the parameter),
        then the assembly (and `bc`) differentiated as they are."""
        return jax.jacfwd(lambda x_: _residual(x_, self))(x)


def _ends(nodes, lam, ctx: _Context):
    ts = ctx.shooting.node_times(None)  # fixed horizon (refused when free)
    args = ctx.at(lam)
    ends, _ = ctx.shooting.flows(nodes, ts[:-1], ts[1:], args)
    return ends


# The segments' end states with their exact Jacobian in (state, parameter) as JVP,
# as `shooting_residual` has it in the state alone: under `jax.jacfwd` each
# segment's `2n x (2n + 1)` block is computed once, not once per tangent.
_ends = eqx.filter_custom_jvp(_ends)


@_ends.def_jvp
def _ends_jvp(primals, tangents):
    nodes, lam, ctx = primals
    t_nodes, t_lam, _ = tangents
    ts = ctx.shooting.node_times(None)  # fixed horizon (refused when free)

    ends, blocks = block_jacobian(
        lambda x, p: ctx.shooting.flows(x, ts[:-1], ts[1:], ctx.at(p[0]))[0],
        nodes, lam[None])
    t_nodes = jnp.zeros_like(nodes) if t_nodes is None else t_nodes
    t_lam = jnp.zeros_like(lam) if t_lam is None else t_lam
    t_ends = (jnp.einsum("kij,kj->ki", blocks[..., :-1], t_nodes)
              + blocks[..., -1] * t_lam)
    return ends, t_ends


def _residual(x, ctx: _Context):
    nodes = ctx.shooting.nodes(x[:-1])
    return ctx.shooting.assemble(nodes, _ends(nodes, x[-1], ctx), ctx.at(x[-1]))


class _Evaluation(eqx.Module):
    """A corrector solve and, where it converged, the bordered Jacobian there."""

    x: Float[Array, " nu1"]
    point: Point
    ok: Bool[Array, ""]
    refreshes: Int[Array, ""]  # Jacobians computed before convergence
    J: Float[Array, "nu nu1"]  # [R_u, R_lam] at x
    lu: Float[Array, "nu1 nu1"]  # LU of [[R_u, R_lam], [row]] at x
    piv: Int[Array, " nu1"]
    tau: Float[Array, " nu1"]  # its solution for the last unit vector
    sign: Float[Array, ""]  # the sign and log |.| of its determinant
    logdet: Float[Array, ""]


def _lu_det(lu, piv):
    d = jnp.diag(lu)
    swaps = jnp.sum(piv != jnp.arange(piv.shape[0], dtype=piv.dtype))
    sign = jnp.prod(jnp.sign(d)) * jnp.where(swaps % 2 == 0, 1.0, -1.0)
    return sign, jnp.sum(jnp.log(jnp.abs(d)))


def _unit(n):
    return jnp.zeros(n).at[-1].set(1.0)


class _Newton(eqx.Module):
    x: Array
    k: Array  # corrections applied
    lu: Array
    piv: Array
    have: Array  # whether `lu` is a Jacobian's
    age: Array  # corrections since it was computed
    prev: Array  # the scaled norm of the last correction
    G: Array  # the residual at x (kept for a Jacobian refreshed at x)
    jac_next: Array  # the next iteration computes the Jacobian at x
    final: Array  # converged: the Jacobian at x is the last thing to compute
    stop: Array
    cause: RESULTS
    aux: tuple
    refreshes: Array
    J: Array


def _evaluate(ctx: _Context, x_pred, x_base, row, sigma, lu, piv, have_lu, guarded):
    """Newton's method on `R(u, lam) = 0, row . (x - x_base) = sigma` from `x_pred`.

    A chord iteration with the factorisation `(lu, piv)` (when `have_lu`),
    refreshed at the iterate when it contracts by less than `method.refresh`, and
    (when `guarded`) rejected when it contracts by less than
    `method.max_contraction` with a Jacobian fresh from the previous iterate:
    `ContinuationNewton`'s rules on the bordered system. Where it converged, the
    exact bordered Jacobian at the solution, factorised: the tangent, the
    determinant and the chord matrix of the next evaluation come from it. Each
    iteration either evaluates the residual or computes the Jacobian, so that each
    is traced once.
    """
    method, shooting = ctx.method, ctx.shooting
    nu1 = x_pred.shape[0]

    def scaled(dx, x):
        return method.norm(dx / (method.atol + method.rtol * jnp.abs(x)))

    def residual_step(st: _Newton) -> _Newton:
        x = st.x
        R, cost, ends, result = final_pass(shooting, x[:-1],
                                           ctx.at(x[-1]))
        flows_ok = result == RESULTS.successful
        G = jnp.concatenate([jnp.where(flows_ok, R, jnp.nan),
                             (row @ (x - x_base) - sigma)[None]])
        aux = (cost, ends[-1], result, jnp.max(jnp.abs(R)))
        healthy = jnp.all(jnp.isfinite(G))
        dx = jsl.lu_solve((st.lu, st.piv), G)
        norm = scaled(dx, x)
        rate = norm / st.prev
        # The correction estimates the error of x itself: x is accepted when it is
        # within tolerance (and the Jacobian at x is then computed, for the tangent).
        small = healthy & st.have & (norm <= 1)
        reject = (guarded & healthy & ~small & (st.k >= 1) & (st.age == 1)
                  & ~(rate <= method.max_contraction))
        refresh = (healthy & ~small & ~reject
                   & (~st.have | ((st.k >= 1) & ~(rate <= method.refresh))))
        out_of_steps = ~small & ~refresh & (st.k >= ctx.max_steps)
        stop = ~healthy | reject | out_of_steps
        move = ~small & ~refresh & ~stop
        cause = RESULTS.where(
            reject, RESULTS.continuation_step_rejected,
            RESULTS.where(~healthy, RESULTS.nonfinite_state,
                          RESULTS.where(out_of_steps, RESULTS.shooting_max_steps,
                                        RESULTS.successful)))
        # A failing flow's own code is the first cause.
        cause = RESULTS.where(flows_ok, cause, result)
        return eqx.tree_at(
            lambda s: (s.x, s.k, s.age, s.prev, s.G, s.jac_next, s.final, s.stop,
                       s.cause, s.aux),
            st,
            (jnp.where(move, x - dx, x), st.k + jnp.where(move, 1, 0),
             st.age + jnp.where(move, 1, 0), jnp.where(move, norm, st.prev), G,
             small | refresh, small, stop, cause, aux),
        )

    def jacobian_step(st: _Newton) -> _Newton:
        x = st.x
        J = ctx.jacobian(x)
        lu_, piv_ = jsl.lu_factor(jnp.concatenate([J, row[None]]))
        dx = jsl.lu_solve((lu_, piv_), st.G)
        norm = scaled(dx, x)
        converged = st.final | (norm <= 1)
        out_of_steps = ~converged & (st.k >= ctx.max_steps)
        stop = converged | out_of_steps
        move = ~stop
        return eqx.tree_at(
            lambda s: (s.x, s.k, s.lu, s.piv, s.have, s.age, s.prev, s.jac_next,
                       s.stop, s.cause, s.refreshes, s.J),
            st,
            (jnp.where(move, x - dx, x), st.k + jnp.where(move, 1, 0), lu_, piv_,
             jnp.asarray(True), jnp.where(move, 1, 0), norm, jnp.asarray(False),
             stop, RESULTS.where(out_of_steps, RESULTS.shooting_max_steps,
                                 RESULTS.successful),
             st.refreshes + jnp.where(st.final, 0, 1), J),
        )

    nu = nu1 - 1
    init = _Newton(
        x=x_pred, k=jnp.asarray(0), lu=lu, piv=piv, have=jnp.asarray(have_lu),
        age=jnp.asarray(2), prev=jnp.asarray(jnp.inf), G=jnp.zeros(nu1),
        jac_next=jnp.asarray(False), final=jnp.asarray(False),
        stop=jnp.asarray(False), cause=RESULTS.successful,
        aux=(jnp.asarray(jnp.nan), jnp.zeros(2 * shooting.bvp.n), RESULTS.successful,
             jnp.asarray(jnp.inf)),
        refreshes=jnp.asarray(0), J=jnp.zeros((nu, nu1)),
    )
    st = jax.lax.while_loop(
        lambda s: ~s.stop,
        lambda s: jax.lax.cond(s.jac_next, jacobian_step, residual_step, s), init)
    ok = st.cause == RESULTS.successful
    cost, end, _, residual = st.aux
    point = Point(u=st.x[:-1], result=st.cause, iterations=st.k, residual=residual,
                  cost=cost, end=end)
    tau = jsl.lu_solve((st.lu, st.piv), _unit(nu1))
    sign, logdet = _lu_det(st.lu, st.piv)
    return _Evaluation(x=st.x, point=point, ok=ok, refreshes=st.refreshes, J=st.J,
                       lu=st.lu, piv=st.piv, tau=tau, sign=sign, logdet=logdet)
