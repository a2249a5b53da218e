"""The one implicit stage solver shared by the symplectic methods.

Gauss-Legendre collocation and symplectic Euler both advance a step by solving
stage equations `F(X; t, z, h) = 0` for stage variables `X`, whose simplified-Newton
matrix is `M = I - K` for a linearisation `K` frozen at the step's start. This module
solves them once for every such method:

- a cheap iteration first: `M^{-1}` applied as its Neumann series to second order,
  `P = I + K + K^2`, so each iteration contracts the error by `O(|K|^3)` for one
  matrix-vector product, with no factorisation (on a CPU, factorising the
  `(s n) x (s n)` matrix costs more than the rest of a step for `n ~ 10`);
- only if that does not converge (few steps, a stiff region), `M` factorised by LU;
- the solution differentiated implicitly (`tdstar._implicit.implicit_solve`) with the
  exact `dF/dX` at the solution, so that `jax.jacfwd` through a flow is the exact
  derivative of the discrete flow map, whatever the iteration did.

A method subclasses `AbstractSymplectic` and says what its stages are
(`stage_guess`, `stage_residual`, `stage_linearisation`, `stage_jacobian`) and how
the step ends (`finish`).
"""

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from .._core.implicit import dense_linear_solve, implicit_solve
from .._core.results import RESULTS
from .base import AbstractFixedStep


# Iterations of the cheap (Neumann-preconditioned) attempt before factorising.
CHEAP_ITERATIONS = 12

# Stage-solver outcomes (an int, carried through the custom JVP with no tangent).
_CONVERGED, _NOT_CONVERGED, _NONFINITE = 0, 1, 2


def _newton(residual, x0, params, precondition, ref_scale, max_steps, done):
    """Quasi-Newton `x <- x - P F(x)`, with `P = precondition` a fixed approximation
    of the inverse Jacobian; returns `(x, outcome)`. `done=True` returns `x0` as
    converged, with no iteration.

    Stops when the increment is at round-off relative to the reference scale (the
    state the step starts from: increments below its last bit cannot change the
    result), or when it stops decreasing while already tiny (the noise floor of F's
    evaluation), or at a non-finite increment.
    """
    eps = jnp.finfo(x0.dtype).eps

    def cond(carry):
        _, _, k, stop, _ = carry
        return (~stop) & (k < max_steps)

    def body(carry):
        x, prev_norm, k, _, _ = carry
        dx = precondition(residual(x, params))
        x_new = x - dx
        norm = jnp.max(jnp.abs(dx))
        scale = ref_scale + jnp.max(jnp.abs(x_new))
        converged = norm <= 2 * eps * scale
        # Noise floor: the increment no longer shrinks, and is already far below the
        # scale (a diverging iteration is large, not tiny).
        stalled = (norm >= prev_norm) & (norm <= 1e-12 * scale)
        finite = jnp.isfinite(norm)
        ok = finite & (converged | stalled)
        outcome = jnp.where(
            ok, _CONVERGED, jnp.where(finite, _NOT_CONVERGED, _NONFINITE)
        )
        return x_new, norm, k + 1, ok | ~finite, outcome

    done = jnp.asarray(done)
    init = (x0, jnp.asarray(jnp.inf, x0.dtype), 0, done,
            jnp.where(done, _CONVERGED, _NOT_CONVERGED))
    x, _, _, _, outcome = jax.lax.while_loop(cond, body, init)
    return x, outcome


