"""Small symmetric positive-definite solves, unrolled at trace time.

The matrices of the construction are k x k with k the rank of D; see the comment
below for why they are not left to `jnp.linalg.solve`.
"""

import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, Float


# ---------------------------------------------------------------------------------
# Small linear algebra that compiles away.
#
# The matrices here are k x k with k the rank of D (2 for every example in the
# paper). On CPU, `jnp.linalg.solve` is a LAPACK custom call that XLA cannot fuse
# with the few arithmetic operations around it, and that call alone costs more than a
# hand-written Hamiltonian's whole vector field. An unrolled square-root-free
# Cholesky factorisation `A = L D L^T` is a handful of scalar operations instead, and
# for a diagonal `A` (a frame orthogonal for the metric, as in all of the paper's
# examples) it reduces to one division per entry when written over the non-zero
# entries (`_spd_solve_entries`, `tdstar._model.entries`). Both matrices solved
# with, the restricted metric and the cost's Hessian in u, are symmetric, and
# positive definite where the construction is valid (`NonholonomicSystem.check`,
# `OptimalControlProblem.check_regularity`).
# ---------------------------------------------------------------------------------

_UNROLL_MAX = 4


def _spd_solve(A: Float[Array, "k k"], b: Float[Array, "k *m"]) -> Array:
    """Solve `A x = b` for symmetric positive definite `A` (`L D L^T`, unrolled)."""
    k = A.shape[0]
    if k > _UNROLL_MAX:
        return jsl.cho_solve(jsl.cho_factor(A, lower=True), b)
    L = [[None] * k for _ in range(k)]
    d = [None] * k
    for j in range(k):
        s = A[j, j]
        for p in range(j):
            s = s - L[j][p] ** 2 * d[p]
        d[j] = s
        for i in range(j + 1, k):
            s = A[i, j]
            for p in range(j):
                s = s - L[i][p] * L[j][p] * d[p]
            L[i][j] = s / d[j]
    # L z = b (unit lower triangular), then D L^T x = z.
    z = [None] * k
    for i in range(k):
        s = b[i]
        for p in range(i):
            s = s - L[i][p] * z[p]
        z[i] = s
    x = [None] * k
    for i in reversed(range(k)):
        s = z[i] / d[i]
        for p in range(i + 1, k):
            s = s - L[p][i] * x[p]
        x[i] = s
    return jnp.stack(x)


def _mm(A: Array, B: Array) -> Array:
    """The matrix product `A @ B` for small operands, as a fusable multiply-and-sum.

    XLA lowers `@` to a `dot`, which on CPU is a separate library call per product;
    the frames and metrics here are a few entries each, and as elementwise arithmetic
    XLA fuses them with everything around them.
    """
    if A.ndim == 1:
        return _mm(A[None, :], B)[0]
    if B.ndim == 1:
        return _mm(A, B[:, None])[:, 0]
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def _vdot(a: Array, b: Array) -> Array:
    return jnp.sum(a * b)


def _spd_inverse(A: Float[Array, "k k"]) -> Float[Array, "k k"]:
    return _spd_solve(A, jnp.eye(A.shape[0], dtype=A.dtype))
