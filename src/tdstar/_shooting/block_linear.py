"""The multiple-shooting Newton system solved by its structure, in memory and time
linear in the number of segments.

The shooting Jacobian is almost block diagonal. With `N` segments, `2n` the size of a
state on T*D and `Phi_k` the Jacobian of segment `k`'s flow map, its columns are the
node unknowns `x_0` (the start's unknowns, or its full state with `bc`), `x_1`, ...,
`x_(N-1)` and, for a free final time, `T`; its rows are the start conditions (with
`bc`), the continuity conditions `Phi_k dx_k - dx_(k+1)` (`k = 0..N-2`) and the final
conditions (the end's, `bc`'s and `H = 0`, all through the last segment's end). Row
block `k` touches column blocks `k` and `k + 1` only, apart from the border columns
that many rows share: `x_0` when `bc` ties it to the end, and `T` (every segment's
end depends on it). Materialised as a dense matrix (lineax's default) it takes
`(2n N)^2` numbers and its LU `(2n N)^3 / 3` operations; here both are linear in `N`.

**The blocks.** The Jacobian is read from its linear operator by `2 * 2n + border`
matrix-vector products instead of `2n N`: the column blocks of even and of odd
nodes touch disjoint rows, so one product with the `j`-th column of every even node
at once returns each of their blocks' `j`-th columns exactly (each row gets one
non-zero term; Curtis, Powell and Reid, "On the estimation of sparse Jacobian
matrices", J. Inst. Math. Appl. 13, 1974). With `tdstar.solve`'s residual, whose JVP
applies each segment's block computed once, the products cost `O(N n^2)` each.

**The elimination** is Gaussian elimination with partial pivoting in the order of
the nodes, the border columns last: at node `k` the rows that touch it (the `c`
rows left over from node `k - 1` and the new row block) are stacked, LU-factorised
with row pivoting among them (`jax.lax.linalg.lu` of a tall block), and the
`2n` pivot rows kept; the `c` rows left, with fill in the next node's and the border
columns, carry on to node `k + 1`. This is row-pivoted elimination of the banded
matrix, as de Boor's SOLVEBLOK does for almost block diagonal systems (C. de Boor and
R. Weiss, ACM TOMS 6, 1980): the rows stacked at a node are all the rows with
entries in its columns, so the pivots are those of dense partial pivoting of the
matrix with its border columns moved last, and so is the stability. Condensing the
continuity conditions onto the first node instead would multiply the `Phi_k`
together, whose products grow exponentially with the horizon: the instability that
multiple shooting exists to avoid. The border columns are solved last from the
`border x border` system of the rows left over (plus the start's conditions with
`bc`), by dense LU.

Transposed solves (the reverse-mode derivative through `optimistix.ImplicitAdjoint`)
use the same factors: with `T` the product of the per-node row operations and `U`
the block upper triangular result, `J = T^-1 U`, so `J^T y = c` is solved by `U^T z
= c` (forward over the nodes) and `y = T^T z` (backward).
"""

import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from .globalised import GlobalNewton


# Below this many segments the dense LU is about as fast and compiles faster, and the
# results stay what they were bit for bit (`tdstar.solve`'s default of 8 segments
# keeps lineax's dense solve). Measured on the obstacle problem, 2 GL3 steps per
# segment, LAPACK on one thread: a Newton step (linearisation, Jacobian and solve)
# 0.45 / 0.40 ms (block / dense) at 8 segments, 0.65 / 0.71 at 16, 0.94 / 1.29 at 24,
# 1.21 / 1.93 at 32; the block solve compiles 0.3-0.9 s longer. Above, the dense
# solve's cubic LU and quadratic memory take over (BENCHMARKS.md, bench_scale).
MIN_SEGMENTS = 32


