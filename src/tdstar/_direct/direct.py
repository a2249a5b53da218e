"""The paper's discrete variational problem on D_d^(2) (section 6) as a direct solver.

Nodes `t_k = t0 + k h`, `k = 0..N`, `h = (t1 - t0) / N`; unknowns `x_k = (q_k, y_k)`
on D. The discrete second-order bundle D_d^(2) is cut out by the midpoint constraint

    c_k = q_{k+1} - q_k - h rho(qbar_k) ybar_k = 0,   qbar_k = (q_k + q_{k+1}) / 2,
                                                      ybar_k = (y_k + y_{k+1}) / 2

(the paper prints `rho((q_0 + q_0) / 2)`: a misprint for the midpoint, see
docs/errata.md), and the discrete Lagrangian is

    L_d(x_k, x_{k+1}) = h L(qbar_k, ybar_k, (y_{k+1} - y_k) / h)

with `L` the Lagrangian on D^(2) of equation (lagrangiancontrol). `direct` minimises
`sum_k L_d` subject to the `c_k` and the boundary conditions of the BVP's
`tdstar.Fixed` ends.

The discrete costates (derivation; docs/direct.md has it at more length). With
multipliers `mu_k` (one `nq`-vector per interval), the Lagrangian of the constrained
problem is `sum_k l_k(x_k, x_{k+1}, mu_k)`, `l_k = L_d + mu_k . c_k`. Its stationarity
in an interior `x_k` reads

    D_2 l_{k-1}(x_{k-1}, x_k) + D_1 l_k(x_k, x_{k+1}) = 0,

which says that the two discrete Legendre transforms of the augmented discrete
Lagrangian agree at node k:

    p_k := -D_1 l_k(x_k, x_{k+1}, mu_k) = D_2 l_{k-1}(x_{k-1}, x_k, mu_{k-1}).

This `p_k = (pq_k, py_k)` is the costate at node k. Written out, with
`f = rho(q) y`, `py_k = dL/dydot - (h/2) dL/dy + (h/2) rho^T mu_k` and
`pq_k = mu_k - (h/2) dL/dq + (h/2) (df/dq)^T mu_k`: to O(h), `pq = mu` (the
multiplier of `qdot - rho y` in the paper's extended Lagrangian, eqELmulti, which
section 4.4 identifies with `pq`) and `py = dL/dydot` (the Legendre transform of
section 4.3), the costates of `tdstar.solve`'s Hamiltonian `H = py ydot + pq rho y -
L`. At the ends the same formulas hold with the one-sided transform (`p_0 = -D_1 l_0`,
`p_N = D_2 l_{N-1}`); there the stationarity in a free component says that its
costate is zero (the transversality condition of `tdstar.Fixed`), and a fixed
component's costate is the multiplier of its boundary condition. The map
`(x_k, p_k) -> (x_{k+1}, p_{k+1})` is the discrete Hamiltonian map of `L_d` with the
constraint. The transcription is the implicit midpoint rule on the control system
`(q, y)' = (rho(q) y, v)` with `v = ydot` constant per interval and midpoint
quadrature of the cost; the midpoint rule being a symplectic Runge-Kutta method
(Hager 2000; Sanz-Serna 2016), these optimality conditions are the implicit midpoint
rule (`tdstar.GaussLegendre(1)`) on Hamilton's equations: direct and midpoint shooting
on the same grid give the same extremal (tests/test_direct.py, to 1e-10).

Higher order (beyond the paper): s-stage Gauss collocation on D (`integrator=
tdstar.GaussLegendre(s)`). Each interval has its own unknowns `z_k = (K, W)`, the stage
slopes of q and of y (`W_i` the stage control), with stage values `Q_i = q_k + h
sum_j a_ij K_j`, `Y_i = y_k + h sum_j a_ij W_j`; its constraints are the collocation
conditions `h (K_i - rho(Q_i) Y_i)` and the continuity `x_{k+1} - x_k - h sum_i b_i
(K_i, W_i)`, and `L_d = h sum_i b_i L(Q_i, Y_i, W_i)`. The interval block of the
unknowns is `(z_k, mu_k)` (for the midpoint rule `z_k` is empty), and everything
below runs on it unchanged. Gauss being symplectic, Hager's adjoint scheme is Gauss
again: the KKT conditions are `tdstar.GaussLegendre(s)` on Hamilton's equations,
with the same costates `p_k = -D_1 l_k` (here the continuity multipliers), so
that direct and GaussLegendre(s) shooting on the same grid agree (tests/
test_direct.py, to 1e-10) and the cost converges at order 2s (docs/direct.md).

The solver (one documented solver, written here because no optimistix solver handles
equality constraints): Newton's method on the KKT system (exact Hessian of the
Lagrangian by autodiff), the Hessian's inertia corrected as in IPOPT (Wachter and
Biegler 2006, section 3.1: add `delta I` to the primal block until the KKT matrix has
exactly as many negative eigenvalues as constraints, so that the step is a descent
direction on the tangent space of the constraints), globalised by backtracking on the
augmented Lagrangian merit function `f + mu.c + (r/2) |c|^2` in the primal and dual
variables together (smooth, so no Maratos effect; its penalty `r` is raised to make
every step a descent direction), with a step limit that grows (the first trial step
of iteration k moves no component by more than `0.1 2^k (1 + |X|)`, SNOPT's "major
step limit" made to expire), so that the first wild Newton steps from a crude guess
cannot jump across a barrier of the cost to another optimum. The KKT matrix is block
tridiagonal in the node ordering `w_k = (mu_{k-1}, x_k)`: a block LDL^T elimination
(in chunks, `_factor`) solves it in `O(N m^3)` (`m = 2 nq + ny`) and gives the inertia
for free (Sylvester's law on the block pivots). (For Gauss collocation each interval's
stage unknowns are eliminated first, all intervals at once: `_condense`.) A free
final time borders the matrix by the horizon's row and column (one scalar Schur
complement).
"""

import functools as ft
import weakref
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._bvp.bvp import BVP
from .._bvp.guess import guess_horizon
from .._bvp.solution import Solution
from .._core.misc import (
    check_instance,
    check_int,
    check_x64,
    is_traced,
    linear_path,
    scheduled_jit,
    top_level,
    traced_args,
    uniform_grid,
)
from .._core.results import RESULTS, ShootingError
from .._integrators.gauss_legendre import tableau
from .._integrators.integrate import GaussLegendre
from .._model.problem import built_lagrangian, OptimalControlProblem


# ---------------------------------------------------------------------------------
# The discrete problem.
# ---------------------------------------------------------------------------------


@eqx.filter_jit
def _traced_once(f, *inputs):
    """`f(*inputs)`, traced once per program and shape: the direct program calls the
    problem's Lagrangian and frame in a dozen places (the merit function, the
    gradients, the Hessian, the projection), each of which would otherwise run the
    Python of the entry-wise construction again (`tdstar._nonholonomic`); as a
    nested `jit` each later call reuses the first trace (XLA inlines it). Measured,
    the midpoint program on the obstacle (N = 62, two runs each): tracing and
    lowering 2.4-2.5 s -> 1.9-2.0 s; XLA's compile (~4 s) unchanged."""
    return f(*inputs)


