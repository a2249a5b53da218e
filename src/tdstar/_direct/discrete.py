"""The discrete problem on D_d^(2): its unknowns, objective, constraints and KKT
blocks (the transcription is described in `tdstar._direct.direct`'s docstring).
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._core.checks import is_traced
from .._core.grids import uniform_grid
from .._integrators.gauss_legendre import tableau
from .._model.problem import OptimalControlProblem


# ---------------------------------------------------------------------------------
# The discrete problem.
# ---------------------------------------------------------------------------------


@eqx.filter_jit
def _traced_once(f, *inputs):
    """`f(*inputs)`, traced once per program and shape: the direct program calls the
    problem's Lagrangian and frame in a dozen places (the merit function, the
    gradients, the Hessian, the projection), each of which would otherwise run the
    Python of the entry-wise construction again (`tdstar._nonholonomic`); as a
    nested `jit` each later call reuses the first trace (XLA inlines it). This
    shortens tracing and lowering; XLA's compile is unchanged."""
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
    # The BVP's terminal cost `phi(q, y, args)` (or None), added to the objective at
    # the last node (`terminal`).
    terminal_cost: Callable | None = None

    def terminal(self, x, args):
        """`phi` at the last node's `x = (q, y)` (zero without one)."""
        if self.terminal_cost is None:
            return jnp.zeros(())
        return self.terminal_cost(x[: self.nq], x[self.nq :], args)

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
        X[:-1], Z, X[1:])) + disc.terminal(X[-1], args)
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
    nodes = _to_nodes(disc, g)
    if disc.terminal_cost is not None:
        # The terminal cost's gradient at the last node (its free components: the
        # per-interval `g`, from which the costates are read, leave it out, so that
        # `p_N = D_2 l_{N-1} = -dphi/dx` there).
        dphi = jax.grad(disc.terminal)(X[-1], args) * disc.free()[-1]
        nodes = nodes.at[-1, disc.ni :].add(dphi)
    return nodes, g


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
    if disc.terminal_cost is not None:
        D = D.at[-1, ni:, ni:].add(jax.hessian(disc.terminal)(X[-1], args))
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
    x_{k+1})`), bordered by the constraint Jacobian, with a zero `mu` block: faster
    than `jax.hessian` in all of `v`, whose forward sweeps over the multipliers only
    rebuild the Jacobian (most for Gauss collocation; BENCHMARKS.md, bench_direct)."""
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
