"""Gauss-Legendre collocation: symplectic, symmetric, order 2s, for any Hamiltonian."""

import functools as ft
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._core.checks import check_int
from .implicit import AbstractSymplectic


# ---------------------------------------------------------------------------------
# Butcher tableaux of the Gauss-Legendre collocation methods. Source: E. Hairer,
# C. Lubich, G. Wanner, "Geometric Numerical Integration", 2nd ed., Springer 2006,
# section II.1.3 (Table 1.1 for s = 2 and s = 3); s = 1 is the implicit midpoint rule.
# Order 2s; symplectic for every s (ibid., Theorem VI.4.2).
# ---------------------------------------------------------------------------------
_S3 = math.sqrt(3.0)
_S15 = math.sqrt(15.0)
PRINTED_TABLEAUX: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {
    1: (np.array([[0.5]]), np.array([1.0]), np.array([0.5])),
    2: (
        np.array([[1 / 4, 1 / 4 - _S3 / 6], [1 / 4 + _S3 / 6, 1 / 4]]),
        np.array([1 / 2, 1 / 2]),
        np.array([1 / 2 - _S3 / 6, 1 / 2 + _S3 / 6]),
    ),
    3: (
        np.array(
            [
                [5 / 36, 2 / 9 - _S15 / 15, 5 / 36 - _S15 / 30],
                [5 / 36 + _S15 / 24, 2 / 9, 5 / 36 - _S15 / 24],
                [5 / 36 + _S15 / 30, 2 / 9 + _S15 / 15, 5 / 36],
            ]
        ),
        np.array([5 / 18, 4 / 9, 5 / 18]),
        np.array([1 / 2 - _S15 / 10, 1 / 2, 1 / 2 + _S15 / 10]),
    ),
}


def tableau_from_nodes(stages: int):
    """The Gauss-Legendre tableau for any number of stages, computed from its nodes.

    c: the zeros of the shifted Legendre polynomial P_s(2 t - 1); b_j = int_0^1 l_j;
    a_ij = int_0^{c_i} l_j, with l_j the Lagrange basis on the nodes (the collocation
    conditions, Hairer, Lubich, Wanner, section II.1.3). Used for s > 3, and in the
    tests to check the printed tableaux for s <= 3.
    """
    x, w = np.polynomial.legendre.leggauss(stages)
    c, b = (x + 1) / 2, w / 2
    A = np.zeros((stages, stages))
    for j in range(stages):
        others = np.delete(c, j)
        basis = np.polynomial.Polynomial(
            np.polynomial.polynomial.polyfromroots(others) if others.size else [1.0]
        ) / np.prod(c[j] - others)
        antiderivative = basis.integ()
        A[:, j] = antiderivative(c) - antiderivative(0.0)
    return A, b, c


@ft.cache
def tableau(stages: int):
    """`(A, b, c)` for `stages` stages: the printed tableau for s <= 3, else computed
    from the nodes."""
    if stages in PRINTED_TABLEAUX:
        return PRINTED_TABLEAUX[stages]
    return tableau_from_nodes(stages)


def lagrange_extrapolation(c: np.ndarray) -> np.ndarray:
    """`E` with `Z_next ~= E @ Z`: the collocation polynomial continued one step.

    The collocation polynomial of a step, `u(t + theta h) - z = sum_j l_j(theta) Z_j`
    (Lagrange basis on the nodes {0, c_1..c_s}, the node 0 carrying the value 0), is
    evaluated at the next step's nodes, `Z_next_i = u(t + (1 + c_i) h) - u(t + h)`.
    (Hairer, Wanner, "Solving ODEs II", section IV.8, starting values.)
    """
    nodes = np.concatenate([[0.0], c])

    def basis(j, theta):  # l_j for the node c_j (index j + 1 in `nodes`)
        others = np.delete(nodes, j + 1)
        return np.prod((theta - others) / (c[j] - others))

    s = c.size
    return np.array(
        [[basis(j, 1 + c[i]) - basis(j, 1.0) for j in range(s)] for i in range(s)]
    )


@ft.cache
def _constants(stages: int):
    """The per-step constants: `(A, b, c, d, E)` with `d = b^T A^{-1}` and `E` the
    extrapolation of the stages to the next step."""
    A, b, c = tableau(stages)
    return A, b, c, np.linalg.solve(A.T, b), lagrange_extrapolation(c)


