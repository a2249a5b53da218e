"""Symplectic Euler for non-separable Hamiltonians (order 1)."""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from .._core.checks import check_int
from .implicit import AbstractSymplectic


class SymplecticEuler(AbstractSymplectic):
    """Symplectic Euler (order 1) for non-separable Hamiltonians.

    Implicit in the positions `(q, y)`, explicit in the momenta `(pq, py)`:
    `Q1 = Q0 + h dH/dP(Q1, P0)`, `P1 = P0 - h dH/dQ(Q1, P0)` (Hairer, Lubich, Wanner,
    "Geometric Numerical Integration", Theorem VI.3.3, the adjoint variant). The
    implicit equation is solved to round-off by the shared stage solver and
    differentiated implicitly, as for `GaussLegendre`.

    **Arguments:** `max_newton`: the most Newton iterations per step.
    """

    max_newton: int = eqx.field(static=True, default=50)
    order: ClassVar[int] = 1

    def __check_init__(self):
        check_int("max_newton", self.max_newton)

    def stage_guess(self, hamiltonian, t, z, h, args, state):
        half = z.size // 2
        return z[:half] + h * hamiltonian.vector_field(t, z, args)[:half]

    def stage_residual(self, hamiltonian, t, z, h, args, Q1):
        half = z.size // 2
        f = hamiltonian.vector_field(t, jnp.concatenate([Q1, z[half:]]), args)
        return Q1 - z[:half] - h * f[:half]

    def stage_linearisation(self, hamiltonian, t, z, h, args):
        # M = I - h J_QQ, J frozen at the step's start.
        half = z.size // 2
        return h * jax.jacfwd(hamiltonian.vector_field, argnums=1)(t, z, args)[
            :half, :half
        ]

    def stage_jacobian(self, hamiltonian, t, z, h, args, Q1):
        return jax.jacfwd(
            lambda Q: self.stage_residual(hamiltonian, t, z, h, args, Q)
        )(Q1)

    def finish(self, hamiltonian, t, z, h, args, Q1, integrand):
        half = z.size // 2
        mixed = jnp.concatenate([Q1, z[half:]])
        f = hamiltonian.vector_field(t, mixed, args)
        # The augmented component is treated like a momentum: explicit, at (Q1, P0).
        quad = jnp.zeros((), z.dtype) if integrand is None else h * integrand(t, mixed)
        return jnp.concatenate([Q1, z[half:] + h * f[half:]]), quad, None