class _Discrete(eqx.Module):
    """The transcription of one BVP on N intervals (fixed during a solve): the
    paper's midpoint rule (`stages=1`) or s-stage Gauss collocation (module
    docstring, "Higher order")."""

    problem: OptimalControlProblem
    # The problem's Lagrangian over the entries of its construction that are not zero
    # (`tdstar._nonholonomic._lagrangian_on_entries`): its Hessian, taken in every
    # interval at every iteration, then costs about a hand-written one's.
    lagrangian: Callable
    t0: Float[Array, ""]
    t1: Float[Array, ""]
    values0: Float[Array, " n"]
    values1: Float[Array, " n"]
    fixed0: tuple[bool, ...] = eqx.field(static=True)
    fixed1: tuple[bool, ...] = eqx.field(static=True)
    N: int = eqx.field(static=True)
    # A free final time: the horizon `T = t1 - t0` is an unknown too (`t1` holds the
    # current one), with the stationarity of the sum of `l_k` in `T` as its equation.
    free_time: bool = eqx.field(static=True, default=False)
    stages: int = eqx.field(static=True, default=1)

    @property
    def nq(self):
        return self.problem.nq

    @property
    def ny(self):
        return self.problem.ny

    @property
    def nz(self):
        """The interval's own primal unknowns `z_k`: none for the midpoint rule; the
        stage slopes `K_i` (of q) and `W_i` (of y, the stage controls) for Gauss."""
        return 0 if self.stages == 1 else self.stages * (self.nq + self.ny)

    @property
    def nc(self):
        """The interval's constraints (and multipliers): `nq` for the midpoint rule;
        `s nq` collocation conditions and `nq + ny` continuity conditions for Gauss."""
        n = self.nq + self.ny
        return self.nq if self.stages == 1 else self.stages * self.nq + n

    @property
    def ni(self):
        """The interval block `(z_k, mu_k)` of the unknowns `M`."""
        return self.nz + self.nc

    @property
    def h(self):
        return (self.t1 - self.t0) / self.N

    def times(self):
        t0, t1 = self.t0, self.t1
        if not is_traced((t0, t1)):
            t0, t1 = np.asarray(t0), np.asarray(t1)
        return uniform_grid(t0, t1 - t0, self.N)

    def _gauss_stages(self, xa, z):
        """Gauss collocation's stage values `Q_i = q_k + h sum_j a_ij K_j`,
        `Y_i = y_k + h sum_j a_ij W_j` from the slopes in `z = (K, W)`."""
        s, nq, ny, h = self.stages, self.nq, self.ny, self.h
        A, _, _ = tableau(s)
        K, W = z[: s * nq].reshape(s, nq), z[s * nq :].reshape(s, ny)
        return K, W, xa[None, :nq] + h * (A @ K), xa[None, nq:] + h * (A @ W)

    def lagrangian_d(self, xa, z, xb, args):
        """`L_d(x_k, x_{k+1}) = h L(qbar, ybar, (y_{k+1} - y_k) / h)` (midpoint), or
        the Gauss quadrature `h sum_i b_i L(Q_i, Y_i, W_i)` at the stages."""
        nq, h = self.nq, self.h
        if self.stages == 1:
            qbar, ybar = (xa[:nq] + xb[:nq]) / 2, (xa[nq:] + xb[nq:]) / 2
            ydot = (xb[nq:] - xa[nq:]) / h
            return h * _traced_once(self.lagrangian, qbar, ybar, ydot, args)
        _, b, _ = tableau(self.stages)
        _, W, Q, Y = self._gauss_stages(xa, z)
        L = jax.vmap(lambda *a: _traced_once(self.lagrangian, *a), (0, 0, 0, None))(
            Q, Y, W, args)
        return h * (b @ L)

    def constraint(self, xa, z, xb, args):
        """`c_k = q_{k+1} - q_k - h rho(qbar) ybar` (the paper's D_d^(2), midpoint);
        for Gauss, the collocation conditions `h (K_i - rho(Q_i) Y_i)` and the
        continuity `x_{k+1} - x_k - h sum_i b_i (K_i, W_i)`."""
        nq, h = self.nq, self.h
        system = self.problem.system

        def rho(q, args):
            return _traced_once(system.rho, q, args)

        if self.stages == 1:
            qbar, ybar = (xa[:nq] + xb[:nq]) / 2, (xa[nq:] + xb[nq:]) / 2
            return xb[:nq] - xa[:nq] - h * rho(qbar, args) @ ybar
        _, b, _ = tableau(self.stages)
        K, W, Q, Y = self._gauss_stages(xa, z)
        R = jax.vmap(lambda q: rho(q, args))(Q)
        collocation = h * (K - jnp.einsum("sia,sa->si", R, Y))
        continuity = xb - xa - h * jnp.concatenate([b @ K, b @ W])
        return jnp.concatenate([collocation.reshape(-1), continuity])

    def augmented(self, v, args):
        """`l_k = L_d + mu_k . c_k` of `v = (x_k, z_k, mu_k, x_{k+1})`."""
        n, nz, ni = self.nq + self.ny, self.nz, self.ni
        xa, z, mu, xb = v[:n], v[n : n + nz], v[n + nz : n + ni], v[n + ni :]
        return self.lagrangian_d(xa, z, xb, args) + mu @ self.constraint(
            xa, z, xb, args)

    def free(self):
        """1.0 on the free components of each node's `x`, 0.0 on the fixed ends."""
        n = self.nq + self.ny
        mask = np.ones((self.N + 1, n))
        mask[0] = ~np.asarray(self.fixed0)
        mask[-1] = ~np.asarray(self.fixed1)
        return jnp.asarray(mask)

    def condensed_plans(self):
        """Gauss's node blocks for `_condense`: the size `nl` of the local part
        `(K, W, muR)` and the static pivots (`_pivot_plan`'s reasoning) of a local
        block, each stage control `W_i` alone (its diagonal `h b_i d^2L/dydot^2`:
        positive) and each collocation multiplier with its slope (`h (K_i -
        rho(Q_i) Y_i)` couples them by about `h`) as a 2 x 2 pivot, and of a reduced
        block `(muE, x)`, each continuity multiplier with its node component
        (coupled by 1)."""
        s, nq, ny = self.stages, self.nq, self.ny
        n, nz = nq + ny, self.nz
        local = (tuple((s * nq + j,) for j in range(s * ny))
                 + tuple((nz + t, t) for t in range(s * nq)))
        reduced = tuple((j, n + j) for j in range(n))
        return nz + s * nq, local, reduced


def _stack(X, M):
    """The interval variables `v_k = (x_k, z_k, mu_k, x_{k+1})`, shape
    `(N, 2 n + ni)` (`M` holds `(z_k, mu_k)`)."""
    return jnp.concatenate([X[:-1], M, X[1:]], axis=1)


def _objective_and_constraints(disc: _Discrete, X, M, args):
    Z = M[:, : disc.nz]
    f = jnp.sum(jax.vmap(lambda a, z, b: disc.lagrangian_d(a, z, b, args))(
        X[:-1], Z, X[1:]))
    c = jax.vmap(lambda a, z, b: disc.constraint(a, z, b, args))(X[:-1], Z, X[1:])
    return f, c


def _kkt_gradient(disc: _Discrete, X, M, args):
    """The gradient of the Lagrangian in `(X, M)`, in node blocks `(N + 1, m)`.

    Node block `k` is `w_k = (z_{k-1}, mu_{k-1}, x_k)` (`m = ni + n`; `z_{-1}` and
    `mu_{-1}` dummies), so that its `mu` entries are the constraint `c_{k-1}` and
    the rest the gradient in `z_{k-1}` and `x_k`. Also returns the per-interval
    gradients `g_k = dl_k / dv_k`, from which the costates are read (module
    docstring).
    """
    g = jax.vmap(jax.grad(lambda v: disc.augmented(v, args)))(_stack(X, M))
    return _to_nodes(disc, g), g


