"""The integration entry points `flow` and `integrate`, over any tdstar integrator.

The integrators themselves live in `tdstar._integrators` (one file each over a shared
interface, `AbstractIntegrator.segment` / `.states`):

- fixed-step symplectic integrators for general (non-separable) Hamiltonians:
  Gauss-Legendre collocation (order `2 stages`) and symplectic Euler (order 1), over
  one implicit stage solver whose solutions are differentiated *implicitly*, so that
  `jax.jacfwd` through `flow` is the exact derivative of the discrete flow map,
  independent of how many iterations the primal solve happened to take. That is what
  makes the discrete map's Jacobian symplectic to round-off, and the shooting
  Jacobian exact.
- adaptive integrators: any `diffrax` solver with a PID step-size controller, via
  `tdstar.Adaptive`, differentiated in forward mode (`diffrax.ForwardMode`).

The paper (section 6) names symplectic Runge-Kutta and collocation methods as the
natural integrators for its Hamiltonian formulation; these are they.
"""

import diffrax as dfx
import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._core.checks import (
    check_float,
    check_int,
    check_x64,
    throw_if_failed,
    traced_args,
)
from .._core.custom_types import Args, State
from .._core.results import IntegrationError, RESULTS
from .._core.tracing import persistent_jit
from .._model.hamiltonian import Hamiltonian
from .adaptive import Adaptive
from .base import AbstractFixedStep, AbstractIntegrator
from .gauss_legendre import GaussLegendre
from .implicit import AbstractSymplectic
from .runge_kutta import RungeKutta
from .symplectic_euler import SymplecticEuler


__all__ = [
    "AbstractFixedStep", "AbstractIntegrator", "AbstractSymplectic", "Adaptive",
    "GaussLegendre", "RungeKutta", "SymplecticEuler",
]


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


@persistent_jit
def _integrate(hamiltonian, z0, t0, ts, args, integrator, steps):
    zs, result, num_steps = integrator.states(hamiltonian, z0, t0, ts, args, steps)
    # A non-finite start is the cause of whatever failed after it (an implicit
    # integrator's stage solve fails first, which read as a step too large).
    result = RESULTS.where(jnp.all(jnp.isfinite(z0)), result, RESULTS.nonfinite_state)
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
            "`tdstar.SymplecticEuler()`, `tdstar.RungeKutta(diffrax_solver)`, "
            "`tdstar.Adaptive(diffrax_solver)`) or a "
            f"diffrax solver; got {type(integrator).__name__}."
        )
    steps = check_int("steps", steps, optional=True)
    if isinstance(integrator, AbstractFixedStep) and steps is None:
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
        traj = throw_if_failed(
            traj, traj.result, traj.result != RESULTS.successful,
            lambda: IntegrationError(
                f"tdstar.integrate failed: {RESULTS[traj.result]}\n"
                "Pass `throw=False` to get the Trajectory with its `result` instead."
            ),
        )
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
    - `tdstar.IntegrationError` if the integration fails (a stage solve that does not
        converge, a non-finite state, too many adaptive steps); inside a user's
        `jax.jit`, equinox's runtime error with the same message. Use
        `tdstar.integrate(..., throw=False)` to get the result code instead.
    """
    traj = integrate(
        hamiltonian, z0, t0, t1, args, integrator=integrator, steps=steps, throw=True
    )
    return traj.zs[-1] if jnp.ndim(t1) == 0 else traj.zs