class BlockLayout(eqx.Module):
    """Where the blocks of a shooting Jacobian sit (all static).

    - `segments`: `N`.
    - `n2`: the size `2n` of a state on T*D.
    - `first`: the number of unknowns at node 0 (`n`, or `2n` for a full state).
    - `start_rows`: the rows before the continuity conditions (the start's
        conditions with `bc`), which touch `x_0` only.
    - `border_first`: whether `x_0` is a border column block (with `bc`, which ties
        it to the end); else it is the first node eliminated.
    - `free_time`: whether `T` is the last unknown (a border column).
    """

    segments: int = eqx.field(static=True)
    n2: int = eqx.field(static=True)
    first: int = eqx.field(static=True)
    start_rows: int = eqx.field(static=True)
    border_first: bool = eqx.field(static=True)
    free_time: bool = eqx.field(static=True)

    def __check_init__(self):
        if self.segments < 2:
            raise ValueError(
                f"A block layout needs at least 2 segments; got {self.segments}."
            )
        if self.border_first and self.first != self.n2:
            raise ValueError("With `border_first`, node 0 must hold a full state.")

    @property
    def size(self) -> int:
        """The number of unknowns (and of conditions)."""
        return self.first + (self.segments - 1) * self.n2 + int(self.free_time)

    @property
    def border(self) -> int:
        """The number of border columns: `x_0`'s (with `bc`), then `T`'s."""
        return self.n2 * int(self.border_first) + int(self.free_time)

    @property
    def final_rows(self) -> int:
        """The rows after the continuity conditions."""
        return self.size - self.start_rows - (self.segments - 1) * self.n2

    @property
    def carry(self) -> int:
        """The rows carried from one node's elimination to the next."""
        return self.n2 if self.border_first else self.n2 - self.first

    def seeds(self) -> np.ndarray:
        """The `size x (2 * n2 + border)` 0/1 matrix whose products with the
        Jacobian hold all its blocks: column `p * n2 + j` picks the `j`-th unknown
        of every non-border node of parity `p` (in elimination order), the last
        `border` columns one border unknown each."""
        N, n2, w0 = self.segments, self.n2, self.first
        S = np.zeros((self.size, 2 * n2 + self.border))
        off = int(self.border_first)
        for k in range(off, N):
            start = 0 if k == 0 else w0 + (k - 1) * n2
            width = w0 if k == 0 else n2
            parity = (k - off) % 2
            S[start + np.arange(width), parity * n2 + np.arange(width)] = 1.0
        border = self.border_columns()
        S[border, 2 * n2 + np.arange(border.size)] = 1.0
        return S

    def border_columns(self) -> np.ndarray:
        """The indices of the border unknowns, in the border's order."""
        cols = list(range(self.n2)) if self.border_first else []
        if self.free_time:
            cols.append(self.size - 1)
        return np.asarray(cols, dtype=int)


def block_layout(shooting: Any) -> BlockLayout | None:
    """The layout of `tdstar.solve`'s shooting Jacobian for `shooting` (a
    `Shooting`), or `None` where the dense solve is kept: fewer than `MIN_SEGMENTS`
    segments."""
    bvp = shooting.bvp
    if shooting.segments < MIN_SEGMENTS:
        return None
    n = bvp.n
    with_bc = bvp.bc is not None
    start_unknowns = bvp.start is not None and not with_bc
    return BlockLayout(
        segments=shooting.segments,
        n2=2 * n,
        first=n if start_unknowns else 2 * n,
        start_rows=n if (bvp.start is not None and with_bc) else 0,
        border_first=with_bc,
        free_time=bool(shooting.free_time),
    )


# ---------------------------------------------------------------------------------
# The blocks, from matrix-vector products.
# ---------------------------------------------------------------------------------