def _to_nodes(disc: _Discrete, g):
    """Per-interval vectors over `v_k = (x_k, z_k, mu_k, x_{k+1})`, shape
    `(N, 2 n + ni)`, gathered into the node blocks `w_k = (z_{k-1}, mu_{k-1}, x_k)`,
    shape `(N + 1, m)`, the fixed components zeroed (they are not unknowns) and the
    dummies zero."""
    n, ni = disc.nq + disc.ny, disc.ni
    gx = jnp.zeros((disc.N + 1, n)).at[:-1].add(g[:, :n]).at[1:].add(g[:, n + ni :])
    gx = gx * disc.free()
    gm = jnp.concatenate([jnp.zeros((1, ni)), g[:, n : n + ni]])
    return jnp.concatenate([gm, gx], axis=1)


def _with_horizon(disc: _Discrete, T) -> _Discrete:
    return eqx.tree_at(lambda d: d.t1, disc, disc.t0 + T)


def _horizon_terms(disc: _Discrete, X, M, args):
    """For a free final time: the Lagrangian's derivative in `T` (a scalar), its
    mixed derivatives in `T` and the node unknowns (the KKT matrix's border, in node
    blocks), and its second derivative in `T`."""
    T = disc.t1 - disc.t0

    def l_T(v, T):
        return jax.grad(lambda T: _with_horizon(disc, T).augmented(v, args))(T)

    V = _stack(X, M)
    gT = jax.vmap(l_T, (0, None))(V, T)
    border = jax.vmap(jax.grad(l_T, 0), (0, None))(V, T)
    dTT = jax.vmap(jax.grad(l_T, 1), (0, None))(V, T)
    return jnp.sum(gT), _to_nodes(disc, border), jnp.sum(dTT)


def _kkt_blocks(disc: _Discrete, X, M, args):
    """The KKT matrix (the Hessian of the Lagrangian in `(X, M)`) as block tridiagonal.

    Ordering `w_k = (z_{k-1}, mu_{k-1}, x_k)`: interval k's
    `l_k(x_k, z_k, mu_k, x_{k+1})` then couples the `x` part of block k with all of
    block k+1. (The other order, `(x_k, mu_k)`, has a singular first pivot when
    `x_0` is fixed: `mu_0` would meet only zeros.) The dummies `z_{-1}` and `mu_{-1}`
    have diagonal `+1` and `-1`, so that the block sizes agree and the inertia count
    stays simple. Returns the diagonal blocks `D`, shape `(N + 1, m, m)`, and the
    couplings `B`, `B[k]` the block of rows `w_{k-1}`, columns `w_k` (`B[0] = 0`).
    The rows and columns of the fixed end components are replaced by the identity
    (their step is zero).
    """
    n, ni, N = disc.nq + disc.ny, disc.ni, disc.N
    m = n + ni
    Hk = jax.vmap(lambda v: _interval_hessian(disc, v, args))(_stack(X, M))
    D = jnp.zeros((N + 1, m, m))
    D = D.at[:-1, ni:, ni:].add(Hk[:, :n, :n])
    D = D.at[1:].add(Hk[:, n:, n:])
    dummy = np.concatenate([np.ones(disc.nz), -np.ones(disc.nc)])
    D = D.at[0, :ni, :ni].set(jnp.diag(dummy))
    B = jnp.zeros((N + 1, m, m)).at[1:, ni:, :].set(Hk[:, :n, n:])
    free = jnp.concatenate([jnp.ones((N + 1, ni)), disc.free()], axis=1)  # (N+1, m)
    # Fixed components: zero row and column, one on the diagonal.
    D = D * free[:, :, None] * free[:, None, :]
    D = D + jax.vmap(jnp.diag)(1.0 - free)
    B = B * jnp.concatenate([jnp.ones((1, m)), free[:-1]])[:, :, None]
    B = B * free[:, None, :]
    return D, B


def _interval_hessian(disc: _Discrete, v, args):
    """The Hessian of `l_k` in `v = (x_k, z_k, mu_k, x_{k+1})`, from its parts: `l_k`
    is linear in `mu_k`, so the Hessian is the primal one (in `(x_k, z_k,
    x_{k+1})`), bordered by the constraint Jacobian, with a zero `mu` block. Measured
    (obstacle, N = 64, vmapped, one run): 0.22 -> 0.16 ms for the midpoint rule,
    1.22 -> 0.61 ms for Gauss with s = 2, against `jax.hessian` in all of `v`, whose
    forward sweeps over the multipliers only rebuild the Jacobian."""
    n, nz, nc = disc.nq + disc.ny, disc.nz, disc.nc
    ni = nz + nc
    primal = np.concatenate([np.arange(n + nz), np.arange(n + ni, 2 * n + ni)])
    duals = np.arange(n + nz, n + ni)

    def parts(p):
        return p[:n], p[n : n + nz], p[n + nz :]

    def lagrangian(p, mu):
        xa, z, xb = parts(p)
        return disc.lagrangian_d(xa, z, xb, args) + mu @ disc.constraint(xa, z, xb,
                                                                         args)

    p, mu = v[primal], v[duals]
    Hp = jax.hessian(lagrangian)(p, mu)
    Jc = jax.jacfwd(lambda p: disc.constraint(*parts(p), args))(p)
    H = jnp.zeros((v.shape[0], v.shape[0]), v.dtype)
    H = H.at[primal[:, None], primal[None, :]].set(Hp)
    H = H.at[duals[:, None], primal[None, :]].set(Jc)
    return H.at[primal[:, None], duals[None, :]].set(Jc.T)


def _pivot_plan(nq: int, m: int) -> tuple[tuple[int, ...], ...]:
    """The static pivots of a node block `w_k = (mu_{k-1}, q_k, y_k)`: each velocity
    alone, then each multiplier with its configuration component as a 2 x 2 pivot.

    The pairs are what makes one fixed plan work for every block. A multiplier's
    diagonal is zero in `S_1` (with `x_0` fixed nothing reaches it), and a
    configuration's diagonal is zero wherever the cost does not depend on `q` (the
    sleigh: no potential, and the multipliers start small), so neither can be a pivot
    alone; but `c_{k-1} = q_k - q_{k-1} - h rho ybar` couples `mu_{k-1,i}` and
    `q_{k,i}` by about 1, and the pair `[[z, 1], [1, g]]` is far from singular. The
    velocities' diagonal holds `(y_{k+1} - y_k)^2 / h` of the cost: positive and
    large.
    """
    ys = tuple((2 * nq + j,) for j in range(m - 2 * nq))
    return ys + tuple((i, nq + i) for i in range(nq))