class GaussLegendre(AbstractSymplectic):
    """Gauss-Legendre collocation with `stages` = 1 to 6 (order `2 stages`).

    Symplectic for any Hamiltonian, separable or not, and symmetric (time-reversible).
    `stages=1` is the implicit midpoint rule. The stage equations are solved to
    round-off by the shared implicit stage solver (at most `max_newton` iterations
    after a cheap first attempt), started from the previous step's collocation
    polynomial, and differentiated implicitly.

    **Arguments:**

    - `stages`: 1 to 6 (the printed tableaux for 1, 2, 3; computed from the nodes
        beyond, where the monomial construction starts to lose digits past 6).
    - `max_newton`: the most Newton iterations per step; a step that does not converge
        returns `RESULTS.stage_solve_failed`.

    **Raises:** `ValueError` for any other number of stages.
    """

    stages: int = eqx.field(static=True, default=3)
    max_newton: int = eqx.field(static=True, default=50)

    def __check_init__(self):
        if check_int("stages", self.stages) > 6:
            raise ValueError(
                "`stages` must be an int from 1 to 6 (order 2 stages); got "
                f"{self.stages!r}."
            )
        check_int("max_newton", self.max_newton)

    @property
    def order(self) -> int:  # pyright: ignore[reportIncompatibleVariableOverride]
        return 2 * self.stages

    def init(self, hamiltonian, t, z, h, args):
        # The first step starts from Z_i = c_i h f(z) (explicit Euler to each node).
        c = tableau(self.stages)[2]
        f0 = hamiltonian.vector_field(t, z, args)
        return h * jnp.asarray(c)[:, None] * f0[None, :]

    def stage_guess(self, hamiltonian, t, z, h, args, state):
        return state

    def stage_residual(self, hamiltonian, t, z, h, args, Z):
        # Stage-increment form (Hairer, Lubich, Wanner, section VIII.6.1):
        #   Z_i = h sum_j a_ij f(t + c_j h, z + Z_j),
        # better conditioned than the K form since Z = O(h).
        A, _, c = tableau(self.stages)
        F = jax.vmap(lambda tc, Zi: hamiltonian.vector_field(tc, z + Zi, args))(
            t + jnp.asarray(c) * h, Z
        )
        return Z - h * (jnp.asarray(A) @ F)

    def stage_linearisation(self, hamiltonian, t, z, h, args):
        # M = I - h A (x) J, with J = f'(z) frozen at the step's start.
        A = tableau(self.stages)[0]
        # (`jacfwd` of the field itself, not `field_jacobian`: its primal is the
        # field at z that the stage guess evaluates too; the flat form here made the
        # flow slower.)
        J = jax.jacfwd(hamiltonian.vector_field, argnums=1)(t, z, args)
        return jnp.kron(h * jnp.asarray(A), J)

    def stage_jacobian(self, hamiltonian, t, z, h, args, Z):
        # dF/dZ at the solution, T -> T - h A @ [J_j T_j]_j, from the s stage
        # Jacobians J_j = f'(z + Z_j) (s n Hessian-vector products, not s^2 n), by
        # `field_jacobian`, which made the flow with its Jacobian and a warm solve
        # faster than `jacfwd` of the field did (BENCHMARKS.md, bench_nonholonomic).
        A, _, c = tableau(self.stages)
        Js = jax.vmap(hamiltonian.field_jacobian, in_axes=(0, 0, None))(
            t + jnp.asarray(c) * h, z[None, :] + Z, args)
        s, n = self.stages, z.size
        blocks = jnp.asarray(A)[:, :, None, None] * Js[None, :, :, :]  # [i, j, a, b]
        return jnp.eye(s * n) - h * blocks.transpose(0, 2, 1, 3).reshape(s * n, s * n)

    def finish(self, hamiltonian, t, z, h, args, Z, integrand):
        _, b, c, d, E = _constants(self.stages)
        if integrand is None:
            quad = jnp.zeros((), z.dtype)
        else:
            # Gauss quadrature on the stage values: exactly what the method computes
            # for the augmented component c' = integrand(t, z) (order 2s).
            values = jax.vmap(integrand)(t + jnp.asarray(c) * h, z[None, :] + Z)
            quad = h * jnp.asarray(b) @ values
        # z_next = z + h sum_i b_i f(z + Z_i) = z + sum_i d_i Z_i with d = b^T A^{-1}
        # (exact at the stage solution; saves s evaluations of f per step).
        return z + jnp.asarray(d) @ Z, quad, jnp.asarray(E) @ Z
