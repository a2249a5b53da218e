"""The block-tridiagonal KKT system of the discrete problem: a block LDL^T
elimination in the node ordering `w_k = (mu_{k-1}, x_k)` with static pivots, which
gives the inertia by Sylvester's law on the block pivots, and for Gauss collocation
the condensation of each interval's stage unknowns first.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array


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
    fuses, which in the block scan of `_factor_in_order` cost far less than LAPACK's
    eigendecomposition of the same blocks (syevd) or its LU inverse.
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
    wide instead of `s (2 nq + ny) + 2 n` (in chunks, as `_factor`, it ran longer:
    the wider blocks' batched steps cost more than the steps saved):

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