def _gauss_jordan(S, plan):
    """`S^{-1}` by Gauss-Jordan elimination on `[S | I]` with the diagonal 1 x 1 and
    2 x 2 pivots of the static `plan`; the number of negative eigenvalues; whether
    a pivot was weak (`_WEAK_PIVOT`).

    Eliminating a diagonal pivot block is a congruence, so by Sylvester's law `S`
    has as many negative eigenvalues as its pivot blocks together (a 2 x 2 pivot: one
    if its determinant is negative, else two or none by its trace). Written out for
    a static plan, the steps of an 8 x 8 block are elementwise operations that XLA
    fuses: measured in the block scan of `_factor_in_order`, about a fifth of LAPACK's
    eigendecomposition of the same blocks (syevd: ~8-15 us per 8 x 8 block on this
    CPU) and well under its LU inverse.
    """
    m = S.shape[0]
    W = jnp.concatenate([S, jnp.eye(m, dtype=S.dtype)], axis=1)
    threshold = _WEAK_PIVOT * jnp.max(jnp.abs(S))
    neg, weak = jnp.zeros((), int), jnp.zeros((), bool)
    for pivot in plan:
        if len(pivot) == 1:
            (p,) = pivot
            d = W[p, p]
            row = W[p] / d
            W = (W - jnp.outer(W[:, p], row)).at[p].set(row)
            neg = neg + (d < 0)
            # (Written so that a NaN pivot is weak too.)
            weak = weak | ~(jnp.abs(d) > threshold)
            continue
        a, b = pivot
        p00, p01, p10, p11 = W[a, a], W[a, b], W[b, a], W[b, b]
        det = p00 * p11 - p01 * p10
        ra = (p11 * W[a] - p01 * W[b]) / det
        rb = (p00 * W[b] - p10 * W[a]) / det
        W = W - jnp.outer(W[:, a], ra) - jnp.outer(W[:, b], rb)
        W = W.at[a].set(ra).at[b].set(rb)
        neg = neg + jnp.where(det < 0, 1, jnp.where(p00 + p11 < 0, 2, 0))
        weak = weak | ~(jnp.abs(det) > threshold**2)
    return W[:, m:], neg, weak


# A pivot below this fraction of its block's largest entry (a 2 x 2 pivot's
# determinant below its square): the elimination in the static plan may have lost
# accuracy (growth up to its inverse), so the block scan is redone with a pivoting
# factorisation. Not a test of singularity (which pivots need not show): that is the
# eigendecomposition's, in the redone scan.
_WEAK_PIVOT = 1e-8


def _factor_in_order(D, B, shift, r, inertia=True, plan=None, mode="both"):
    """Block LDL^T of the block-tridiagonal matrix `D + shift, B`, the blocks
    eliminated in order (a `lax.scan`), and the forward solve of `r`: for the normal
    equations of the start (`_normal_equations`) and the separators of `_factor`.

    `S_k = D_k + shift_k - B_k^T S_{k-1}^{-1} B_k` are the block pivots; by Sylvester's
    law of inertia the matrix has as many negative eigenvalues as the `S_k` together.
    Each `S_k` is symmetric and small: inverted by Gauss-Jordan with the diagonal
    pivots of `plan` (`_gauss_jordan`; by default 1 x 1 pivots in order), which also
    counts its negative eigenvalues. Where a pivot is
    weak (`_WEAK_PIVOT`), the whole scan is redone with each `S_k` inverted through
    its eigendecomposition (`inertia`: it also counts negative and near-zero
    eigenvalues) or by LU.

    Returns the pivot inverses, the forward-eliminated right-hand side, the number of
    negative eigenvalues (zero when `inertia=False`), and whether any pivot is
    numerically singular. `mode="fast"` runs the Gauss-Jordan scan alone (its last
    output then says whether a pivot was weak), `"robust"` the fallback alone.
    """
    m = D.shape[-1]
    if plan is None and mode != "robust":
        plan = tuple((i,) for i in range(m))
    scale = jnp.max(jnp.abs(D)) + jnp.max(jnp.abs(B))

    def schur(carry, inp):
        Sinv_prev, rt_prev = carry
        Dk, Bk, sk, rk = inp
        S = Dk + jnp.diag(sk) - Bk.T @ Sinv_prev @ Bk
        return (S + S.T) / 2, rk - Bk.T @ (Sinv_prev @ rt_prev)

    def fast(carry, inp):
        S, rt = schur(carry, inp)
        Sinv, neg, weak = _gauss_jordan(S, plan)
        return (Sinv, rt), (Sinv, rt, neg, weak)

    def robust(carry, inp):
        S, rt = schur(carry, inp)
        if not inertia:
            Sinv = jnp.linalg.inv(S)
            bad = ~jnp.all(jnp.isfinite(Sinv))
            return (Sinv, rt), (Sinv, rt, jnp.zeros((), int), bad)
        lam, V = jnp.linalg.eigh(S)
        small = jnp.abs(lam) <= 1e-13 * scale
        Sinv = (V / jnp.where(small, 1.0, lam)[None, :]) @ V.T
        return (Sinv, rt), (Sinv, rt, jnp.sum(lam < 0), jnp.any(small))

    init = (jnp.zeros((m, m)), jnp.zeros(m))
    xs = (D, B, shift, r)

    def redo(_):
        _, (Sinv, rt, neg, small) = jax.lax.scan(robust, init, xs)
        return Sinv, rt, jnp.sum(neg), jnp.any(small)

    if mode == "robust":
        return redo(None)
    _, (Sinv, rt, neg, weak) = jax.lax.scan(fast, init, xs)
    neg = jnp.sum(neg) if inertia else jnp.zeros((), int)
    if mode == "fast":
        return Sinv, rt, neg, jnp.any(weak)
    fast_out = (Sinv, rt, neg, jnp.zeros((), bool))
    return jax.lax.cond(jnp.any(weak), redo, lambda _: fast_out, None)


def _back_substitute(Sinv, rt, B):
    """`w_N = S_N^{-1} rt_N`, `w_k = S_k^{-1} (rt_k - B_{k+1} w_{k+1})`."""
    Bnext = jnp.concatenate([B[1:], jnp.zeros_like(B[:1])])

    def step(w_next, inp):
        Sinv_k, rt_k, B_k = inp
        w = Sinv_k @ (rt_k - B_k @ w_next)
        return w, w

    _, w = jax.lax.scan(step, jnp.zeros(rt.shape[1]), (Sinv, rt, Bnext), reverse=True)
    return w


def _forward(Sinv, B, r):
    """The forward elimination of `_factor_in_order` for another right-hand side `r`,
    with its pivot inverses: `rt_k = r_k - B_k^T S_{k-1}^{-1} rt_{k-1}`."""

    def step(carry, inp):
        Sinv_prev, rt_prev = carry
        Sinv_k, Bk, rk = inp
        rt = rk - Bk.T @ (Sinv_prev @ rt_prev)
        return (Sinv_k, rt), rt

    init = (jnp.zeros_like(Sinv[0]), jnp.zeros_like(r[0]))
    _, rt = jax.lax.scan(step, init, (Sinv, B, r))
    return rt


