"""Integrators for Hamiltonian vector fields on T*D, and the one entry point `flow`.

Two kinds, one entry point:

- fixed-step symplectic integrators for general (non-separable) Hamiltonians:
  Gauss-Legendre collocation with 1, 2 or 3 stages (orders 2, 4, 6) and symplectic
  Euler (order 1). Their implicit equations are solved to round-off by simplified
  Newton iterations inside `lax.while_loop`, and differentiated *implicitly* (a custom
  JVP from the implicit function theorem), so that `jax.jacfwd` through `flow` is the
  exact derivative of the discrete flow map, independent of how many iterations the
  primal solve happened to take. That is what makes the discrete map's Jacobian
  symplectic to round-off, and the shooting Jacobian exact.
- adaptive integrators: any `diffrax` solver with a PID step-size controller, via
  `tdstar.Adaptive`, differentiated in forward mode (`diffrax.ForwardMode`).

The paper (section 6) names symplectic Runge-Kutta and collocation methods as the
natural integrators for its Hamiltonian formulation; this module provides them.
"""

import abc
import functools as ft
import math
from typing import Any, ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._custom_types import Args, State
from ._results import RESULTS
from ._hamiltonian import Hamiltonian
from ._implicit import dense_linear_solve, implicit_solve
from ._misc import check_float, check_int, check_x64, traced_args

