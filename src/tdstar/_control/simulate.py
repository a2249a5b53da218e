"""Closed-loop simulation: a problem's controlled system under any controller.

The fully actuated controlled equations of the problem's mechanics (paper, section
3; `NonholonomicSystem.controlled_equations`), `qdot = rho(q) y`, `ydot = f(q, y,
u)`, or a kinematic system's `qdot = basis(q) u` (`KinematicSystem.velocity`, no
`y`), with `u = controller(t, q, y)`, integrated by diffrax with adaptive steps to
tight tolerances: the state is the physical one, `(q, y)`, not the Hamiltonian's.
"""

from collections.abc import Callable
from typing import Any

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._core.checks import check_float, check_int, check_x64, is_traced, traced_args
from .._core.results import IntegrationError, result_code, RESULTS
from .._core.tracing import persistent_jit
from .._model.kinematic import KinematicSystem
from .._model.nonholonomic import NonholonomicSystem
from .._model.problem import OptimalControlProblem


class ClosedLoop(eqx.Module):
    """What `tdstar.simulate` returns: the controlled trajectory at the times asked.

    **Attributes:**

    - `ts`: the times, shape `(k,)`.
    - `q`, `y`: the configuration and the velocities there, shapes `(k, nq)` and
        `(k, ny)`.
    - `u`: the controller's output there, `controller(t, q, y)`, shape `(k, nu)`
        (`nu = ny` for a mechanical system; `y` has no components, shape `(k, 0)`,
        for a kinematic one).
    - `result`: a `tdstar.RESULTS` item, diffrax's verdict.
    - `num_steps`: the accepted steps the integration took.
    """

    ts: Float[Array, " k"]
    q: Float[Array, "k nq"]
    y: Float[Array, "k ny"]
    u: Float[Array, "k nu"]
    result: RESULTS
    num_steps: Array


def _mechanics(problem):
    """`(system, controls, nu)` of a problem or a bare system: `controls` the
    convention of a mechanical one (forces for a bare system), `None` for a
    kinematic one."""
    system = (problem.system if isinstance(problem, OptimalControlProblem)
              else problem)
    if isinstance(system, KinematicSystem):
        return system, None, system.nu
    if isinstance(system, NonholonomicSystem):
        controls = (problem.controls if isinstance(problem, OptimalControlProblem)
                    else "force")
        return system, controls, system.ny
    raise ValueError(
        "`problem` must be a `tdstar.OptimalControlProblem`, a "
        "`tdstar.NonholonomicSystem` or a `tdstar.KinematicSystem` (their "
        f"mechanics); got {type(problem).__name__}."
    )


@persistent_jit
def _simulate(system, controls, t0, t1, x0, controller, args, ts, solver, rtol,
              atol, max_steps):
    nq = system.nq

    def field(t, x, args):
        q, y = x[:nq], x[nq:]
        u = jnp.asarray(controller(t, q, y), x.dtype)
        if controls is None:  # kinematic: the controls are the velocities
            return system.velocity(q, u, args)
        qdot, ydot = system.controlled_equations(q, y, u, args, controls=controls)
        return jnp.concatenate([qdot, ydot])

    sol = dfx.diffeqsolve(
        dfx.ODETerm(field), solver, t0, t1, None, x0, args,
        saveat=dfx.SaveAt(ts=ts),
        stepsize_controller=dfx.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps, throw=False,
    )
    xs = sol.ys
    us = jax.vmap(lambda t, x: jnp.asarray(controller(t, x[:nq], x[nq:]), x.dtype))(
        ts, xs)
    return ClosedLoop(ts=ts, q=xs[:, :nq], y=xs[:, nq:], u=us,
                      result=RESULTS.promote(sol.result),
                      num_steps=sol.stats["num_steps"])