class Blocks(eqx.Module):
    """The non-zero blocks of a shooting Jacobian (`BlockLayout`'s rows and columns).

    `diag[k]`, `sub[k]`, `cont_border[k]`: continuity row block `k` on node `k` (for
    `k = 0`, its first `first` columns; unused where node 0 is a border), on node
    `k + 1`, and on the border columns. `final_last`, `final_border`: the final rows
    on node `N - 1` and on the border. `start_border`: the start rows on the border.
    """

    diag: Float[Array, "N1 n2 n2"]
    sub: Float[Array, "N1 n2 n2"]
    cont_border: Float[Array, "N1 n2 b"]
    final_last: Float[Array, "f n2"]
    final_border: Float[Array, "f b"]
    start_border: Float[Array, "s b"]


def blocks_from_products(layout: BlockLayout, JS) -> Blocks:
    """`Blocks` from `JS = J @ layout.seeds()`, exactly (each entry of `JS` is one
    entry of `J`, the other terms of its sum being structural zeros)."""
    N, n2, s = layout.segments, layout.n2, layout.start_rows
    off = int(layout.border_first)
    cont = JS[s: s + (N - 1) * n2].reshape(N - 1, n2, -1)
    even, odd = cont[..., :n2], cont[..., n2: 2 * n2]
    # Continuity row block k touches node k (parity (k - off) % 2 in the elimination
    # order) and node k + 1 (the other parity).
    node_even = (np.arange(N - 1) - off) % 2 == 0
    node_even = node_even[:, None, None]
    diag = jnp.where(node_even, even, odd)
    sub = jnp.where(node_even, odd, even)
    final = JS[s + (N - 1) * n2:]
    last = (N - 1 - off) % 2
    return Blocks(
        diag=diag,
        sub=sub,
        cont_border=cont[..., 2 * n2:],
        final_last=final[:, last * n2: (last + 1) * n2],
        final_border=final[:, 2 * n2:],
        start_border=JS[:s, 2 * n2:],
    )


def operator_blocks(layout: BlockLayout, operator: lx.AbstractLinearOperator) -> Blocks:
    """The blocks of the shooting Jacobian `operator`, from `2 * n2 + border`
    matrix-vector products (one vmapped call of `operator.mv`).

    **Raises:** `ValueError` if `operator` is not square of `layout.size`.
    """
    size = layout.size
    if operator.in_size() != size or operator.out_size() != size:
        raise ValueError(
            "The block shooting solver needs the shooting Jacobian, square of size "
            f"{size}; got an operator {operator.out_size()} x {operator.in_size()}."
        )
    S = jnp.asarray(layout.seeds(), dtype=operator.in_structure().dtype)
    JS = jax.vmap(operator.mv, in_axes=1, out_axes=1)(S)
    return blocks_from_products(layout, JS)


# ---------------------------------------------------------------------------------
# The elimination.
# ---------------------------------------------------------------------------------


def _eliminate(A, B):
    """One node's elimination: `A` (`m x w`) its column block in the stacked rows,
    `B` (`m x q`) the columns to its right. Returns the row permutation, the LU
    (`m x w`: `L1` unit lower and `U` upper in the top `w` rows, `L2` below), the
    pivot rows' right part `L1^-1 (P B)_top` and the rows left over, `(P B)_bot -
    L2 L1^-1 (P B)_top`."""
    lu, _, perm = jax.lax.linalg.lu(A)
    w = A.shape[1]
    PB = B[perm]
    top = jsl.solve_triangular(lu[:w], PB[:w], lower=True, unit_diagonal=True)
    return perm, lu, top, PB[w:] - lu[w:] @ top


def _apply(perm, lu, r):
    """The elimination's row operation on the rhs `r` of its stacked rows:
    `(L1^-1 (P r)_top, (P r)_bot - L2 L1^-1 (P r)_top)`."""
    w = lu.shape[1]
    Pr = r[perm]
    g = jsl.solve_triangular(lu[:w], Pr[:w], lower=True, unit_diagonal=True)
    return g, Pr[w:] - lu[w:] @ g