# ---------------------------------------------------------------------------------
# Butcher tableaux of the Gauss-Legendre collocation methods. Source: E. Hairer,
# C. Lubich, G. Wanner, "Geometric Numerical Integration", 2nd ed., Springer 2006,
# section II.1.3 (Table 1.1 for s = 2 and s = 3); s = 1 is the implicit midpoint rule.
# Order 2s; symplectic for every s (ibid., Theorem VI.4.2).
# ---------------------------------------------------------------------------------
_S3 = math.sqrt(3.0)
_S15 = math.sqrt(15.0)
_GAUSS_TABLEAUX: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {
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




def _gauss_tableau_from_nodes(stages: int):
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


def _tableau(stages: int):
    if stages not in _GAUSS_TABLEAUX:
        _GAUSS_TABLEAUX[stages] = _gauss_tableau_from_nodes(stages)
    return _GAUSS_TABLEAUX[stages]


# ---------------------------------------------------------------------------------
# Implicit equations: simplified Newton to round-off, differentiated implicitly.
# ---------------------------------------------------------------------------------


def _newton(residual, x0, params, precondition, ref_scale, max_steps, done=False):
    """Quasi-Newton `x <- x - P F(x)`, with `P = precondition` a fixed approximation of
    the inverse Jacobian. `done=True` returns `(x0, True)` with no iteration.

    Stops when the increment is at round-off relative to the reference scale (the
    state the step starts from: increments below its last bit cannot change the
    result), or when it stops decreasing while already tiny (the noise floor of F's
    evaluation). Returns the solution and whether it converged.
    """
    eps = jnp.finfo(x0.dtype).eps

    def cond(carry):
        _, _, k, done, _ = carry
        return (~done) & (k < max_steps)

    def body(carry):
        x, prev_norm, k, _, _ = carry
        r = residual(x, params)
        dx = precondition(r)
        x_new = x - dx
        norm = jnp.max(jnp.abs(dx))
        scale = ref_scale + jnp.max(jnp.abs(x_new))
        converged = norm <= 2 * eps * scale
        # Noise floor: the increment no longer shrinks, and is already far below the
        # scale (a diverging iteration is large, not tiny).
        stalled = (norm >= prev_norm) & (norm <= 1e-12 * scale)
        finite = jnp.isfinite(norm)
        ok = finite & (converged | stalled)
        done = ok | ~finite
        return x_new, norm, k + 1, done, ok

    init = (x0, jnp.asarray(jnp.inf, x0.dtype), 0, done, done)
    x, _, _, _, ok = jax.lax.while_loop(cond, body, init)
    return x, ok


def _implicit_root(params, x0, *, residual, chord, factorise, linearise, max_steps):
    """Solve `residual(x, params) = 0` for `x` from `x0`; returns `(x, converged)`.

    `chord(params)` gives `(precondition, data, ref_scale)`: a cheap approximate
    inverse of `dF/dx` as a function, the data from which `factorise(data)` builds the
    exact simplified-Newton inverse (used only if the cheap iteration fails), and a
    reference scale. `linearise(x, params)` gives the exact `dF/dx` at `x` (a matrix),
    with which `implicit_solve` differentiates the solution: derivatives never depend
    on the starting point `x0` nor on the data-dependent number of iterations.
    """

    def solve(params, x0):
        precondition, data, ref_scale = chord(params)
        x, ok = _newton(
            residual, x0, params, precondition, ref_scale, _CHEAP_ITERATIONS
        )

        def exact_newton(_):
            # `done=ok`: under vmap both branches of the `cond` run for every lane (as
            # a `select`), and the lanes the cheap iteration solved must not iterate
            # again.
            return _newton(
                residual, x0, params, factorise(data), ref_scale, max_steps, done=ok
            )

        # Outside vmap only one branch runs: the factorisation is paid for only when
        # the cheap iteration failed. (Not a loop that runs at most once, which would
        # skip the factorisation under vmap too: XLA hoists the loop-invariant
        # factorisation out of the loop, and every step would pay for it.)
        return jax.lax.cond(ok, lambda _: (x, ok), exact_newton, None)

    return implicit_solve(
        params, x0, solve=solve, residual=residual,
        linear_solve=dense_linear_solve(linearise),
    )


# Iterations of the cheap (Neumann-preconditioned) attempt before factorising.
_CHEAP_ITERATIONS = 12


# ---------------------------------------------------------------------------------
# Integrators.
# ---------------------------------------------------------------------------------


class AbstractIntegrator(eqx.Module):
    """Base class of every tdstar integrator: configuration only, no state."""


class AbstractSymplectic(AbstractIntegrator):
    """A fixed-step symplectic one-step method for `z' = Omega^{-1} dH(z)`.

    Like a diffrax solver, configuration lives in the object and state in the loop:
    `init` gives the state carried from step to step (for example the previous step's
    stage values, to predict the next ones), `step` advances.
    """

    order: eqx.AbstractClassVar[int]

    def init(self, hamiltonian: Hamiltonian, t, z: State, h, args: Args):
        """The state carried between steps (`None` by default)."""
        return None

    @abc.abstractmethod
    def step(
        self, hamiltonian: Hamiltonian, t, z: State, h, args: Args, state,
        integrand=None,
    ) -> tuple[State, Bool[Array, ""], Float[Array, ""], Any]:
        """One step of size `h` from `(t, z)`.

        Returns `(z_next, converged, quadrature, state)`, where `quadrature`
        approximates `int_t^{t+h} integrand(t, z(t)) dt` with the method's own
        quadrature (zero if `integrand` is `None`): the method applied to the system
        augmented by `c' = integrand(t, z)`, so the quadrature has the method's order.
        """


def _gauss_residual(Z, params, *, hamiltonian_static, stages):
    # Stage-increment form (Hairer, Lubich, Wanner, section VIII.6.1):
    #   Z_i = h sum_j a_ij f(t + c_j h, z + Z_j),
    # better conditioned than the K form since Z = O(h).
    A, _, c = _tableau(stages)
    z, t, h, ham_dynamic, args = params
    ham = eqx.combine(ham_dynamic, hamiltonian_static)
    F = jax.vmap(lambda tc, Zi: ham.vector_field(tc, z + Zi, args))(
        t + jnp.asarray(c) * h, Z
    )
    return Z - h * (jnp.asarray(A) @ F)


def _gauss_chord(params, *, hamiltonian_static, stages):
    # The simplified-Newton matrix is M = I - h A (x) J, with J = f'(z) frozen at the
    # step's start. Factorising the (s n) x (s n) matrix costs more on a CPU than the
    # rest of a step for n ~ 10, so the first attempt applies M^{-1} by its Neumann
    # series to second order, P = I + K + K^2 with K = h A (x) J (each iteration then
    # contracts the error by O(|K|^3), for one matrix-vector product); only if that
    # does not converge (|K| too large: few steps, or a stiff region) is M factorised
    # (`_gauss_lu`).
    A, _, _ = _tableau(stages)
    z, t, h, ham_dynamic, args = params
    ham = eqx.combine(ham_dynamic, hamiltonian_static)
    J = jax.jacfwd(ham.vector_field, argnums=1)(t, z, args)
    hA = h * jnp.asarray(A)
    # One (s n) x (s n) matrix, so that each iteration is a single matrix product.
    K = jnp.kron(hA, J)
    P = jnp.eye(K.shape[0]) + K + K @ K

    def precondition(R):
        return (P @ R.reshape(-1)).reshape(R.shape)

    return precondition, (J, hA), jnp.max(jnp.abs(z))


def _gauss_lu(data):
    J, hA = data
    s, n = hA.shape[0], J.shape[0]
    lu = jsl.lu_factor(jnp.eye(s * n) - jnp.kron(hA, J))
    return lambda R: jsl.lu_solve(lu, R.reshape(-1)).reshape(R.shape)


def _gauss_linearise(Z, params, *, hamiltonian_static, stages):
    # dF/dZ at the solution, T -> T - h A @ [J_j T_j]_j, from the s stage Jacobians
    # J_j = f'(z + Z_j) (s n Hessian-vector products, not s^2 n).
    A, _, c = _tableau(stages)
    z, t, h, ham_dynamic, args = params
    ham = eqx.combine(ham_dynamic, hamiltonian_static)
    Js = jax.vmap(jax.jacfwd(ham.vector_field, argnums=1), in_axes=(0, 0, None))(
        t + jnp.asarray(c) * h, z + Z, args
    )
    n = z.size
    blocks = jnp.asarray(A)[:, :, None, None] * Js[None, :, :, :]  # [i, j, a, b]
    return jnp.eye(stages * n) - h * blocks.transpose(0, 2, 1, 3).reshape(
        stages * n, stages * n
    )


def _lagrange_extrapolation(c: np.ndarray) -> np.ndarray:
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


class GaussLegendre(AbstractSymplectic):
    """Gauss-Legendre collocation with `stages` = 1, 2 or 3 (orders 2, 4, 6).

    Symplectic for any Hamiltonian, separable or not, and symmetric (time-reversible).
    `stages=1` is the implicit midpoint rule. The stage equations are solved to
    round-off by simplified Newton iterations (at most `max_newton` of them), started
    from the previous step's collocation polynomial, and differentiated implicitly.

    **Arguments:**

    - `stages`: 1, 2 or 3.
    - `max_newton`: the most Newton iterations per step; a step that does not converge
        returns `RESULTS.stage_solve_failed`.

    **Raises:** `ValueError` for any other number of stages.
    """

    stages: int = eqx.field(static=True, default=3)
    max_newton: int = eqx.field(static=True, default=50)

    def __check_init__(self):
        if (
            isinstance(self.stages, bool)
            or not isinstance(self.stages, (int, np.integer))
            or not 1 <= self.stages <= 6
        ):
            raise ValueError(
                "`stages` must be an int from 1 to 6 (order 2 stages); got "
                f"{self.stages!r}."
            )

    @property
    def order(self) -> int:  # pyright: ignore[reportIncompatibleVariableOverride]
        return 2 * self.stages

    def init(self, hamiltonian, t, z, h, args):
        # The first step starts from Z_i = c_i h f(z) (explicit Euler to each node).
        _, _, c = _tableau(self.stages)
        f0 = hamiltonian.vector_field(t, z, args)
        return h * jnp.asarray(c)[:, None] * f0[None, :]

    def step(self, hamiltonian, t, z, h, args, state, integrand=None):
        A, b, c = _tableau(self.stages)
        ham_dynamic, ham_static = eqx.partition(hamiltonian, eqx.is_array)
        kw = dict(hamiltonian_static=ham_static, stages=self.stages)
        Z, ok = _implicit_root(
            (z, t, h, ham_dynamic, args),
            state,
            residual=ft.partial(_gauss_residual, **kw),
            chord=ft.partial(_gauss_chord, **kw),
            factorise=_gauss_lu,
            linearise=ft.partial(_gauss_linearise, **kw),
            max_steps=self.max_newton,
        )
        # z_next = z + h sum_i b_i f(z + Z_i) = z + sum_i d_i Z_i with d = b^T A^{-1}
        # (exact at the stage solution; saves s evaluations of f per step).
        d = jnp.asarray(np.linalg.solve(A.T, b))
        if integrand is None:
            quad = jnp.zeros((), z.dtype)
        else:
            # Gauss quadrature on the stage values: exactly what the method computes
            # for the augmented component c' = integrand(t, z) (order 2s).
            values = jax.vmap(integrand)(t + jnp.asarray(c) * h, z + Z)
            quad = h * jnp.asarray(b) @ values
        next_guess = jnp.asarray(_lagrange_extrapolation(c)) @ Z
        return z + d @ Z, ok, quad, next_guess


def _euler_residual(Q1, params, *, hamiltonian_static):
    # Symplectic Euler, implicit in the positions Q = (q, y), explicit in the momenta
    # P = (pq, py) (Hairer, Lubich, Wanner, Theorem VI.3.3, the adjoint variant):
    #   Q1 = Q0 + h dH/dP(Q1, P0),   P1 = P0 - h dH/dQ(Q1, P0).
    z, t, h, ham_dynamic, args = params
    ham = eqx.combine(ham_dynamic, hamiltonian_static)
    half = z.size // 2
    f = ham.vector_field(t, jnp.concatenate([Q1, z[half:]]), args)
    return Q1 - z[:half] - h * f[:half]


def _euler_chord(params, *, hamiltonian_static):
    # As for Gauss-Legendre: M = I - h J_QQ, first applied as its Neumann series.
    z, t, h, ham_dynamic, args = params
    ham = eqx.combine(ham_dynamic, hamiltonian_static)
    half = z.size // 2
    hJ = h * jax.jacfwd(ham.vector_field, argnums=1)(t, z, args)[:half, :half]
    P = jnp.eye(half) + hJ + hJ @ hJ

    def precondition(r):
        return P @ r

    return precondition, hJ, jnp.max(jnp.abs(z))


def _euler_lu(hJ):
    lu = jsl.lu_factor(jnp.eye(hJ.shape[0]) - hJ)
    return lambda r: jsl.lu_solve(lu, r)


def _euler_linearise(Q1, params, *, hamiltonian_static):
    residual = ft.partial(_euler_residual, hamiltonian_static=hamiltonian_static)
    return jax.jacfwd(residual)(Q1, params)


class SymplecticEuler(AbstractSymplectic):
    """Symplectic Euler (order 1) for non-separable Hamiltonians.

    Implicit in the positions `(q, y)`, explicit in the momenta `(pq, py)`:
    `Q1 = Q0 + h dH/dP(Q1, P0)`, `P1 = P0 - h dH/dQ(Q1, P0)`. The implicit equation is
    solved to round-off and differentiated implicitly, as for `GaussLegendre`.

    **Arguments:** `max_newton`: the most Newton iterations per step.
    """

    max_newton: int = eqx.field(static=True, default=50)
    order: ClassVar[int] = 1

    def step(self, hamiltonian, t, z, h, args, state, integrand=None):
        ham_dynamic, ham_static = eqx.partition(hamiltonian, eqx.is_array)
        kw = dict(hamiltonian_static=ham_static)
        half = z.size // 2
        guess = z[:half] + h * hamiltonian.vector_field(t, z, args)[:half]
        Q1, ok = _implicit_root(
            (z, t, h, ham_dynamic, args),
            guess,
            residual=ft.partial(_euler_residual, **kw),
            chord=ft.partial(_euler_chord, **kw),
            factorise=_euler_lu,
            linearise=ft.partial(_euler_linearise, **kw),
            max_steps=self.max_newton,
        )
        mixed = jnp.concatenate([Q1, z[half:]])
        f = hamiltonian.vector_field(t, mixed, args)
        # The augmented component is treated like a momentum: explicit, at (Q1, P0).
        quad = jnp.zeros((), z.dtype) if integrand is None else h * integrand(t, mixed)
        return jnp.concatenate([Q1, z[half:] + h * f[half:]]), ok, quad, None

class Adaptive(AbstractIntegrator):
    """Any diffrax solver with a PID step-size controller, through `tdstar.flow`.

    Differentiable in forward mode (`jax.jvp`, `jax.jacfwd`) through
    `diffrax.ForwardMode`. Not symplectic: its flow's Jacobian preserves the
    symplectic form only to the tolerance.

    **Arguments:**

    - `solver`: a diffrax solver, e.g. `diffrax.Tsit5()`, `diffrax.Dopri8()`,
        `diffrax.Kvaerno5()`.
    - `rtol`, `atol`: the controller's tolerances (default `1e-10`, `1e-10`).
    - `pcoeff`, `icoeff`, `dcoeff`: the PID coefficients (default: an integral
        controller, `0, 1, 0`).
    - `max_steps`: the most steps; exceeding it returns `RESULTS.max_steps_reached`.
    - `dt0`: the first step, or `None` to let diffrax choose.
    """

    solver: dfx.AbstractSolver
    rtol: float = 1e-10
    atol: float = 1e-10
    pcoeff: float = 0.0
    icoeff: float = 1.0
    dcoeff: float = 0.0
    max_steps: int = eqx.field(static=True, default=16384)
    dt0: float | None = None

    def __check_init__(self):
        if not isinstance(self.solver, dfx.AbstractSolver):
            raise ValueError(
                "`solver` must be a diffrax solver such as `diffrax.Tsit5()`; got "
                f"{type(self.solver).__name__}."
            )


# ---------------------------------------------------------------------------------
# The entry point.
# ---------------------------------------------------------------------------------


class Trajectory(eqx.Module):
    """What `tdstar.integrate` returns: the states at the requested times, a result.

    **Attributes:**

    - `ts`: the output times (shape `(k,)`; `k = 1` when `t1` was a scalar).
    - `zs`: the states there, shape `(k, 2 (nq + ny))`.
    - `result`: a `tdstar.RESULTS` item, `RESULTS.successful` or what went wrong.
    - `stats`: `{"num_steps": ...}`, the number of steps taken.
    """

    ts: Float[Array, " k"]
    zs: Float[Array, "k n2"]
    result: RESULTS
    stats: dict[str, Int[Array, ""]]

    @property
    def z1(self) -> State:
        """The state at the last output time."""
        return self.zs[-1]


def _fixed_interval(integrator, hamiltonian, z0, t0, t1, steps, args, integrand=None):
    h = (t1 - t0) / steps

    def body(carry, i):
        z, ok, quad, state = carry
        z_next, step_ok, step_quad, state = integrator.step(
            hamiltonian, t0 + i * h, z, h, args, state, integrand
        )
        return (z_next, ok & step_ok, quad + step_quad, state), None

    state = integrator.init(hamiltonian, t0, z0, h, args)
    init = (z0, jnp.asarray(True), jnp.zeros((), z0.dtype), state)
    (z1, ok, quad, _), _ = jax.lax.scan(body, init, jnp.arange(steps))
    return z1, ok, quad


def _integrate_symplectic(integrator, hamiltonian, z0, t0, ts, steps, args):
    starts = jnp.concatenate([t0[None], ts[:-1]])

    def body(carry, interval):
        z, ok = carry
        a, b = interval
        z_next, interval_ok, _ = _fixed_interval(
            integrator, hamiltonian, z, a, b, steps, args
        )
        ok = ok & interval_ok
        return (z_next, ok), (z_next, ok)

    _, (zs, oks) = jax.lax.scan(body, (z0, jnp.asarray(True)), (starts, ts))
    finite = jnp.all(jnp.isfinite(zs))
    result = RESULTS.where(oks[-1], RESULTS.successful, RESULTS.stage_solve_failed)
    result = RESULTS.where(finite, result, RESULTS.nonfinite_state)
    return zs, result, jnp.asarray(steps * ts.shape[0])


def _diffrax_solve(integrator, hamiltonian, z0, t0, ts, steps, args):
    if steps is None:
        controller = dfx.PIDController(
            rtol=integrator.rtol,
            atol=integrator.atol,
            pcoeff=integrator.pcoeff,
            icoeff=integrator.icoeff,
            dcoeff=integrator.dcoeff,
        )
        dt0, max_steps = integrator.dt0, integrator.max_steps
    else:
        # Constant steps (used to measure an explicit method's order, or its drift).
        controller = dfx.ConstantStepSize()
        dt0, max_steps = (ts[-1] - t0) / steps, steps
    sol = dfx.diffeqsolve(
        hamiltonian.term,
        integrator.solver,
        t0,
        ts[-1],
        dt0,
        z0,
        args,
        saveat=dfx.SaveAt(ts=ts),
        stepsize_controller=controller,
        adjoint=dfx.ForwardMode(),
        max_steps=max_steps,
        throw=False,
    )
    return sol.ys, RESULTS.promote(sol.result), sol.stats["num_steps"]


def _integrate_adaptive(integrator, hamiltonian, z0, t0, ts, steps, args):
    if steps is None:
        zs, result, num_steps = _diffrax_solve(
            integrator, hamiltonian, z0, t0, ts, None, args
        )
    else:
        # `steps` constant steps on each output interval, as for the fixed-step
        # integrators.
        starts = jnp.concatenate([t0[None], ts[:-1]])

        def body(carry, interval):
            z, result = carry
            a, b = interval
            zs, interval_result, _ = _diffrax_solve(
                integrator, hamiltonian, z, a, b[None], steps, args
            )
            # Keep the first failure.
            result = RESULTS.where(
                result == RESULTS.successful, interval_result, result
            )
            return (zs[-1], result), zs[-1]

        (_, result), zs = jax.lax.scan(body, (z0, RESULTS.successful), (starts, ts))
        num_steps = jnp.asarray(steps * ts.shape[0])
    finite = jnp.all(jnp.isfinite(zs))
    result = RESULTS.where(
        (result == RESULTS.successful) & ~finite, RESULTS.nonfinite_state, result
    )
    return zs, result, num_steps


def flow_segment(integrator, hamiltonian, z0, t0, t1, steps, args, integrand=None):
    """One interval `[t0, t1]`, for the shooting solver (no checks, no jit, no throw).

    Returns `(z1, result, quadrature)`, with `quadrature` the integral of
    `integrand(t, z)` along the step sequence at the method's own order (zero if
    `integrand` is `None`).
    """
    if isinstance(integrator, AbstractSymplectic):
        z1, ok, quad = _fixed_interval(
            integrator, hamiltonian, z0, t0, t1, steps, args, integrand
        )
        result = RESULTS.where(ok, RESULTS.successful, RESULTS.stage_solve_failed)
    else:
        if integrand is None:
            zs, result, _ = _diffrax_solve(
                integrator, hamiltonian, z0, t0, t1[None], steps, args
            )
            z1, quad = zs[-1], jnp.zeros((), z0.dtype)
        else:
            # The cost rides along as one more component of the ODE, so it is
            # integrated to the same tolerance as the trajectory.
            augmented = _Augmented(hamiltonian, integrand)
            zc0 = jnp.concatenate([z0, jnp.zeros((1,), z0.dtype)])
            zs, result, _ = _diffrax_solve(
                integrator, augmented, zc0, t0, t1[None], steps, args
            )
            z1, quad = zs[-1, :-1], zs[-1, -1]
    finite = jnp.all(jnp.isfinite(z1)) & jnp.isfinite(quad)
    result = RESULTS.where(
        (result == RESULTS.successful) & ~finite, RESULTS.nonfinite_state, result
    )
    return z1, result, quad


class _Augmented(eqx.Module):
    """The vector field augmented by a quadrature component, for diffrax."""

    hamiltonian: Hamiltonian
    integrand: object

    @property
    def term(self):
        def vf(t, zc, args):
            z = zc[:-1]
            zdot = self.hamiltonian.vector_field(t, z, args)
            return jnp.concatenate([zdot, jnp.atleast_1d(self.integrand(t, z))])

        return dfx.ODETerm(vf)


@eqx.filter_jit
def _integrate(hamiltonian, z0, t0, ts, args, integrator, steps):
    if isinstance(integrator, AbstractSymplectic):
        zs, result, num_steps = _integrate_symplectic(
            integrator, hamiltonian, z0, t0, ts, steps, args
        )
    else:
        zs, result, num_steps = _integrate_adaptive(
            integrator, hamiltonian, z0, t0, ts, steps, args
        )
    return Trajectory(ts=ts, zs=zs, result=result, stats={"num_steps": num_steps})


def check_flow_inputs(hamiltonian, z0, t0, t1, integrator, steps, where="tdstar.flow"):
    check_x64(where)
    if not isinstance(hamiltonian, Hamiltonian):
        raise ValueError(
            "`hamiltonian` must be a `tdstar.Hamiltonian`; got "
            f"{type(hamiltonian).__name__}. Wrap your function: "
            "`tdstar.Hamiltonian(H, nq, ny)`."
        )
    z0 = check_float("z0", z0)
    if z0.shape != (hamiltonian.size,):
        raise ValueError(
            f"`z0` must have shape ({hamiltonian.size},) = 2 (nq + ny) with "
            f"nq={hamiltonian.nq}, ny={hamiltonian.ny}; got shape {z0.shape}."
        )
    t0 = check_float("t0", jnp.asarray(t0, dtype=float))
    t1 = jnp.asarray(t1, dtype=float)
    if t0.shape != ():
        raise ValueError(f"`t0` must be a scalar; got shape {t0.shape}.")
    if t1.ndim > 1 or t1.size == 0:
        raise ValueError(
            "`t1` must be a scalar or a non-empty 1-D array of output times; got "
            f"shape {t1.shape}."
        )
    integrator, steps = check_integrator(integrator, steps)
    return z0, t0, t1, integrator, steps


def check_integrator(integrator, steps, default_steps=None):
    """The one rule for `integrator` and `steps`, in every entry point.

    A bare diffrax solver means `tdstar.Adaptive(solver)`. For a fixed-step
    integrator `steps` is the number of uniform steps per interval (`None` takes
    `default_steps`, and without a default is an error). For `Adaptive`, `None`
    adapts the steps to its tolerances and an int `N` means `N` constant steps per
    interval with that solver (no adaptation): a documented meaning, never dropped.

    Returns `(integrator, steps)`.

    **Raises:** `ValueError` for anything that is not an integrator, a fixed-step
    integrator without steps, or `steps` that is not a positive int or None.
    """
    if isinstance(integrator, dfx.AbstractSolver):
        integrator = Adaptive(integrator)
    if not isinstance(integrator, AbstractIntegrator):
        raise ValueError(
            "`integrator` must be a tdstar integrator (`tdstar.GaussLegendre(stages)`, "
            "`tdstar.SymplecticEuler()`, `tdstar.Adaptive(diffrax_solver)`) or a "
            f"diffrax solver; got {type(integrator).__name__}."
        )
    steps = check_int("steps", steps, optional=True)
    if isinstance(integrator, AbstractSymplectic) and steps is None:
        if default_steps is None:
            raise ValueError(
                f"`{type(integrator).__name__}` is a fixed-step integrator: pass "
                "`steps=N`, the number of steps per output interval, or use an "
                "adaptive integrator such as `tdstar.Adaptive(diffrax.Dopri8())`."
            )
        steps = default_steps
    return integrator, steps


def integrate(
    hamiltonian: Hamiltonian,
    z0: State,
    t0,
    t1,
    args: Args = None,
    *,
    integrator: AbstractIntegrator | dfx.AbstractSolver = GaussLegendre(3),
    steps: int | None = None,
    throw: bool = True,
) -> Trajectory:
    """Integrate Hamilton's equations on T*D; return a `Trajectory` with a result code.

    The same as `tdstar.flow`, but returning the states together with the result and
    statistics, so that a failure can be handled (`throw=False`) instead of raised.
    Under `jax.vmap` with `throw=False`, a failing element gets its own result code and
    does not affect the others.

    **Arguments:** as `tdstar.flow`, and

    - `throw`: if `True` (default), raise a runtime error when the integration fails;
        if `False`, return the `Trajectory` with its `result` set.

    **Returns:** a `tdstar.Trajectory`.

    **Raises:** as `tdstar.flow`.
    """
    z0, t0, t1, integrator, steps = check_flow_inputs(
        hamiltonian, z0, t0, t1, integrator, steps
    )
    ts = jnp.atleast_1d(t1)
    traj = _integrate(
        hamiltonian, z0, t0, ts, traced_args(args), integrator, steps
    )
    if throw:
        traj = traj.result.error_if(traj, traj.result != RESULTS.successful)
    return traj


def flow(
    hamiltonian: Hamiltonian,
    z0: State,
    t0,
    t1,
    args: Args = None,
    *,
    integrator: AbstractIntegrator | dfx.AbstractSolver = GaussLegendre(3),
    steps: int | None = None,
) -> State | Float[Array, "k n2"]:
    """The flow of Hamilton's equations on T*D: the state `z(t1)` from `z(t0) = z0`.

    **Arguments:**

    - `hamiltonian`: a `tdstar.Hamiltonian`.
    - `z0`: the initial state `(q, y, pq, py)`, shape `(2 (nq + ny),)`.
    - `t0`: the initial time.
    - `t1`: the final time; or a 1-D array of increasing output times (all `>= t0`), in
        which case the states at each of them are returned, stacked.
    - `args`: passed to `H`; traced (Python floats inside are made arrays), so a new
        value does not recompile.
    - `integrator`: `tdstar.GaussLegendre(stages)` (default 3 stages, order 6),
        `tdstar.SymplecticEuler()`, or `tdstar.Adaptive(diffrax_solver, rtol, atol)`;
        a bare diffrax solver means `tdstar.Adaptive(solver)` with its defaults.
    - `steps`: for fixed-step integrators (required), the number of uniform steps per
        output interval (`[t0, t1]`, or each `[t1[k-1], t1[k]]`). For an adaptive
        integrator, `None` (adaptive steps) or a number of constant steps per interval.

    **Returns:** `z(t1)`, shape `(2 (nq + ny),)`; or, for array `t1`, shape
    `(len(t1), 2 (nq + ny))`. Differentiable in forward mode (`jax.jacfwd`): for the
    symplectic integrators this is the exact derivative of the discrete flow map.

    **Raises:**

    - `ValueError` at trace time for a wrong `z0` shape or dtype, a fixed-step
        integrator without `steps`, a `t1` of the wrong rank, or an `H` that does not
        return a real scalar.
    - A runtime error (`equinox.EquinoxRuntimeError`) if the integration fails: a stage
        solve that does not converge, a non-finite state, or too many adaptive steps.
        Use `tdstar.integrate(..., throw=False)` to get the result code instead.
    """
    traj = integrate(
        hamiltonian, z0, t0, t1, args, integrator=integrator, steps=steps, throw=True
    )
    return traj.zs[-1] if jnp.ndim(t1) == 0 else traj.zs