def simulate(
    problem: OptimalControlProblem | NonholonomicSystem,
    t0,
    t1,
    q0,
    y0,
    controller: Callable,
    args: Any = None,
    ts=None,
    *,
    solver: dfx.AbstractAdaptiveSolver | None = None,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int = 16384,
    throw: bool = True,
) -> ClosedLoop:
    """Integrate the controlled system of `problem` under `controller`.

    The state `(q, y)` follows the fully actuated controlled equations of the
    problem's mechanics, `qdot = rho(q) y` and `ydot` from
    `NonholonomicSystem.controlled_equations` with the problem's convention for the
    controls (forces or accelerations), or for a kinematic system `qdot = basis(q)
    u` (`y` empty), with `u = controller(t, q, y)` at every stage of every step:
    a closed loop with a perfect, continuous measurement. diffrax with adaptive
    steps (Tsit5, PID control of the error).

    **Arguments:**

    - `problem`: a `tdstar.OptimalControlProblem` (its system and its `controls`
        convention), a `tdstar.NonholonomicSystem` (controls as forces) or a
        `tdstar.KinematicSystem`.
    - `t0`, `t1`: the interval, `t0 < t1`.
    - `q0`, `y0`: the state at `t0`, shapes `(nq,)` and `(ny,)` (`y0` `None` or
        empty for a kinematic system).
    - `controller`: `controller(t, q, y) -> u` of shape `(nu,)`, traceable by JAX:
        a `tdstar.Feedback`, `fb.control` wrapped as `lambda t, q, y:
        fb.control(t)` (the open loop), or any function.
    - `args`: the system's parameters (as given to the problem's mechanics).
    - `ts`: the output times, a non-decreasing 1-D array in `[t0, t1]`; default
        `t1` alone.
    - `solver`: a diffrax adaptive solver (default `diffrax.Tsit5()`: with the
        feedback's gains, which grow towards a fixed end, the closed loop is stiff
        there and the step count is set by stability, not accuracy; on the sleigh
        Tsit5 took 3214 steps where Dopri8 took 10681, to the same final state).
    - `rtol`, `atol`: the step controller's tolerances (default `1e-10`).
    - `max_steps`: the most steps.
    - `throw`: raise `tdstar.IntegrationError` if the integration fails
        (default); `False` returns the result in `result`.

    **Returns:** a `tdstar.ClosedLoop` with `ts`, `q`, `y`, `u` (and `result`,
    `num_steps`).

    **Raises:** `ValueError` for a `problem` without mechanics, malformed times or
    states, a `controller` that is not callable or whose output is not of shape
    `(nu,)`, float32; `tdstar.IntegrationError` for a failed integration with
    `throw=True` (outside `jax.jit`).
    """
    check_x64("tdstar.simulate")
    system, controls, nu = _mechanics(problem)
    if not callable(controller):
        raise ValueError("`controller` must be callable: `controller(t, q, y) -> u`.")
    t0 = check_float("t0", t0)
    t1 = check_float("t1", t1)
    if t0.ndim or t1.ndim:
        raise ValueError(f"`t0` and `t1` must be scalars; got shapes {t0.shape}, "
                         f"{t1.shape}.")
    if y0 is None and controls is None:
        y0 = np.zeros((0,))
    q0, y0 = check_float("q0", q0), check_float("y0", y0)
    if q0.shape != (system.nq,) or y0.shape != (system.ny,):
        raise ValueError(
            f"`q0` and `y0` must have shapes ({system.nq},) and ({system.ny},); got "
            f"{q0.shape} and {y0.shape}.")
    concrete = not is_traced((t0, t1))
    if concrete and not float(t0) < float(t1):
        raise ValueError(f"`t1` must be after `t0`; got t0 = {float(t0)}, "
                         f"t1 = {float(t1)}.")
    ts = t1[None] if ts is None else check_float("ts", ts)
    if ts.ndim != 1 or ts.size == 0:
        raise ValueError(f"`ts` must be a non-empty 1-D array; got shape {ts.shape}.")
    if concrete and not is_traced(ts):
        ts_np = np.asarray(ts)
        if (np.any(np.diff(ts_np) < 0) or ts_np[0] < float(t0)
                or ts_np[-1] > float(t1) or not np.all(np.isfinite(ts_np))):
            raise ValueError(
                f"`ts` must be finite, non-decreasing and in [t0, t1] = "
                f"[{float(t0)}, {float(t1)}]; got values from {ts_np.min()} to "
                f"{ts_np.max()}.")
    check_int("max_steps", max_steps)
    args = traced_args(args)
    out = jax.eval_shape(lambda: controller(t0, q0, y0))
    if getattr(out, "shape", None) != (nu,):
        raise ValueError(
            f"`controller(t, q, y)` must return the {nu} controls, shape "
            f"({nu},); got {getattr(out, 'shape', type(out).__name__)}.")
    solver = dfx.Tsit5() if solver is None else solver
    x0 = jnp.concatenate([q0, y0])
    out = _simulate(system, controls, t0, t1, x0, controller, args, ts, solver,
                    rtol, atol, max_steps)
    if throw and not is_traced(out.ts):
        code = jax.device_get(result_code(out.result))
        if int(code) != int(np.asarray(result_code(RESULTS.successful))):
            raise IntegrationError(
                f"`tdstar.simulate` failed: {RESULTS[out.result]} (a controller "
                "whose gain grows without bound, or a blow-up; try `max_steps`, "
                "looser `rtol`/`atol` or a stiff `solver`).")
    return out