class _Factors(eqx.Module):
    """A symmetric block-tridiagonal matrix factorised in chunks (`_factor`).

    The blocks (after `pad` identity blocks in front) are split into `P` chunks of
    `c`; the last block of each chunk is a separator. Per chunk, its interior blocks
    `j = 0..c-2` are eliminated in order (all chunks at once): `inverses[:, j]` the
    inverse of the pivot `S_j`, `fills[:, j]` the coupling `F_j` of block `j` to the
    previous chunk's separator. The separators then form a block-tridiagonal system
    of `P` blocks, eliminated in order: `separators` its pivots' inverses, `links`
    its couplings. `couplings` are the matrix's own, in chunks.
    """

    inverses: Array  # (P, c - 1, m, m)
    fills: Array  # (P, c - 1, m, m)
    couplings: Array  # (P, c, m, m): B, `B[p, j]` from block j - 1 (or the
    #   previous separator) to block j
    separators: Array  # (P, m, m)
    links: Array  # (P, m, m): from separator p - 1 to p
    pad: int = eqx.field(static=True)

    def solve(self, r):
        """The matrix's inverse applied to `r`, shape `(blocks, m)`."""
        P, c, m = self.couplings.shape[:3]
        r = jnp.concatenate([jnp.zeros((self.pad, m), r.dtype), r]).reshape(P, c, m)
        B = jnp.swapaxes(self.couplings, 0, 1)  # (c, P, m, m): scanned over j
        Sinv, F = jnp.swapaxes(self.inverses, 0, 1), jnp.swapaxes(self.fills, 0, 1)

        def forward(carry, inp):
            # rt_j = r_j - B_j^T S_{j-1}^{-1} rt_{j-1}; the previous separator's
            # right-hand side loses F_j S_j^{-1} rt_j.
            u_prev, acc = carry  # u = S^{-1} rt of the previous block
            Sinv_j, B_j, F_j, r_j = inp
            rt = r_j - _bmv(_bT(B_j), u_prev)
            u = _bmv(Sinv_j, rt)
            return (u, acc - _bmv(F_j, u)), rt

        zeros = jnp.zeros((P, m), r.dtype)
        (u, acc), rt = jax.lax.scan(forward, (zeros, zeros),
                                    (Sinv, B[:-1], F, jnp.swapaxes(r[:, :-1], 0, 1)))
        rs = r[:, -1] - _bmv(_bT(B[-1]), u)
        rs = rs.at[:-1].add(acc[1:])
        ws = _back_substitute(self.separators,
                              _forward(self.separators, self.links, rs), self.links)
        left = jnp.concatenate([jnp.zeros_like(ws[:1]), ws[:-1]])

        def back(w_next, inp):
            # w_j = S_j^{-1} (rt_j - B_{j+1} w_{j+1} - F_j^T w_{s_{p-1}}).
            Sinv_j, B_next, F_j, rt_j = inp
            w = _bmv(Sinv_j, rt_j - _bmv(B_next, w_next) - _bmv(_bT(F_j), left))
            return w, w

        _, w = jax.lax.scan(back, ws, (Sinv, B[1:], F, rt), reverse=True)
        w = jnp.concatenate([jnp.swapaxes(w, 0, 1), ws[:, None]], axis=1)
        return w.reshape(P * c, m)[self.pad :]


def _bT(A):
    return jnp.swapaxes(A, -1, -2)


def _bmv(A, x):
    return jnp.einsum("...ij,...j->...i", A, x)