def _apply_transpose(perm, lu, a, beta):
    """The transpose of `_apply`'s operation on `(a, beta)`: `P^T (L1^-T (a - L2^T
    beta), beta)`, a vector on the stacked rows."""
    w = lu.shape[1]
    top = jsl.solve_triangular(lu[:w], a - lu[w:].T @ beta, lower=True,
                               unit_diagonal=True, trans=1)
    v = jnp.concatenate([top, beta])
    return jnp.zeros_like(v).at[perm].set(v)


def _back(lu, g, top, right):
    """A pivot block's unknowns: `U^-1 (g - top @ right)`."""
    w = lu.shape[1]
    return jsl.solve_triangular(lu[:w], g - top @ right, lower=False)


class Factors(eqx.Module):
    """The factorisation of a shooting Jacobian (`factor`).

    `first_*`: node 0's elimination (empty where node 0 is a border); `mid_*`: nodes
    `1..N-2`, stacked; `last_*`: node `N - 1`'s; `border_lu`, `border_piv`: the
    border system's LU. `transposed`: whether `solve` solves with `J^T`.
    """

    first_perm: Int[Array, " m0"]
    first_lu: Float[Array, "m0 w0"]
    first_top: Float[Array, "w0 q"]
    mid_perm: Int[Array, "M m"]
    mid_lu: Float[Array, "M m n2"]
    mid_top: Float[Array, "M n2 q"]
    last_perm: Int[Array, " mL"]
    last_lu: Float[Array, "mL n2"]
    last_top: Float[Array, "n2 b"]
    border_lu: Float[Array, "b b"]
    border_piv: Int[Array, " b"]
    transposed: bool = eqx.field(static=True, default=False)


def factor(layout: BlockLayout, blocks: Blocks) -> Factors:
    """Row-pivoted block elimination of the shooting Jacobian (module docstring)."""
    n2, w0, b = layout.n2, layout.first, layout.border
    dtype = blocks.diag.dtype
    B0 = jnp.concatenate([blocks.sub[0], blocks.cont_border[0]], axis=1)
    if layout.border_first:
        # Node 0 is a border: continuity block 0 (on node 1 and the border) is the
        # first carry, and node 1 the first node eliminated.
        first = (jnp.zeros((0,), jnp.int32), jnp.zeros((0, 0), dtype),
                 jnp.zeros((0, n2 + b), dtype))
        carry = B0
    else:
        perm, lu, top, carry = _eliminate(blocks.diag[0][:, :w0], B0)
        first = (perm, lu, top)
    c = layout.carry

    def step(carry, new):
        diag, sub, border = new
        A = jnp.concatenate([carry[:, :n2], diag])
        B = jnp.concatenate([
            jnp.concatenate([jnp.zeros((c, n2), dtype), carry[:, n2:]], axis=1),
            jnp.concatenate([sub, border], axis=1),
        ])
        perm, lu, top, left = _eliminate(A, B)
        return left, (perm, lu, top)

    carry, mid = jax.lax.scan(
        step, carry, (blocks.diag[1:], blocks.sub[1:], blocks.cont_border[1:]))
    A = jnp.concatenate([carry[:, :n2], blocks.final_last])
    B = jnp.concatenate([carry[:, n2:], blocks.final_border])
    last_perm, last_lu, last_top, left = _eliminate(A, B)
    S = jnp.concatenate([left, blocks.start_border])
    if b:
        border_lu, border_piv = jsl.lu_factor(S)
    else:
        border_lu, border_piv = S, jnp.zeros((0,), jnp.int32)
    return Factors(*first, *mid, last_perm, last_lu, last_top, border_lu,
                   border_piv)


def _split_rows(layout: BlockLayout, r):
    N, n2, s = layout.segments, layout.n2, layout.start_rows
    return r[:s], r[s: s + (N - 1) * n2].reshape(N - 1, n2), r[s + (N - 1) * n2:]


