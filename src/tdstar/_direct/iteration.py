"""The SQP iteration of `direct`: Newton steps on the KKT system with IPOPT's inertia
correction, the projection of the guess onto the constraints, backtracking on the
augmented-Lagrangian merit function with a growing step limit, and a free final
time's search along the starting path.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .._core.results import RESULTS
from .discrete import (
    _Discrete,
    _horizon_terms,
    _kkt_blocks,
    _kkt_gradient,
    _objective_and_constraints,
    _with_horizon,
)
from .linalg import (
    _back_substitute,
    _condense,
    _factor,
    _factor_in_order,
    _forward,
    _pivot_plan,
)


# IPOPT's inertia correction constants (Wachter and Biegler 2006, Algorithm IC).
_DELTA_FIRST = 1e-4
_DELTA_MIN = 1e-20
_DELTA_MAX = 1e40
_GROW_FIRST, _GROW, _SHRINK = 100.0, 8.0, 1.0 / 3.0
_DELTA_C = 1e-10


def _newton_step(disc: _Discrete, X, M, F, delta_last, args, horizon=None):
    """The inertia-corrected Newton step on the KKT system.

    With `horizon = (F_T, b, d)` (a free final time: `_horizon_terms`), the KKT
    matrix is bordered by the unknown `T`: `[[K, b], [b^T, d]]`. Its step is two
    solves with `K`'s factors and the scalar Schur complement `s = d - b^T K^{-1} b`;
    by Haynsworth's inertia additivity the bordered matrix has `K`'s negative
    eigenvalues plus one if `s < 0`, and `T`, a primal unknown, is shifted with the
    others.

    Returns the step `(dX, dM, dT)` (`dT = 0` for a fixed horizon), the shift used,
    and whether a correct inertia was found (exactly `(N + 1) nc` negative
    eigenvalues, one per multiplier and dummy, none zero).
    """
    n, nz, nc, N = disc.nq + disc.ny, disc.nz, disc.nc, disc.N
    ni = nz + nc
    D, B = _kkt_blocks(disc, X, M, args)
    primal = jnp.concatenate([jnp.ones((N + 1, nz)), jnp.zeros((N + 1, nc)),
                              disc.free()], axis=1)
    dual = jnp.concatenate([jnp.zeros((N + 1, nz)), jnp.ones((N + 1, nc)),
                            jnp.zeros((N + 1, n))], axis=1)
    want = (N + 1) * nc
    b = None if horizon is None else horizon[1]

    def solves(shift):
        """`K^{-1} (-F)`, `K^{-1} b` (zero for a fixed horizon), the negative
        eigenvalues, and whether a pivot was singular."""

        Ds = D + jax.vmap(jnp.diag)(shift)

        def with_(factors, neg, small):
            # (One solve for both right-hand sides: one copy of it in the program.)
            if b is None:
                w = factors.solve(-F)
                return w, jnp.zeros_like(w), neg, small
            w, v = jax.vmap(factors.solve)(jnp.stack([-F, b]))
            return w, v, neg, small

        # The static pivots (for Gauss, with the stage unknowns eliminated first:
        # `_condense`); where a pivot is weak, each block's eigendecomposition.
        if disc.nz:
            factors, neg, weak = _condense(D, B, shift, *disc.condensed_plans())

            def robust(_):
                Sinv, rt, neg, small = _factor_in_order(D, B, shift, -F, mode="robust")
                w = _back_substitute(Sinv, rt, B)
                v = (jnp.zeros_like(w) if b is None else
                     _back_substitute(Sinv, _forward(Sinv, B, b), B))
                return w, v, neg, small

            return jax.lax.cond(
                weak, robust, lambda _: with_(factors, neg, jnp.zeros((), bool)), None)
        factors, neg, weak = _factor(Ds, B, _pivot_plan(disc.nq, n + ni))
        return with_(*jax.lax.cond(weak, lambda _: _factor(Ds, B, robust=True),
                                   lambda _: (factors, neg, jnp.zeros((), bool)),
                                   None))

    def attempt(delta, delta_c):
        w, v, neg, small = solves(delta * primal - delta_c * dual)
        if horizon is None:
            return w, jnp.zeros(()), (neg == want) & ~small, small
        F_T, _, d = horizon
        schur = d + delta - jnp.sum(b * v)
        weak = ~(jnp.abs(schur) > 1e-13 * (1 + jnp.abs(d)))
        dT = (-F_T - jnp.sum(b * w)) / jnp.where(weak, 1.0, schur)
        neg = neg + (schur < 0)
        small = small | weak
        return w - dT * v, dT, (neg == want) & ~small, small

    # One `attempt` in the loop, the first try at no shift, so that the program holds
    # one copy of the factorisation (with two, one before the loop, the direct solve
    # took longer to compile).
    scale_c = _DELTA_C * jnp.max(jnp.abs(D))

    def cond(state):
        tries, delta, _, _, _, ok = state
        return (tries == 0) | (~ok & (delta < _DELTA_MAX))

    def body(state):
        tries, delta, delta_c, _, _, _ = state
        delta = jnp.where(
            tries == 0, 0.0,
            jnp.where(
                delta == 0,
                jnp.where(delta_last == 0, _DELTA_FIRST,
                          jnp.maximum(_DELTA_MIN, _SHRINK * delta_last)),
                jnp.where(delta_last == 0, _GROW_FIRST, _GROW) * delta,
            ),
        )
        w, dT, ok, small = attempt(delta, delta_c)
        # A singular pivot (rank-deficient constraints, or a degenerate block) is not
        # cured by the primal shift alone: then also shift the dual block, as IPOPT
        # does (decided at the unshifted try).
        delta_c = jnp.where(tries == 0, jnp.where(small, scale_c, 0.0), delta_c)
        return tries + 1, delta, delta_c, w, dT, ok

    w0 = jnp.zeros((N + 1, n + ni))
    _, delta, _, w, dT, ok = jax.lax.while_loop(
        cond, body, (0, jnp.zeros(()), jnp.zeros(()), w0, jnp.zeros(()),
                     jnp.asarray(False))
    )
    return w[:, ni:], w[1:, :ni], dT, delta, ok


_PROJECTION_STEPS = 20
_PROJECTION_REFACTOR = 5
# Projected to |c| < 1e-6, not to round-off: Newton's first step removes the rest
# (quadratically), and the last chord steps, to 1e-12, were a large part of the
# whole solve (the iterations and the optimum reached, in the branch study of
# tests/test_direct.py's kappas and N = 32..256, unchanged). At 1e-3 one of the
# sixteen went to the mirror optimum.
_PROJECTION_TOL = 1e-6


def _normal_equations(disc: _Discrete, X, Z, args):
    """The constraint Jacobian at `(X, Z)` in its interval blocks and the factors of
    the normal matrix `J F J^T` (`F` the free components: the fixed ones do not
    move).

    `c_k` depends on `x_k`, `z_k` and `x_{k+1}` only: `J` has the blocks
    `A_k = dc_k/dx_k`, `G_k = dc_k/dz_k` and `C_k = dc_k/dx_{k+1}`, and `J F J^T` is
    block tridiagonal with `nc x nc` blocks, `A_k A_k^T + G_k G_k^T + C_k C_k^T` on
    the diagonal and `C_k A_{k+1}^T` beside it, and positive definite where the
    constraints are independent: its block LDL^T needs no pivoting nor inertia
    (`_factor_in_order` with 1 x 1 pivots in any order; where one is weak, LU).
    Returns `(A, G, C, Sinv, U)`, `U[k]` the block of rows `k - 1`, columns `k` (`G`
    is empty for the midpoint rule).
    """
    F = disc.free()
    if disc.nz:
        A, G, C = jax.vmap(jax.jacfwd(
            lambda a, z, b: disc.constraint(a, z, b, args), (0, 1, 2)))(
            X[:-1], Z, X[1:])
    else:
        A, C = jax.vmap(jax.jacfwd(
            lambda a, b: disc.constraint(a, None, b, args), (0, 1)))(X[:-1], X[1:])
        G = jnp.zeros(A.shape[:2] + (0,))
    A, C = A * F[:-1, None, :], C * F[1:, None, :]
    T = jnp.einsum("kin,kjn->kij", A, A) + jnp.einsum("kin,kjn->kij", C, C)
    if disc.nz:
        T = T + jnp.einsum("kin,kjn->kij", G, G)
    U = jnp.concatenate([jnp.zeros_like(T[:1]),
                         jnp.einsum("kin,kjn->kij", C[:-1], A[1:])])
    Sinv, _, _, _ = _factor_in_order(T, U, jnp.zeros(T.shape[:2]),
                                     jnp.zeros(T.shape[:2]), inertia=False)
    return A, G, C, Sinv, U


def _normal_solve(A, G, C, Sinv, U, v, vz, c):
    """`lam = (J F J^T)^{-1} (J (v, vz) + c)` with the factors of `_normal_equations`,
    and `J^T lam` at the nodes and in the intervals' `z` (`v` at the nodes, zero on
    the fixed components; `vz` in the intervals)."""
    rhs = jnp.einsum("kin,kn->ki", A, v[:-1]) + jnp.einsum("kin,kn->ki", C, v[1:]) + c
    if G.shape[-1]:
        rhs = rhs + jnp.einsum("kin,kn->ki", G, vz)
    lam = _back_substitute(Sinv, _forward(Sinv, U, rhs), U)
    JT = jnp.zeros_like(v).at[:-1].add(jnp.einsum("kin,ki->kn", A, lam))
    JT = JT.at[1:].add(jnp.einsum("kin,ki->kn", C, lam))
    return lam, JT, jnp.einsum("kin,ki->kn", G, lam)


def _project(disc: _Discrete, X0, Z0, args):
    """A point of D_d^(2) near the guess: `min |X - X0|^2 + |Z - Z0|^2` s.t.
    `c(X, Z) = 0`, nearly.

    A configuration path with made-up velocities violates the constraints (a
    heading that does not follow the path); the optimisation started there takes
    large first steps that may leave the guess's branch. Projecting first keeps
    the path where the user put it. Gauss-Newton steps (the constraint's curvature
    neglected: linear convergence, about 0.3 per step on the obstacle): each is the
    least-squares step `dX = r - J^T lam`, `J J^T lam = J r + c`, `r = X0 - X` on the
    free components (the solution of `[[I, J^T], [J, 0]] [dX; lam] = [r; -c]`, by
    the normal equations' `nc x nc` blocks instead of that matrix's `2 nq + ny`:
    `_normal_equations`). After the first `_PROJECTION_REFACTOR` steps `J` and its
    factors are kept and only `r` and `c` change (chord steps, at the same rate: a
    constraint evaluation and the two triangular sweeps, against a factorisation),
    until `|c| < _PROJECTION_TOL`. The limit then differs from the nearest point at
    the size of the last refactorised step. Refactorising at every step cost
    two-thirds of the whole solve at 64 intervals; minimum-norm Newton steps
    instead, quadratic, landed on the obstacle's mirror optimum more often from the
    bent path. (For Gauss collocation, `Z` holds the stage slopes.)
    """
    free = disc.free()

    def constraints(X, Z):
        return _objective_and_constraints(disc, X, Z, args)[1]

    def cond(carry):
        _, _, k, c, _ = carry
        return (jnp.max(jnp.abs(c)) > _PROJECTION_TOL) & (k < _PROJECTION_STEPS)

    def body(carry):
        X, Z, k, c, factors = carry
        factors = jax.lax.cond(k < _PROJECTION_REFACTOR,
                               lambda: _normal_equations(disc, X, Z, args),
                               lambda: factors)
        r, rz = (X0 - X) * free, Z0 - Z
        _, JT, JTz = _normal_solve(*factors, r, rz, c)
        X, Z = X + r - JT, Z + rz - JTz
        return X, Z, k + 1, constraints(X, Z), factors

    # (The loop's initial factors are placeholders of the right shapes: the first
    # step refactorises.)
    blank = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(
        lambda: _normal_equations(disc, X0, Z0, args)))
    X, Z, _, _, _ = jax.lax.while_loop(
        cond, body, (X0, Z0, 0, constraints(X0, Z0), blank))
    ok = jnp.all(jnp.isfinite(X)) & jnp.all(jnp.isfinite(Z))
    return jnp.where(ok, X, X0), jnp.where(ok, Z, Z0)


def _least_squares_multipliers(disc: _Discrete, X, Z, F0, args):
    """`mu` minimising `|grad f + J^T mu|` at the guess (`F0` the KKT gradient at
    `mu = 0`, zero on the fixed components): `J J^T mu = -J grad f`, by the normal
    equations (`_normal_equations`); `grad f` in `X` and in `Z`."""
    g, gz = F0[:, disc.ni :], F0[1:, : disc.nz]
    mu, _, _ = _normal_solve(*_normal_equations(disc, X, Z, args), -g, -gz,
                             jnp.zeros((disc.N, disc.nc)))
    return mu


class _State(eqx.Module):
    X: Array
    M: Array
    F: Array
    T: Array  # the horizon (for a fixed one, constant)
    F_T: Array  # the Lagrangian's derivative in T (for a fixed horizon, zero)
    penalty: Array
    delta: Array
    step: Array
    result: RESULTS


_ARMIJO = 1e-4
# SNOPT's "major step limit", growing: far from a solution a Newton step of the KKT
# system can jump across a thin barrier of the cost (the obstacle's kappa / r^2 at
# kappa = 0.01: from the bent path, first steps moved nodes by up to 4, in a unit
# square, and landed on the mirror optimum at some node counts and not at others).
# Limiting the first trial step to 0.1 (1 + |X|), doubled at each iteration (so that
# after a few iterations it no longer binds), the solve lands on the guess's side at
# every N and kappa tested, in between four fewer and two more iterations.
_STEP_LIMIT = 0.1
_MAX_BACKTRACKS = 40
# Below this KKT residual the full Newton step is taken without the line search: the
# merit function's decrease is then at round-off (|dphi| ~ |F|^2) and cannot be
# measured, while Newton's local quadratic convergence needs no globalisation.
_LOCAL = 1e-7
# Nor can it be measured where the predicted decrease `|dphi|` is below the round-off
# of the merit function itself (~ eps |phi| for each of its terms): then too the full
# step is taken. (Measured, obstacle at kappa = 0.25, N = 128: at |F| = 1.4e-7,
# dphi = -8e-16 against phi = 17; the Armijo test on round-off cut the next two steps
# to 1/32 and 1/2, two iterations more.)
_ROUNDOFF = 1e3 * float(np.finfo(np.float64).eps)


def _merit(disc, X, M, penalty, args):
    f, c = _objective_and_constraints(disc, X, M, args)
    return f + jnp.sum(M[:, disc.nz :] * c) + 0.5 * penalty * jnp.sum(c**2), c


# The horizons a free final time's search tries from the starting one `T0`:
# `T0 2^(j/4)`, j = -8..8 (a factor 4 each way, 19% apart), then a parabola in j
# through the best and its neighbours.
_HORIZON_GRID = 2.0 ** (np.arange(-8, 9) / 4)


def _rescaled(disc: _Discrete, X, Z, r):
    """The same path traversed in `r` times the time: velocities `y` and Gauss's
    q-slopes `K` over `r`, its y-slopes `W` over `r^2`. On the horizon `r T` it
    satisfies the constraints exactly as the path did on `T` (`h K`, `h rho y` and
    `h W` against `y` are invariant)."""
    if hasattr(disc, "rescaled"):  # a kinematic problem's (`_direct.kinematic`)
        return disc.rescaled(X, Z, r)
    nq, nqs = disc.nq, disc.stages * disc.nq
    X = jnp.concatenate([X[:, :nq], X[:, nq:] / r], axis=1)
    if disc.nz:
        Z = jnp.concatenate([Z[:, :nqs] / r, Z[:, nqs:] / r**2], axis=1)
    return X, Z


def _search_horizon(disc: _Discrete, X, Z, args):
    """The horizon to start a free final time's iteration from, for a path `(X, Z)`
    on the constraints at the starting horizon `T0` (not a converged Solution's): the
    minimiser of the discrete objective over `_HORIZON_GRID T0` along the path
    traversed faster or slower (`_rescaled`), refined by a parabola in the grid's
    exponent. Returns `(X, Z, T)` rescaled to it.

    Why: the Newton iteration moves `T` slowly from a poor guess (the sleigh from
    rest to rest from T = 1, T* = 1.445: 1.0, 1.02, 1.10, 1.31, 1.43, 1.445 over
    seven iterations, against six for the fixed horizon at T*), while the path's own
    best horizon costs one vectorised evaluation of the objective at 17 horizons.
    Only where the ends stay satisfied: every fixed end velocity is zero (rest), or
    the rescaled path would leave them; else `T0` as it is.
    """
    T0 = disc.t1 - disc.t0
    nq = disc.nq
    fixed_y = np.concatenate([disc.fixed0[nq:], disc.fixed1[nq:]]).astype(bool)
    values_y = jnp.concatenate([disc.values0[nq:], disc.values1[nq:]])
    at_rest = jnp.all(jnp.where(fixed_y, values_y == 0, True))

    def objective(r):
        Xr, Zr = _rescaled(disc, X, Z, r)
        f, _ = _objective_and_constraints(_with_horizon(disc, r * T0), Xr, Zr, args)
        return jnp.where(jnp.isfinite(f), f, jnp.inf)

    grid = jnp.asarray(_HORIZON_GRID)
    f = jax.vmap(objective)(grid)
    k = jnp.argmin(f)
    j = jnp.clip(k, 1, grid.shape[0] - 2)
    fm, f0, fp = f[j - 1], f[j], f[j + 1]
    curvature = fm - 2 * f0 + fp
    # The parabola's vertex, within half a grid step of the best point; none where
    # the three values are not convex and finite (then the best point itself).
    convex = jnp.isfinite(curvature) & (curvature > 0)
    vertex = 0.5 * (fm - fp) / jnp.where(convex, curvature, 1.0)
    shift = jnp.where(convex, jnp.clip(vertex, -0.5, 0.5), 0.0)
    # (At either end of the grid, its end: the iteration goes on from there.)
    r = jnp.where(k == j, 2.0 ** ((j - (grid.shape[0] - 1) // 2 + shift) / 4), grid[k])
    r = jnp.where(at_rest & jnp.isfinite(f[k]), r, 1.0)
    Xr, Zr = _rescaled(disc, X, Z, r)
    return Xr, Zr, r * T0


def _iterate(disc: _Discrete, X, M, args, max_steps, tol, search_horizon=False):
    free_time = disc.free_time

    def at(T):
        return _with_horizon(disc, T) if free_time else disc

    def gradient(X, M, T):
        F, _ = _kkt_gradient(at(T), X, M, args)
        F_T = _horizon_terms(at(T), X, M, args)[0] if free_time else jnp.zeros(())
        return F, F_T

    def norm(F, F_T):
        return jnp.maximum(jnp.max(jnp.abs(F)), jnp.abs(F_T))

    def cond(s: _State):
        return (norm(s.F, s.F_T) > tol) & (s.step < max_steps) & (
            s.result == RESULTS.successful
        )

    def body(s: _State):
        d = at(s.T)
        horizon = _horizon_terms(d, s.X, s.M, args) if free_time else None
        dX, dM, dT, delta, ok = _newton_step(d, s.X, s.M, s.F, s.delta, args,
                                             horizon)
        phi, c = _merit(d, s.X, s.M, s.penalty, args)
        # Directional derivative of the merit function along (dX, dT, dM): with
        # W dx + J^T dM = -grad_x Lagrangian and J dx = -c (the Newton equations, x
        # the primal unknowns X, Z and T), dphi = -dx^T W dx + 2 c.dM - r |c|^2,
        # and dx^T W dx = -Fx.dx + c.dM.
        nz, ni = disc.nz, disc.ni
        cdm = jnp.sum(c * dM[:, nz:])
        dWd = (-jnp.sum(s.F[:, ni:] * dX) - jnp.sum(s.F[1:, :nz] * dM[:, :nz])
               - s.F_T * dT + cdm)
        c2 = jnp.sum(c**2)
        need = jnp.where(c2 > 0, 2 * (2 * cdm - dWd) / jnp.where(c2 > 0, c2, 1.0), 0.0)
        penalty = jnp.maximum(s.penalty, need + 1.0)
        dphi = -dWd + 2 * cdm - penalty * c2
        phi = phi + (penalty - s.penalty) * 0.5 * c2
        local = (norm(s.F, s.F_T) < _LOCAL) | (
            jnp.abs(dphi) <= _ROUNDOFF * (1 + jnp.abs(phi)))
        # The step limit (module docstring): the first trial step moves no node
        # component (nor the horizon) by more than `_STEP_LIMIT 2^k (1 + |X|)` at
        # iteration k. (Gauss's stage slopes are left out: they follow the nodes, and
        # are rates, on another scale.)
        limit = _STEP_LIMIT * 2.0 ** s.step * (1 + jnp.max(jnp.abs(s.X)))
        size = jnp.maximum(jnp.max(jnp.abs(dX)), jnp.abs(dT))
        first = jnp.where(local | (size <= limit), 1.0,
                          limit / jnp.where(size > 0, size, 1.0))

        def ls_cond(carry):
            alpha, accepted, k = carry
            return ~accepted & (k < _MAX_BACKTRACKS)

        def ls_body(carry):
            alpha, _, k = carry
            alpha = jnp.where(k == 0, first, alpha / 2)
            T = s.T + alpha * dT
            trial, _ = _merit(at(T), s.X + alpha * dX, s.M + alpha * dM, penalty,
                              args)
            # (A horizon that is not positive is no trajectory: a step to it is
            # refused and shortened.)
            accepted = jnp.isfinite(trial) & (T > 0) & (
                local | (trial <= phi + _ARMIJO * alpha * dphi)
            )
            return alpha, accepted, k + 1

        alpha, accepted, _ = jax.lax.while_loop(
            ls_cond, ls_body, (jnp.ones(()), jnp.asarray(False), 0)
        )
        X = s.X + alpha * dX
        M = s.M + alpha * dM
        T = s.T + alpha * dT
        F, F_T = gradient(X, M, T)
        result = RESULTS.where(ok, RESULTS.successful, RESULTS.singular)
        result = RESULTS.where(accepted, result, RESULTS.nonlinear_divergence)
        result = RESULTS.where(jnp.all(jnp.isfinite(F)) & jnp.isfinite(F_T), result,
                               RESULTS.nonfinite_state)
        keep = result == RESULTS.successful
        return _State(
            X=jnp.where(keep, X, s.X), M=jnp.where(keep, M, s.M),
            F=jnp.where(keep, F, s.F), T=jnp.where(keep, T, s.T),
            F_T=jnp.where(keep, F_T, s.F_T), penalty=penalty, delta=delta,
            step=s.step + 1, result=result,
        )

    # The projection, the horizon of a free final time searched along the path
    # (`_search_horizon`), and the first multipliers on it.
    T0 = disc.t1 - disc.t0
    X, Z = _project(disc, X, M[:, : disc.nz], args)
    if free_time and search_horizon:
        X, Z, T0 = _search_horizon(disc, X, Z, args)
    M = jnp.concatenate([Z, jnp.zeros((disc.N, disc.nc))], axis=1)
    F, _ = _kkt_gradient(at(T0), X, M, args)
    M = jnp.concatenate([Z, _least_squares_multipliers(at(T0), X, Z, F, args)],
                        axis=1)
    F, F_T = gradient(X, M, T0)
    init = _State(X=X, M=M, F=F, T=T0, F_T=F_T, penalty=jnp.ones(()),
                  delta=jnp.zeros(()), step=jnp.zeros((), int),
                  result=RESULTS.successful)
    init = eqx.tree_at(
        lambda s: s.result, init,
        RESULTS.where(jnp.all(jnp.isfinite(F)) & jnp.isfinite(F_T),
                      RESULTS.successful, RESULTS.nonfinite_state),
    )
    s = jax.lax.while_loop(cond, body, init)
    result = RESULTS.where(
        (s.result == RESULTS.successful) & (norm(s.F, s.F_T) > tol),
        RESULTS.nonlinear_max_steps_reached, s.result,
    )
    return s, result