def _factor(D, B, plan=None, robust=False, inertia=True):
    """Factorise the symmetric block-tridiagonal matrix with diagonal blocks `D`
    (`(blocks, m, m)`) and couplings `B` (`B[k]` the block of rows `k - 1`, columns
    `k`; `B[0] = 0`): a block LDL^T in chunks.

    Eliminating the blocks one after the other (a `lax.scan` over all of them) costs
    `blocks` dependent steps of a few small operations, and on XLA:CPU each step's
    overhead, not its arithmetic, was the time. Here the blocks are split into about
    `sqrt(blocks)` chunks of about `sqrt(blocks)` (identity blocks in front to fill
    them); the interior blocks of every chunk are eliminated in order, all chunks at
    once (one scan, its steps batched over the chunks), and the chunks' last blocks,
    the separators, then form a block-tridiagonal system of their own, eliminated in
    order: about `2 sqrt(blocks)` dependent steps instead of `blocks`. Eliminating
    block `j` of a chunk couples the previous separator to block `j + 1` (the fill
    `F_{j+1} = -F_j S_j^{-1} B_{j+1}`, `F_0` the chunk's first coupling) and changes
    that separator's block by `-F_j S_j^{-1} F_j^T`. (Odd-even reduction, with its
    `log2(blocks)` levels, took as little time to run but, unrolled level by level,
    several times as long to compile.) The last block is a separator, eliminated
    last: in `direct`'s KKT matrix it is the end node's `(mu_{N-1}, x_N)`, whose
    multiplier meets nothing else in its block when `x_N` is fixed (singular alone),
    while the others are invertible on their own (`_pivot_plan`). The elimination
    is a block LDL^T in a permuted order, so by Sylvester's law the matrix has as
    many negative eigenvalues as all the pivots together.

    Each pivot is inverted by Gauss-Jordan with the static pivots of `plan`
    (`_gauss_jordan`, which also counts its negative eigenvalues and tells a weak
    pivot; by default 1 x 1 pivots in order); with `robust=True`, through its
    eigendecomposition (`inertia`: near-zero eigenvalues are then reported, and left
    out of the inverse) or by LU (`inertia=False`).

    Returns the `_Factors`, the number of negative eigenvalues (zero with
    `inertia=False`), and whether a pivot was weak (or, with `robust=True`, a block
    numerically singular).
    """
    n, m = D.shape[0], D.shape[-1]
    if plan is None and not robust:
        plan = tuple((i,) for i in range(m))
    scale = jnp.max(jnp.abs(D)) + jnp.max(jnp.abs(B))

    def invert(S):
        S = (S + S.T) / 2
        if not robust:
            return _gauss_jordan(S, plan)
        if not inertia:
            Sinv = jnp.linalg.inv(S)
            return Sinv, jnp.zeros((), int), ~jnp.all(jnp.isfinite(Sinv))
        lam, V = jnp.linalg.eigh(S)
        small = jnp.abs(lam) <= 1e-13 * scale
        Sinv = (V / jnp.where(small, 1.0, lam)[None, :]) @ V.T
        return Sinv, jnp.sum(lam < 0), jnp.any(small)

    c = max(2, int(round(np.sqrt(n))))
    P = -(-n // c)
    pad = P * c - n
    D = jnp.concatenate([jnp.broadcast_to(jnp.eye(m, dtype=D.dtype), (pad, m, m)), D])
    B = jnp.concatenate([jnp.zeros((pad, m, m), B.dtype), B])
    D, B = D.reshape(P, c, m, m), B.reshape(P, c, m, m)

    def interior(carry, inp):
        # G = F_{j-1} S_{j-1}^{-1}, so that F_j = -G B_j (G = -I before the first).
        Sinv_prev, G, acc, neg, weak = carry
        D_j, B_j = inp
        S = D_j - _bT(B_j) @ Sinv_prev @ B_j
        F = -(G @ B_j)
        Sinv, neg_j, weak_j = jax.vmap(invert)(S)
        G = F @ Sinv
        return (Sinv, G, acc - G @ _bT(F), neg + neg_j, weak | weak_j), (Sinv, F)

    eye = jnp.broadcast_to(jnp.eye(m, dtype=D.dtype), (P, m, m))
    init = (jnp.zeros_like(eye), -eye, jnp.zeros_like(eye), jnp.zeros(P, int),
            jnp.zeros(P, bool))
    (Sinv, G, acc, neg, weak), (inverses, fills) = jax.lax.scan(
        interior, init, (jnp.swapaxes(D[:, :-1], 0, 1), jnp.swapaxes(B[:, :-1], 0, 1)))
    B_last = B[:, -1]
    separator = D[:, -1] - _bT(B_last) @ Sinv @ B_last
    separator = separator.at[:-1].add(acc[1:])
    links = -(G @ B_last)

    zeros = jnp.zeros(separator.shape[:2], separator.dtype)
    separators, _, neg_s, weak_s = _factor_in_order(
        separator, links, zeros, zeros, inertia, plan, "robust" if robust else "fast")
    factors = _Factors(inverses=jnp.swapaxes(inverses, 0, 1),
                       fills=jnp.swapaxes(fills, 0, 1), couplings=B,
                       separators=separators, links=links, pad=pad)
    neg = jnp.sum(neg) + neg_s if inertia else jnp.zeros((), int)
    return factors, neg, jnp.any(weak) | weak_s


class _Condensed(eqx.Module):
    """The block-tridiagonal KKT matrix of Gauss collocation with each interval's
    local unknowns `l_k = (K, W, muR)` of interval `k - 1` (the first `nl` entries of
    node block k) eliminated first, all intervals at once, and the reduced matrix
    on `r_k = (muE_{k-1}, x_k)` factorised in order (`_condense`)."""

    Linv: Array  # (N + 1, nl, nl): the local blocks' inverses
    LE: Array  # L_k^{-1} E_k, E_k = D_k[l, r]
    LG: Array  # L_k^{-1} G_k^T, G_k = B_k[r_{k-1}, l_k]
    E: Array
    G: Array
    Sinv: Array  # the reduced matrix's pivot inverses
    Br: Array  # the reduced couplings
    nl: int = eqx.field(static=True)

    def reduce(self, f):
        """The reduced right-hand side of `f` (node blocks) and `L^{-1} f_l`."""
        nl = self.nl
        Lf = jnp.einsum("kij,kj->ki", self.Linv, f[:, :nl])
        fr = f[:, nl:] - jnp.einsum("kij,ki->kj", self.E, Lf)
        fr = fr.at[:-1].add(-jnp.einsum("kij,kj->ki", self.G[1:], Lf[1:]))
        return fr, Lf

    def solve(self, f):
        """`K^{-1} f` in node blocks."""
        fr, Lf = self.reduce(f)
        wr = _back_substitute(self.Sinv, _forward(self.Sinv, self.Br, fr), self.Br)
        wl = Lf - jnp.einsum("kij,kj->ki", self.LE, wr)
        prev = jnp.concatenate([jnp.zeros_like(wr[:1]), wr[:-1]])
        wl = wl - jnp.einsum("kij,kj->ki", self.LG, prev)
        return jnp.concatenate([wl, wr], axis=1)


def _condense(D, B, shift, nl, local_plan, reduced_plan):
    """Eliminate the local unknowns `l_k` of every node block first, then factorise.

    `l_k` (the stage slopes and collocation multipliers of interval k - 1) meets
    only its own block and the `x_{k-1}` rows of the coupling `B_k`: its diagonal
    blocks `L_k` are independent of one another, so they are inverted together
    (Gauss-Jordan with `local_plan`, vmapped), and the in-order scan
    (`_factor_in_order`) then runs on the reduced blocks `r_k = (muE, x_k)`, `2 n`
    wide instead of `s (2 nq + ny) + 2 n` (in chunks, as `_factor`, it ran 1.2x
    longer: the wider blocks' batched steps cost more than the steps saved):

        D'_k = D_k[r, r] - E_k^T L_k^{-1} E_k - G_{k+1} L_{k+1}^{-1} G_{k+1}^T,
        B'_k = B_k[r, r] - G_k L_k^{-1} E_k.

    By Haynsworth's inertia additivity the matrix has the negative eigenvalues of the
    `L_k` and of the reduced matrix together. Returns the factors, that count, and
    whether a pivot was weak (then the caller falls back to the in-order scan's
    eigendecompositions of the whole blocks).
    """
    Ds = D + jax.vmap(jnp.diag)(shift)
    L, E, Dr = Ds[:, :nl, :nl], Ds[:, :nl, nl:], Ds[:, nl:, nl:]
    G, Br = B[:, nl:, :nl], B[:, nl:, nl:]
    Linv, neg_l, weak_l = jax.vmap(lambda S: _gauss_jordan(S, local_plan))(L)
    LE = Linv @ E
    LG = Linv @ jnp.swapaxes(G, 1, 2)
    Dr = Dr - jnp.swapaxes(E, 1, 2) @ LE
    Dr = Dr.at[:-1].add(-(G[1:] @ LG[1:]))
    Br = Br - G @ LE
    zeros = jnp.zeros(Dr.shape[:2])
    Sinv, _, neg_r, weak_r = _factor_in_order(Dr, Br, zeros, zeros, plan=reduced_plan,
                                              mode="fast")
    factors = _Condensed(Linv=Linv, LE=LE, LG=LG, E=E, G=G, Sinv=Sinv, Br=Br, nl=nl)
    return factors, jnp.sum(neg_l) + neg_r, jnp.any(weak_l) | weak_r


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
    # compiled in 10-11 s instead of 8.2 at N = 64, measured in one run).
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
# (quadratically), and the eight last chord steps, to 1e-12, were a third of the
# whole solve at 64 intervals (measured; the iterations and the optimum reached, in
# the branch study of tests/test_direct.py's kappas and N = 32..256, unchanged). At
# 1e-3 one of the sixteen went to the mirror optimum.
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


# ---------------------------------------------------------------------------------
# The guess: configurations at the nodes, velocities by least squares.
# ---------------------------------------------------------------------------------


def _initial_states(disc: _Discrete, q, qdot, y, has_y, args):
    """Node states from a configuration path: `y_k` minimises `|rho(q_k) y - qdot_k|`
    where no `y` is given; the fixed end components are set to their values."""
    rho = jax.vmap(lambda q_: disc.problem.system.rho(q_, args))(q)
    rtr = jnp.einsum("kia,kib->kab", rho, rho)
    y_ls = jnp.linalg.solve(rtr, jnp.einsum("kia,ki->ka", rho, qdot)[..., None])[..., 0]
    X = jnp.concatenate([q, jnp.where(has_y, y, y_ls)], axis=1)
    X = X.at[0].set(jnp.where(np.asarray(disc.fixed0), disc.values0, X[0]))
    X = X.at[-1].set(jnp.where(np.asarray(disc.fixed1), disc.values1, X[-1]))
    return X


def _initial_slopes(disc: _Discrete, X):
    """Gauss collocation's stage slopes to start from: each interval's chord,
    `K_i = (q_{k+1} - q_k) / h`, `W_i = (y_{k+1} - y_k) / h` (the projection then
    puts them on the constraints). Empty for the midpoint rule."""
    if not disc.nz:
        return jnp.zeros((disc.N, 0))
    nq, s = disc.nq, disc.stages
    chord = (X[1:] - X[:-1]) / disc.h
    K = jnp.tile(chord[:, None, :nq], (1, s, 1)).reshape(disc.N, -1)
    W = jnp.tile(chord[:, None, nq:], (1, s, 1)).reshape(disc.N, -1)
    return jnp.concatenate([K, W], axis=1)


# The midpoint rule's program compiled to run on one thread
# (`tdstar._misc._CPU_ONE_THREAD`); Gauss's, with its wider blocks, gained nothing
# from it (0.99-1.1x, measured at s = 2, N = 64) and keeps XLA's defaults.
@scheduled_jit(lambda disc, *_: disc.stages == 1, one_thread=True)
def _compiled_direct(disc: _Discrete, q, qdot, y, has_y, args, max_steps, tol,
                     search_horizon=False):
    """The solve and the arrays of its Solution, in one program (a warm call then
    dispatches nothing else). The Hamiltonian is not an argument: a BVP rebuilt per
    call (as for a free final time's seed) would bring a new one and recompile."""
    X = _initial_states(disc, q, qdot, y, has_y, args)
    nq_, h = disc.nq, disc.h
    legendre = jax.hessian(ft.partial(_traced_once, disc.lagrangian), argnums=2)(
        (X[0, :nq_] + X[1, :nq_]) / 2, (X[0, nq_:] + X[1, nq_:]) / 2,
        (X[1, nq_:] - X[0, nq_:]) / h, args)
    singular_values = jnp.linalg.svd(legendre, compute_uv=False)
    M = jnp.concatenate([_initial_slopes(disc, X), jnp.zeros((disc.N, disc.nc))],
                        axis=1)
    s, result = _iterate(disc, X, M, args, max_steps, tol, search_horizon)
    if disc.free_time:
        disc = _with_horizon(disc, s.T)
    _, g = _kkt_gradient(disc, s.X, s.M, args)
    n = disc.nq + disc.ny
    # The discrete Legendre transforms (module docstring): p_k = -D_1 l_k, and at the
    # last node p_N = D_2 l_{N-1}.
    P = jnp.concatenate([-g[:, :n], g[-1:, n + disc.ni :]])
    f, _ = _objective_and_constraints(disc, s.X, s.M, args)
    fields = dict(
        converged=result == RESULTS.successful,
        result=result,
        iterations=s.step,
        residual=jnp.maximum(jnp.max(jnp.abs(s.F)), jnp.abs(s.F_T)),
        cost=f,
        ts=disc.times(),
        zs=jnp.concatenate([s.X, P], axis=1),
    )
    return fields, singular_values


def _path_arrays(disc: _Discrete, guess, ts, args):
    """`(q, qdot, y, has_y)` at the nodes from `guess` (checked here, before `jit`)."""
    nq, ny = disc.nq, disc.ny
    if guess is None:
        # A component free at one end takes the other end's value (zero if free at
        # both), as shooting's default guess does.
        f0, f1 = np.asarray(disc.fixed0[:nq]), np.asarray(disc.fixed1[:nq])
        v0, v1 = disc.values0, disc.values1
        if not is_traced((v0, v1, ts)):
            v0, v1, ts = np.asarray(v0), np.asarray(v1), np.asarray(ts)
        q, qdot = linear_path(f0, v0[:nq], f1, v1[:nq], ts, ts[0], ts[-1] - ts[0])
        return (jnp.asarray(q), jnp.asarray(qdot),
                jnp.asarray(np.zeros((ts.shape[0], ny))), np.asarray(False))
    if isinstance(guess, Solution):
        z = guess.states(ts)
        return z[:, :nq], jnp.zeros((ts.shape[0], nq)), z[:, nq : nq + ny], np.asarray(
            True
        )
    if not callable(guess):
        raise ValueError(
            "`guess` must be None, a callable `t -> q` or `t -> (q, y)`, or a "
            f"`tdstar.Solution`; got {type(guess).__name__}."
        )
    return _path_from_callable(guess, ts, nq, ny)


def _path_from_callable(guess, ts, nq: int, ny: int):
    """`(q, qdot, y, has_y)` from a callable `t -> q` (the rates `qdot` by
    forward-mode autodiff) or `t -> (q, y)`: compiled once per path function, its
    output checked while tracing (so that a warm call evaluates the path without
    tracing it again). A hashable path (a function, a partial) is a static argument
    of `jax.jit`, whose dispatch costs ~0.15 ms less per call than `eqx.filter_jit`'s,
    which takes the others (a Module path holding arrays)."""
    try:
        hash(guess)
    except TypeError:
        return _path_filtered(guess, ts, nq, ny)
    return _path_static(guess, ts, nq, ny)


def _path_impl(guess, ts, nq: int, ny: int):
    out = jax.eval_shape(guess, ts[0])
    if isinstance(out, tuple) and len(out) == 2:
        for name, part, shape in zip(("q", "y"), out, [(nq,), (ny,)]):
            if part.shape != shape:
                raise ValueError(
                    f"`guess(t)` must return {name} of shape {shape} (nq={nq}, "
                    f"ny={ny}); got shape {part.shape}."
                )
        q, y = jax.vmap(guess)(ts)
        q, y = jnp.asarray(q, float), jnp.asarray(y, float)
        return q, jnp.zeros_like(q), y, jnp.asarray(True)
    if isinstance(out, tuple) or not hasattr(out, "shape") or out.shape != (nq,):
        got = (f"a tuple of length {len(out)}" if isinstance(out, tuple) else
               f"shape {getattr(out, 'shape', type(out).__name__)}")
        raise ValueError(
            f"`guess(t)` must return a configuration q of shape ({nq},), or a pair "
            f"(q, y) with y of shape ({ny},); got {got}."
        )
    q, qdot = jax.vmap(lambda t: jax.jvp(guess, (t,), (jnp.ones_like(t),)))(ts)
    return (jnp.asarray(q, float), jnp.asarray(qdot, float),
            jnp.zeros((ts.shape[0], ny)), jnp.asarray(False))


_path_static = jax.jit(_path_impl, static_argnums=(0, 2, 3))
_path_filtered = eqx.filter_jit(_path_impl)


def _check_regular(singular_values):
    """The paper's regularity condition (section 4.3) at the guess's first midpoint:
    the Hessian of L in ydot must be non-singular, else the Legendre map cannot be
    inverted and no costate `py` gives a Hamiltonian (nor does the discrete problem
    have an isolated solution). Checked on the singular values computed in the
    compiled solve (one dispatch less than a separate check)."""
    sv = np.asarray(singular_values)
    if not (np.all(np.isfinite(sv)) and sv[-1] > 1e3 * len(sv) * 2.2e-16 * sv[0]):
        raise ValueError(
            "The problem is not regular: the Hessian d^2L/dydot^2 of its Lagrangian is "
            f"singular (singular values {np.array2string(sv, precision=3)}) at the "
            "guess, so the Legendre map pA = dL/dydot^A cannot be inverted (paper, "
            "section 4.3): neither the Hamiltonian nor the discrete problem's "
            "costates are defined. Every control must enter the cost with a "
            "non-singular Hessian."
        )


# The host side of a warm call, kept per BVP and transcription: the discrete problem
# and its node times. Building them (the ends' values and masks, the Module, the
# times) took ~0.7 ms of a ~7 ms warm `direct` at N = 64 (measured piece by piece). A
# BVP is immutable (its arrays are JAX arrays), so its identity is the key; the entry
# goes with the BVP (a weak reference). Not kept under a transformation (traced
# values) nor for a horizon taken from a guess.
_PREPARED: dict[int, tuple[weakref.ref, dict]] = {}


def _discrete(bvp: BVP, nodes: int, stages: int, horizon_guess: Solution | None):
    """`(disc, ts)` for `bvp` on `nodes` intervals: the `_Discrete` and its node
    times (numpy, where concrete)."""
    keep = horizon_guess is None and top_level()
    key = (nodes, stages)
    if keep:
        entry = _PREPARED.get(id(bvp))
        if entry is not None and entry[0]() is bvp and key in entry[1]:
            return entry[1][key]
    problem, nq, ny = bvp.problem, bvp.problem.nq, bvp.problem.ny
    t1 = bvp.t1
    if bvp.free_time:
        # The horizon to start from: the FreeTime guess, or a Solution's own.
        t1 = bvp.t0 + (bvp.horizon() if horizon_guess is None
                       else guess_horizon(bvp, horizon_guess))
    disc = _Discrete(
        problem=problem,
        lagrangian=built_lagrangian(problem, bvp.hamiltonian),
        t0=bvp.t0,
        t1=t1,
        values0=bvp.start._values(nq, ny),
        values1=bvp.end._values(nq, ny),
        fixed0=tuple(bool(b) for b in bvp.start._masks(nq, ny, "start")),
        fixed1=tuple(bool(b) for b in bvp.end._masks(nq, ny, "end")),
        N=nodes,
        free_time=bvp.free_time,
        stages=stages,
    )
    ts = disc.times()
    if not is_traced(ts):
        ts = np.asarray(ts)
    if keep:
        entry = _PREPARED.get(id(bvp))
        if entry is None or entry[0]() is not bvp:
            ident = id(bvp)

            def forget(ref):
                if _PREPARED.get(ident, (None,))[0] is ref:
                    del _PREPARED[ident]

            entry = _PREPARED[ident] = (weakref.ref(bvp, forget), {})
        entry[1][key] = (disc, ts)
    return disc, ts


# ---------------------------------------------------------------------------------
# The entry point.
# ---------------------------------------------------------------------------------

DEFAULT_NODES = 64


def direct(
    bvp: BVP,
    args: Any = None,
    *,
    nodes: int = DEFAULT_NODES,
    guess: Callable | Solution | None = None,
    integrator: GaussLegendre = GaussLegendre(1),
    max_steps: int = 100,
    tol: float = 1e-11,
    throw: bool = True,
) -> Solution:
    """Solve the paper's discrete variational problem on D_d^(2) (section 6).

    Minimises `sum_k h L((q_k + q_{k+1})/2, (y_k + y_{k+1})/2, (y_{k+1} - y_k)/h)`
    over the node states `(q_k, y_k)`, `k = 0..N`, subject to the midpoint constraint
    `(q_{k+1} - q_k)/h = rho((q_k + q_{k+1})/2) (y_k + y_{k+1})/2` (the paper prints
    `rho((q_0 + q_0)/2)`, a misprint for the midpoint; docs/errata.md) and the BVP's
    boundary conditions, by Newton's method on the KKT system with inertia
    correction and an augmented-Lagrangian line search (module docstring). The
    costates at the nodes are the discrete Legendre transforms of the augmented
    discrete Lagrangian (docs/direct.md), so that the result is a guess for
    `tdstar.solve` (and `tdstar.sweep`).

    **Arguments:**

    - `bvp`: a `tdstar.BVP` built from a `tdstar.OptimalControlProblem` (direct
        needs the Lagrangian), with `tdstar.Fixed` ends and no `bc`. Its `t1` may be
        a `tdstar.FreeTime`: the horizon is then an unknown too, started from the
        FreeTime guess (or from a Solution guess's own horizon), and the result's
        `ts` are on the solved horizon (docs/direct.md).
    - `args`: passed to the problem's callables; traced.
    - `nodes`: the number `N` of intervals (the solution has `N + 1` nodes,
        `h = (t1 - t0) / N`); at least 4.
    - `guess`: `None` (the straight line between the prescribed configurations); a
        callable `t -> q` (a configuration path: the velocities `y` at the nodes are
        the least-squares solution of `rho(q) y = dq/dt`, `dq/dt` by forward-mode
        autodiff of the path); a callable `t -> (q, y)`; or a `tdstar.Solution`.
        Multipliers start at zero, and the prescribed end components replace the
        path's.
    - `integrator`: the transcription. `tdstar.GaussLegendre(1)` (the default) is
        the paper's midpoint rule above; `tdstar.GaussLegendre(s)`, `s >= 2`, is
        s-stage Gauss collocation on D (order `2 s`): the stage slopes of `q` and `y`
        are unknowns, the constraint `qdot = rho(q) y` holds at the Gauss points,
        and the cost is their quadrature. Its optimality conditions are
        `tdstar.GaussLegendre(s)` on Hamilton's equations, so that the result is
        the extremal of `tdstar.solve` with that integrator, one step per interval
        (docs/direct.md, "Higher order").
    - `max_steps`: the most Newton iterations.
    - `tol`: the solve stops when the KKT residual's max norm is below `tol`.
    - `throw`: raise `tdstar.ShootingError` if the solve fails; if `False`, return the
        Solution with `converged=False` and its `result`.

    **Returns:** a `tdstar.Solution` on the `N + 1` nodes: `zs` the states and
    discrete costates `(q, y, pq, py)`, `cost` the discrete action `sum_k L_d`,
    `residual` the KKT residual, `iterations` the Newton iterations. Its `evaluate`
    re-integrates Hamilton's equations from the nearest node with `integrator` (one
    step), the Hamiltonian counterpart of the transcription.

    **Raises:**

    - `ValueError` for a BVP built from a bare Hamiltonian, with `bc` or a missing
        end, too few `nodes`, a guess of the wrong shape, an `integrator` other than
        `tdstar.GaussLegendre`, or a problem whose Legendre map is singular at the
        guess.
    - `tdstar.ShootingError` with `throw=True` if the solve fails.
    """
    check_x64("tdstar.direct")
    check_instance("bvp", bvp, BVP, "tdstar.BVP")
    problem = getattr(bvp, "problem", None)
    if problem is None:
        raise ValueError(
            "tdstar.direct needs the Lagrangian: build the BVP from a "
            "`tdstar.OptimalControlProblem` (`tdstar.BVP(problem, t0, t1, start, "
            "end)`), not from a bare Hamiltonian, which has no Lagrangian on D^(2) "
            "to discretise."
        )
    if bvp.bc is not None or bvp.start is None or bvp.end is None:
        raise ValueError(
            "tdstar.direct needs both ends as `tdstar.Fixed` and no `bc`; got "
            f"start={type(bvp.start).__name__}, end={type(bvp.end).__name__}, "
            f"bc={'given' if bvp.bc is not None else None}."
        )
    if problem.bounds is not None:
        # The discrete problem has no inequality constraints: it would return the
        # unbounded optimum as if it were the bounded one.
        raise ValueError(
            "tdstar.direct does not handle control `bounds` (the discrete problem has "
            "no inequality constraints). Solve the problem without bounds for a "
            "guess and give it to `tdstar.solve` (as `tdstar.solve` does by itself "
            "for a bounded problem without a guess)."
        )
    nodes = check_int("nodes", nodes, minimum=4)
    if not isinstance(integrator, GaussLegendre):
        raise ValueError(
            "`integrator` must be a `tdstar.GaussLegendre(stages)` (the transcription: "
            "1 stage is the paper's midpoint rule, more are Gauss collocation); got "
            f"{type(integrator).__name__}. Other integrators have no discrete "
            "Lagrangian here."
        )
    max_steps = check_int("max_steps", max_steps)
    args = traced_args(args)
    # (A free final time started from a Solution's own horizon depends on the guess.)
    disc, ts = _discrete(bvp, nodes, integrator.stages,
                         guess if bvp.free_time and isinstance(guess, Solution)
                         else None)
    q, qdot, y, has_y = _path_arrays(disc, guess, ts, args)
    # A free final time's horizon is searched along the path first, unless the
    # guess is a Solution, whose horizon is taken as it is (a warm start).
    fields, singular_values = _compiled_direct(
        disc, q, qdot, y, has_y, args, max_steps, np.asarray(tol, float),
        bvp.free_time and not isinstance(guess, Solution),
    )
    _check_regular(singular_values)
    sol = Solution(**fields, hamiltonian=bvp.hamiltonian, args=args,
                   integrator=integrator, steps=1)
    if throw and not bool(sol.converged):
        raise ShootingError(
            f"tdstar.direct failed: {RESULTS[sol.result]}\n"
            f"KKT residual reached: {float(sol.residual):.3e} after "
            f"{int(sol.iterations)} iterations.\n"
            "What to try: a guess path closer to the expected motion (a configuration "
            "path `t -> q` is enough), more `nodes`, more `max_steps`, or "
            "continuation from an easier problem. Pass `throw=False` to get the "
            "Solution anyway."
        )
    return sol