def solve(layout: BlockLayout, factors: Factors, r):
    """`x` with `J x = r` from `factor`'s `factors` of `J`."""
    n2 = layout.n2
    start, cont, final = _split_rows(layout, r)
    if layout.border_first:
        g0, carry = None, cont[0]
    else:
        g0, carry = _apply(factors.first_perm, factors.first_lu, cont[0])

    def forward(carry, xs):
        perm, lu, rk = xs
        g, left = _apply(perm, lu, jnp.concatenate([carry, rk]))
        return left, g

    carry, g_mid = jax.lax.scan(forward, carry,
                                (factors.mid_perm, factors.mid_lu, cont[1:]))
    g_last, left = _apply(factors.last_perm, factors.last_lu,
                          jnp.concatenate([carry, final]))
    rhs = jnp.concatenate([left, start])
    xb = jsl.lu_solve((factors.border_lu, factors.border_piv), rhs) if rhs.size else rhs
    x_last = _back(factors.last_lu, g_last, factors.last_top, xb)

    def backward(x_next, xs):
        lu, g, top = xs
        x = _back(lu, g, top, jnp.concatenate([x_next, xb]))
        return x, x

    x_first_mid, x_mid = jax.lax.scan(
        backward, x_last, (factors.mid_lu, g_mid, factors.mid_top), reverse=True)
    if layout.border_first:
        x0 = xb[:n2]
    else:
        x0 = _back(factors.first_lu, g0, factors.first_top,
                   jnp.concatenate([x_first_mid, xb]))
    parts = [x0, x_mid.reshape(-1), x_last]
    if layout.free_time:
        parts.append(xb[-1:])
    return jnp.concatenate(parts)


def solve_transpose(layout: BlockLayout, factors: Factors, c):
    """`y` with `J^T y = c` from `factor`'s `factors` of `J` (module docstring)."""
    N, n2, w0 = layout.segments, layout.n2, layout.first
    cb = c[layout.border_columns()]
    nodes = c[w0: w0 + (N - 1) * n2].reshape(N - 1, n2)
    # U^T z = c, forward over the nodes: U_k^T z_k = c_k - F_(k-1)^T z_(k-1), and
    # the border's S^T z_S = c_b - sum_k G_k^T z_k.
    if layout.border_first:
        z0 = None
        v = jnp.zeros((n2,), c.dtype)
        acc = jnp.zeros_like(cb)
    else:
        lu, top = factors.first_lu, factors.first_top
        z0 = jsl.solve_triangular(lu[:w0], c[:w0], lower=False, trans=1)
        v, acc = top[:, :n2].T @ z0, top[:, n2:].T @ z0

    def forward(carry, xs):
        v, acc = carry
        lu, top, ck = xs
        z = jsl.solve_triangular(lu[:n2], ck - v, lower=False, trans=1)
        return (top[:, :n2].T @ z, acc + top[:, n2:].T @ z), z

    (v, acc), z_mid = jax.lax.scan(
        forward, (v, acc), (factors.mid_lu, factors.mid_top, nodes[:-1]))
    lu = factors.last_lu
    z_last = jsl.solve_triangular(lu[:n2], nodes[-1] - v, lower=False, trans=1)
    acc = acc + factors.last_top.T @ z_last
    if cb.size:
        zS = jsl.lu_solve((factors.border_lu, factors.border_piv), cb - acc, trans=1)
    else:
        zS = cb
    n_left = zS.shape[0] - layout.start_rows
    # y = T^T z, backward over the nodes.
    out = _apply_transpose(factors.last_perm, lu, z_last, zS[:n_left])
    cc = layout.carry
    beta, y_final = out[:cc], out[cc:]

    def backward(beta, xs):
        perm, lu, z = xs
        out = _apply_transpose(perm, lu, z, beta)
        return out[:cc], out[cc:]

    beta, y_mid = jax.lax.scan(
        backward, beta, (factors.mid_perm, factors.mid_lu, z_mid), reverse=True)
    if layout.border_first:
        y0 = beta
    else:
        y0 = _apply_transpose(factors.first_perm, factors.first_lu, z0, beta)
    return jnp.concatenate([zS[n_left:], y0, y_mid.reshape(-1), y_final])