def solve_stages(params, x0, *, residual, linearisation, jacobian, max_steps):
    """Solve `residual(x, params) = 0` from `x0`; returns `(x, outcome)`.

    `linearisation(params) -> (K, ref_scale)` gives the frozen `K` (a matrix on the
    flattened `x`) of the simplified-Newton matrix `I - K`, and a reference scale;
    `jacobian(x, params)` the exact `dF/dx` at `x`, for the implicit derivative.
    """

    def solve(params, x0):
        K, ref_scale = linearisation(params)
        eye = jnp.eye(K.shape[0], dtype=K.dtype)
        # One matrix, so that each cheap iteration is a single product.
        P = eye + K + K @ K
        cheap = lambda r: (P @ r.reshape(-1)).reshape(r.shape)  # noqa: E731
        x, outcome = _newton(
            residual, x0, params, cheap, ref_scale, CHEAP_ITERATIONS, False
        )
        ok = outcome == _CONVERGED

        def exact_newton(_):
            lu = jsl.lu_factor(eye - K)
            exact = lambda r: jsl.lu_solve(lu, r.reshape(-1)).reshape(r.shape)  # noqa: E731
            # `done=ok`: under vmap both branches of the `cond` run for every lane
            # (as a `select`), and the lanes the cheap iteration solved must not
            # iterate again.
            return _newton(residual, x0, params, exact, ref_scale, max_steps, ok)

        # Outside vmap only one branch runs: the factorisation is paid for only when
        # the cheap iteration failed. (Not a loop that runs at most once, which would
        # skip the factorisation under vmap too: XLA hoists the loop-invariant
        # factorisation out of the loop, and every step would pay for it.)
        return jax.lax.cond(ok, lambda _: (x, outcome), exact_newton, None)

    return implicit_solve(
        params, x0, solve=solve, residual=residual,
        linear_solve=dense_linear_solve(jacobian),
    )


def outcome_result(outcome) -> RESULTS:
    """The `tdstar.RESULTS` code of a stage solve's outcome."""
    return RESULTS.where(
        outcome == _CONVERGED,
        RESULTS.successful,
        RESULTS.where(
            outcome == _NONFINITE, RESULTS.nonfinite_state, RESULTS.stage_solve_failed
        ),
    )


class AbstractSymplectic(AbstractFixedStep):
    """A fixed-step symplectic one-step method with implicit stages.

    Subclasses define the stages; `step` solves them with the shared stage solver
    (at most `max_newton` iterations after the cheap attempt) and calls `finish`.
    A step that does not converge returns `RESULTS.stage_solve_failed`; one whose
    stage equations become non-finite (a singular Hamiltonian on the path),
    `RESULTS.nonfinite_state`.
    """

    max_newton: eqx.AbstractVar[int]

    @abc.abstractmethod
    def stage_guess(self, hamiltonian, t, z, h, args, state):
        """The starting point of the stage iteration."""

    @abc.abstractmethod
    def stage_residual(self, hamiltonian, t, z, h, args, X):
        """`F(X)`, zero at the stage solution, with the shape of `X`."""

    @abc.abstractmethod
    def stage_linearisation(self, hamiltonian, t, z, h, args):
        """`K`, with `I - K` the simplified-Newton matrix of `F` (frozen at `z`)."""

    @abc.abstractmethod
    def stage_jacobian(self, hamiltonian, t, z, h, args, X):
        """The exact `dF/dX` at `X`, a matrix on the flattened `X`."""

    @abc.abstractmethod
    def finish(self, hamiltonian, t, z, h, args, X, integrand) -> tuple[Any, Any, Any]:
        """`(z_next, quadrature, state)` from the stage solution `X`."""

    def step(self, hamiltonian, t, z, h, args, state, integrand=None):
        # The Hamiltonian's arrays are differentiated (sensitivities with respect to
        # its parameters); its code is closed over.
        ham_dynamic, ham_static = eqx.partition(hamiltonian, eqx.is_array)

        def unpack(params):
            t_, z_, h_, ham_dyn, args_ = params
            return eqx.combine(ham_dyn, ham_static), t_, z_, h_, args_

        X, outcome = solve_stages(
            (t, z, h, ham_dynamic, args),
            self.stage_guess(hamiltonian, t, z, h, args, state),
            residual=lambda X_, p: self.stage_residual(*unpack(p), X_),
            linearisation=lambda p: (
                self.stage_linearisation(*unpack(p)), jnp.max(jnp.abs(p[1]))
            ),
            jacobian=lambda X_, p: self.stage_jacobian(*unpack(p), X_),
            max_steps=self.max_newton,
        )
        z_next, quad, state = self.finish(hamiltonian, t, z, h, args, X, integrand)
        return z_next, outcome_result(outcome), quad, state