# ---------------------------------------------------------------------------------
# As a lineax solver, and in optimistix's solvers.
# ---------------------------------------------------------------------------------


class BlockShooting(lx.AbstractLinearSolver):
    """A `lineax` solver for the shooting Jacobian of `layout`, by row-pivoted block
    elimination (module docstring): memory and time linear in the segments, where
    `lineax.AutoLinearSolver` materialises the dense matrix.

    Its operator must be the shooting Jacobian, as a linear operator (`jax.linearize`
    of the residual, as optimistix's Newton makes it, or a
    `lineax.JacobianLinearOperator`, as `optimistix.ImplicitAdjoint` does): only the
    entries of its blocks are read, by `2 * 2n + border` products. Transposed solves
    (reverse-mode derivatives) reuse the factorisation. A singular block gives a
    non-finite solution, which lineax reports as `singular`, as for its LU.

    **Arguments:** `layout`, a `BlockLayout`.
    """

    layout: BlockLayout

    def init(self, operator, options):
        del options
        return factor(self.layout, operator_blocks(self.layout, operator))

    def compute(self, state: Factors, vector, options):
        del options
        if state.transposed:
            x = solve_transpose(self.layout, state, vector)
        else:
            x = solve(self.layout, state, vector)
        return x, lx.RESULTS.successful, {}

    def transpose(self, state: Factors, options):
        return dataclasses.replace(state, transposed=not state.transposed), options

    def conj(self, state: Factors, options):
        return state, options  # real

    def assume_full_rank(self):
        return True


def _takes_block_solver(linear_solver) -> bool:
    """Whether `linear_solver` leaves the choice to lineax for a square system."""
    return (isinstance(linear_solver, lx.AutoLinearSolver)
            and linear_solver.well_posed in (None, True))


def with_block_solver(root_finder, layout: BlockLayout | None):
    """`root_finder` with `BlockShooting(layout)` as its linear solver where it
    solves `J dx = r` with lineax's automatic choice: optimistix's `Newton` and
    `Chord`, and the Newton step of `Dogleg` and `GaussNewton`. Unchanged for
    `layout=None` and for every other solver (`LevenbergMarquardt` solves a damped,
    non-square system; a chosen linear solver is kept)."""
    if layout is None:
        return root_finder
    solver = BlockShooting(layout)
    if isinstance(root_finder, (optx.Newton, optx.Chord)):
        if _takes_block_solver(root_finder.linear_solver):
            return eqx.tree_at(lambda r: r.linear_solver, root_finder, solver)
        return root_finder
    if isinstance(root_finder, GlobalNewton):
        # Its Newton steps solve the block structure; its damped steps would not
        # (a dense QR of the stacked system: memory quadratic in the segments,
        # which the block elimination exists to avoid), so from here on it is
        # Newton alone, with Newton's test.
        if _takes_block_solver(root_finder.core.descent.linear_solver):
            return optx.Newton(root_finder.rtol, root_finder.atol,
                               norm=root_finder.norm, linear_solver=solver)
        return root_finder
    descent = getattr(root_finder, "descent", None)
    if (isinstance(root_finder, (optx.Dogleg, optx.GaussNewton))
            and isinstance(descent, (optx.DoglegDescent, optx.NewtonDescent))
            and _takes_block_solver(descent.linear_solver)):
        return eqx.tree_at(lambda r: r.descent.linear_solver, root_finder, solver)
    return root_finder


def block_adjoint(layout: BlockLayout | None) -> optx.ImplicitAdjoint:
    """optimistix's implicit adjoint, solving with `BlockShooting(layout)` (its
    default dense solve for `layout=None`)."""
    if layout is None:
        return optx.ImplicitAdjoint()
    return optx.ImplicitAdjoint(linear_solver=BlockShooting(layout))
