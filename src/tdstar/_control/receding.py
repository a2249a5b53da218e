"""Receding horizon: the problem re-solved from the measured state every `dt`.

A shrinking-horizon loop (receding horizon with the end fixed): at `t_k = t0 + k dt`
the boundary-value problem is solved again on `[t_k, t1]` from the state measured
there, warm-started from the previous plan, and the new plan's controls `u*(t)` are
applied until the next measurement. Every re-solve has the same shapes (the same
segments and steps on a shorter interval): its start and its times are traced data,
so one compiled program serves them all.

Two entry points share that program:

- `RecedingHorizon.resolve(t, q, y, plan)`: one jitted re-solve from a measured
    state, for a loop around a real plant (the measurement and the actuation are
    the caller's);
- `tdstar.receding_horizon(mpc, plan, ...)`: the whole simulated closed loop, plant
    steps and re-solves, in one compiled program (`lax.scan` over the re-solve
    periods).

The warm re-solve is lean on purpose: no direct seed, no Python between re-solves,
no cost-error pass, and a fast configuration by default (the explicit DOP853 of
`tdstar.RungeKutta` on 4 segments of 8 steps, with `tdstar.ContinuationNewton`'s
chord iterations: one Jacobian, then residuals). Measured on the sleigh
(BENCHMARKS.md, bench_feedback): the plans' initial costates within 9e-11
(relative) of a 512-step Gauss-Legendre solve's from the same states; 1.45 ms per
warm re-solve (median; 0.90 ms at best) on two loaded cores, where a warm
`tdstar.solve` took 29.8 ms, and 0.5 ms unloaded.

Towards a fixed end the re-solved problem becomes ill conditioned: on a horizon `h`
the costates grow like a power of `1 / h` and a sideways error of a nonholonomic
system needs manoeuvres far from the previous plan (on the sleigh, warm from the
previous plan, 1 chord correction on the horizon 0.1, 8 on 0.05, 16 on 0.031, where
the residual reached round-off and the corrections never met their tolerance; a
GL3 Newton loop from states further off did not converge on 0.05). So no re-solve
runs on a horizon under `min_horizon`: the last plan's neighbouring-extremal feedback
(`tdstar.feedback`, computed in the same program) runs over the last stretch.
"""

import copy
import functools as ft
import math
import weakref
from collections.abc import Callable
from typing import Any

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .._bvp.bvp import BVP, node_times, replace_field
from .._bvp.solution import Solution
from .._core.checks import check_float, check_int, check_x64, traced_args
from .._core.results import first_failure_among, RESULTS
from .._integrators.integrate import AbstractIntegrator, check_integrator, RungeKutta
from .._model.problem import OptimalControlProblem
from .._shooting.conjugate import grid_spacing
from .._shooting.continuation_newton import ContinuationNewton
from .._shooting.shooting import (
    final_pass,
    first_cause,
    horizon_result,
    Shooting,
    shooting_residual,
)
from .feedback import _end_directions, _fields_grid, Feedback
from .simulate import _mechanics


class RecedingHorizon(eqx.Module):
    """A shrinking-horizon controller's configuration: the problem, the re-solve
    period, and the lean warm re-solve used for every re-solve.

    **Arguments:**

    - `bvp`: a `tdstar.BVP` built from a `tdstar.OptimalControlProblem` (its
        mechanics are the plant's), with `tdstar.Fixed` ends at a fixed `t1`; its
        start fixes the whole state (it is replaced by the measured one at every
        re-solve); its `t0` and `t1` bound the loop. No `bc`, no `FreeTime`, no
        state constraints.
    - `dt`: the re-solve period, `0 < dt <= t1 - t0 - min_horizon`.
    - `min_horizon`: no re-solve on a horizon `t1 - t` under this (default `2 dt`):
        the last plan's feedback runs from the last re-solve to `t1`.
    - `final`: what runs after the last re-solve: `"feedback"` (default, the last
        plan's neighbouring-extremal feedback, `tdstar.feedback`; unbounded
        controls only) or `"plan"` (its open-loop controls).
    - `hold`: the final feedback's hold before `t1` (`tdstar.feedback`'s); default
        `1e-3 (t1 - t0)`.
    - `segments`, `integrator`, `steps`: the re-solve's discretisation (default 4
        segments of 8 `tdstar.RungeKutta()` steps).
    - `root_finder`: an optimistix root finder (default
        `tdstar.ContinuationNewton(rtol=1e-10, atol=1e-10)`).
    - `max_steps`: the most root-finder iterations per re-solve (default 16).

    **Methods:** `resolve(t, q, y, plan, args=None)`: one warm re-solve, jitted.

    **Raises:** `ValueError` naming the argument for a `bvp` of another kind, a
    `dt` or `min_horizon` out of range, an unknown `final`, or `"feedback"` with
    control bounds.
    """

    bvp: BVP
    dt: float = eqx.field(static=True)
    min_horizon: float = eqx.field(static=True)
    final: str = eqx.field(static=True)
    hold: float = eqx.field(static=True)
    segments: int = eqx.field(static=True)
    integrator: AbstractIntegrator = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    root_finder: Any
    max_steps: int = eqx.field(static=True)

    def __init__(self, bvp, dt, *, min_horizon=None, final="feedback", hold=None,
                 segments=4, integrator=RungeKutta(), steps=8, root_finder=None,
                 max_steps=16):
        check_x64("tdstar.RecedingHorizon")
        _check_bvp(bvp)
        t0, t1 = float(np.asarray(bvp.t0)), float(np.asarray(bvp.t1))
        dt = _positive("dt", dt)
        min_horizon = 2 * dt if min_horizon is None else _positive(
            "min_horizon", min_horizon)
        if dt > t1 - t0 - min_horizon + 1e-12 * (t1 - t0):
            raise ValueError(
                f"`dt` must be at most t1 - t0 - min_horizon = "
                f"{t1 - t0 - min_horizon:g} (one re-solve after the start); got "
                f"dt = {dt:g}, min_horizon = {min_horizon:g}.")
        if final not in ("feedback", "plan"):
            raise ValueError(f"`final` must be 'feedback' or 'plan'; got {final!r}.")
        if final == "feedback" and bvp.problem.bounds is not None:
            raise ValueError(
                "`final='feedback'` needs unbounded controls (`tdstar.feedback`); "
                "`bvp`'s problem has `bounds`: use `final='plan'`.")
        hold = 1e-3 * (t1 - t0) if hold is None else _positive("hold", hold)
        if not hold < min_horizon:
            raise ValueError(f"`hold` must be under `min_horizon` = {min_horizon:g}; "
                             f"got {hold:g}.")
        self.integrator, self.steps = check_integrator(integrator, steps, 8)
        if self.steps is None:
            raise ValueError("`steps` must be an int: an adaptive re-solve has no "
                             "fixed cost (give `steps` with `tdstar.Adaptive`).")
        self.bvp, self.dt, self.min_horizon = bvp, dt, min_horizon
        self.final, self.hold = final, hold
        self.segments = check_int("segments", segments)
        self.root_finder = (ContinuationNewton(rtol=1e-10, atol=1e-10)
                            if root_finder is None else root_finder)
        self.max_steps = check_int("max_steps", max_steps)

    @property
    def resolve_times(self) -> np.ndarray:
        """The re-solve times `t0 + k dt` with a horizon of at least
        `min_horizon` (to 1e-9 of the interval)."""
        t0, t1 = float(np.asarray(self.bvp.t0)), float(np.asarray(self.bvp.t1))
        m = math.floor((t1 - t0 - self.min_horizon) / self.dt + 1e-9) + 1
        return t0 + self.dt * np.arange(m)

    def resolve(self, t, q, y, plan: Solution, args=None) -> Solution:
        """One warm re-solve on `[t, t1]` from the measured state `(q, y)`.

        **Arguments:**

        - `t`: the measurement's time, a scalar (traced: a new time does not
            recompile).
        - `q`, `y`: the measured state, shapes `(nq,)` and `(ny,)`.
        - `plan`: the previous plan (a `tdstar.Solution` on any grid covering `t`,
            with this configuration's segments to reuse the program): evaluated on
            the new node times as the warm start.
        - `args`: the problem's parameters.

        **Returns:** a `tdstar.Solution` on `[t, t1]` with this configuration's
        segments, integrator and steps (its `cost_error` is `None`); `converged`
        says whether it may be used, and its `ts`, `zs` are the guess's nodes
        otherwise (a re-solve that runs out of `max_steps` with its residual
        under 1e-10, at round-off, counts as converged). Jitted: compiled once
        per configuration and plan shape (a plan with another node count, such
        as `tdstar.solve`'s 8-segment Solution, compiles it once more).

        **Raises:** `ValueError` for malformed times or states (at trace time).
        """
        nq, ny = self.bvp.hamiltonian.nq, self.bvp.hamiltonian.ny
        t, q, y = check_float("t", t), check_float("q", q), check_float("y", y)
        if t.shape != () or q.shape != (nq,) or y.shape != (ny,):
            raise ValueError(f"`t`, `q`, `y` must have shapes (), ({nq},), ({ny},); "
                             f"got {t.shape}, {q.shape}, {y.shape}.")
        if (not isinstance(plan, Solution) or jnp.ndim(plan.zs) != 2
                or plan.zs.shape[1] != 2 * (nq + ny)):
            raise ValueError(f"`plan` must be one `tdstar.Solution` of states of "
                             f"size {2 * (nq + ny)} (`bvp`'s).")
        args = traced_args(args)
        # (A `jax.jit` of arrays, this configuration closed over: `eqx.filter_jit`
        # of the whole Module would flatten the BVP and its Hamiltonian on every
        # call, ~0.3 ms on the sleigh, as much as the re-solve itself.)
        fn, template = _compiled(self)
        out = fn(t, q, y, plan.ts, plan.zs, args)
        # The Solution as a copy of a template with its arrays set: its
        # `__init__` (field checks) cost ~0.08 ms a call on the sleigh.
        sol = copy.copy(template)
        for name, value in zip(_OUTPUTS + ("args",), out + (args,)):
            object.__setattr__(sol, name, value)
        return sol


def _positive(name, value) -> float:
    value = float(np.asarray(check_float(name, value)))
    if not (value > 0 and np.isfinite(value)):
        raise ValueError(f"`{name}` must be positive and finite; got {value}.")
    return value


def _check_bvp(bvp):
    if not isinstance(bvp, BVP):
        raise ValueError(f"`bvp` must be a `tdstar.BVP`; got {type(bvp).__name__}.")
    if not isinstance(bvp.problem, OptimalControlProblem):
        raise ValueError("`bvp` must be built from a `tdstar.OptimalControlProblem` "
                         "(its mechanics are the plant's).")
    if bvp.free_time or bvp.bc is not None or bvp.start is None or bvp.end is None:
        raise ValueError("`bvp` must have `tdstar.Fixed` ends at a fixed `t1` (no "
                         "`FreeTime`, no `bc`).")
    if bvp.start.free_q or bvp.start.free_y or bvp.start.q is None or (
            bvp.hamiltonian.ny and bvp.start.y is None):
        raise ValueError("`bvp.start` must fix the whole state: each re-solve starts "
                         "from the measured one.")
    if getattr(bvp.problem, "constraints", None) is not None:
        raise ValueError("`bvp`'s problem has state `constraints`: not supported.")


def _with_start(bvp: BVP, t, x) -> BVP:
    """`bvp` on `[t, t1]` from the state `x` (traced), without rebuilding it."""
    nq = bvp.hamiltonian.nq
    start = replace_field(replace_field(bvp.start, "q", x[:nq]), "y", x[nq:])
    return replace_field(replace_field(bvp, "t0", t), "start", start)


def _on_plan(integrator, ham, steps, plan_ts, plan_zs, ts, args):
    """The plan's states at the times `ts`, each flowed from the node on its left
    (as `Solution.evaluate`)."""
    k = jnp.clip(jnp.searchsorted(plan_ts, ts, side="right") - 1, 0,
                 plan_ts.shape[0] - 2)

    def one(k, t):
        z, _, _ = integrator.segment(ham, plan_zs[k], plan_ts[k], t, args, steps)
        return z

    return jax.vmap(one)(k, ts)


def _resolve_traced(mpc: RecedingHorizon, t, x, plan_ts, plan_zs, args):
    """The re-solve on `[t, t1]` from the state `x`, warm from the plan `(plan_ts,
    plan_zs)`, as a Solution (traced; `cost_error` not estimated)."""
    bvp = _with_start(mpc.bvp, t, x)
    shooting = Shooting(bvp, mpc.integrator, mpc.steps, mpc.segments)
    ts = node_times(bvp, mpc.segments)
    guess = _on_plan(mpc.integrator, bvp.hamiltonian, mpc.steps, plan_ts, plan_zs,
                     ts, args)
    u0 = shooting.unknowns(guess[:-1])
    root = _root_find(shooting, mpc.root_finder, u0, args, mpc.max_steps)
    u = jnp.where(jnp.all(jnp.isfinite(root.value)), root.value, u0)
    R, cost, ends, flows = final_pass(shooting, u, args)
    residual = jnp.max(jnp.abs(R))
    # A chord iteration at the round-off floor whose corrections stay above its
    # tolerance (on the sleigh's horizon 0.03 the costates are large: residual
    # 3.6e-15 after 16 corrections, none under 1e-10 relative) has converged as
    # far as it can: accepted by its residual.
    root_result = RESULTS.promote(root.result)
    stalled = ((root_result == RESULTS.nonlinear_max_steps_reached)
               & (residual <= ROUND_OFF_RESIDUAL))
    root_result = RESULTS.where(stalled, RESULTS.successful, root_result)
    result = horizon_result(shooting, u, first_cause(flows, root_result))
    converged = result == RESULTS.successful
    nodes = jnp.concatenate([shooting.nodes(u), ends[-1:]])
    return Solution(
        converged=converged, result=result, iterations=root.stats["num_steps"],
        residual=residual, cost=cost, ts=ts,
        zs=jnp.where(converged, nodes, guess), hamiltonian=bvp.hamiltonian,
        args=args, integrator=mpc.integrator, steps=mpc.steps)


# The shooting residual (max norm) under which a re-solve that ran out of
# root-finder steps is accepted (`_resolve_traced`).
ROUND_OFF_RESIDUAL = 1e-10


def _root_find(shooting, root_finder, u0, args, max_steps):
    return optx.root_find(lambda u, a: shooting_residual(u, a, shooting),
                          root_finder, u0, args, max_steps=max_steps, throw=False)


_OUTPUTS = ("converged", "result", "iterations", "residual", "cost", "ts", "zs")


def _resolve_arrays(mpc, t, q, y, plan_ts, plan_zs, args):
    sol = _resolve_traced(mpc, t, jnp.concatenate([q, y]), plan_ts, plan_zs, args)
    return tuple(getattr(sol, name) for name in _OUTPUTS)


# One compiled re-solve per configuration object, dropped with it, and the
# template of the Solutions it returns.
_COMPILED: dict[int, tuple[Callable, Solution]] = {}


def _compiled(mpc: RecedingHorizon) -> tuple[Callable, Solution]:
    key = id(mpc)
    entry = _COMPILED.get(key)
    if entry is None:
        zero = jnp.zeros(())
        template = Solution(
            converged=jnp.asarray(False), result=RESULTS.successful,
            iterations=jnp.asarray(0), residual=zero, cost=zero, ts=zero, zs=zero,
            hamiltonian=mpc.bvp.hamiltonian, integrator=mpc.integrator,
            steps=mpc.steps)
        entry = (jax.jit(ft.partial(_resolve_arrays, mpc)), template)
        _COMPILED[key] = entry
        weakref.finalize(mpc, _COMPILED.pop, key, None)
    return entry


class RecedingRun(eqx.Module):
    """What `tdstar.receding_horizon` returns: the closed loop and its re-solves.

    **Attributes:**

    - `ts`, `q`, `y`, `u`: the plant's trajectory and the controller's output
        (without the disturbance) at the output times, as `tdstar.ClosedLoop`'s:
        `points` per re-solve period and `points + 1` over the last stretch (its
        end `t1` included).
    - `cost`: the running cost `C(q, y, u)` of the controller's output along the
        plant's trajectory, integrated with it over `[t0, t1]`.
    - `resolve_ts`: the re-solve times, shape `(m,)`.
    - `converged`, `iterations`, `residual`: each re-solve's (a re-solve that did
        not converge leaves the previous plan running).
    - `plans`: the re-solves' node states, shape `(m, segments + 1, 2 n)` (on the
        node times `t_k + s (t1 - t_k)`); `plan_costs` their predicted costs.
    - `result`: the plant's integrations, a `tdstar.RESULTS` item (the first
        failure).
    """

    ts: Float[Array, " k"]
    q: Float[Array, "k nq"]
    y: Float[Array, "k ny"]
    u: Float[Array, "k nu"]
    cost: Float[Array, ""]
    resolve_ts: Float[Array, " m"]
    converged: Bool[Array, " m"]
    iterations: Int[Array, " m"]
    residual: Float[Array, " m"]
    plans: Float[Array, "m N1 n2"]
    plan_costs: Float[Array, " m"]
    result: RESULTS


def receding_horizon(
    mpc: RecedingHorizon,
    plan: Solution,
    args: Any = None,
    *,
    q0=None,
    y0=None,
    disturbance: Callable | Any = None,
    plant_args: Any = None,
    points: int = 16,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    max_steps: int = 16384,
) -> RecedingRun:
    """The shrinking-horizon closed loop of `mpc`, simulated in one compiled program.

    At each of `mpc.resolve_times`, `t_k = t0 + k dt` (those with `t1 - t_k >=
    min_horizon`), the problem is re-solved on `[t_k, t1]` from the plant's state
    (`mpc.resolve`, warm from the previous plan; the first from `plan`), and the
    plan's controls `u*(t)` drive the plant until the next; after the last
    re-solve, the last plan's neighbouring-extremal feedback (`mpc.final =
    "feedback"`, `tdstar.feedback` of that plan without its conjugate-time check)
    or its open loop (`"plan"`) runs to `t1`. A re-solve that does not converge
    keeps the previous plan. The plant is the problem's controlled system
    (`tdstar.simulate`'s equations), with `disturbance(t, q, y)` added to the
    controls, integrated by diffrax (Tsit5, adaptive); the plans' own extremals
    are integrated with it (exact flows of Hamilton's equations), so a plan's
    controls cost no re-integration. The loop is a `lax.scan` over the re-solve
    periods: compiled once for `mpc`'s shapes, a new start, disturbance value or
    `args` reuses it.

    **Arguments:**

    - `mpc`: a `tdstar.RecedingHorizon`.
    - `plan`: the first plan, a `tdstar.Solution` of `mpc.bvp` (any grid).
    - `args`: the problem's parameters (the model's).
    - `q0`, `y0`: the plant's start (default: `mpc.bvp`'s).
    - `disturbance`: added to the controls the plant receives: `None` (default),
        an array of shape `(nu,)` (a constant force), or `disturbance(t, q, y) ->
        (nu,)`, traceable.
    - `plant_args`: the plant's parameters (default `args`): a model error.
    - `points`: output times per re-solve period.
    - `rtol`, `atol`, `max_steps`: the plant's integration (as `tdstar.simulate`).

    **Returns:** a `tdstar.RecedingRun`.

    **Raises:** `ValueError` naming the argument for a `mpc` that is not a
    `tdstar.RecedingHorizon`, a `plan` that is not one converged Solution of
    `mpc.bvp`'s sizes, malformed `q0`, `y0`, a `disturbance` of another shape, a
    non-positive `points`.
    """
    check_x64("tdstar.receding_horizon")
    if not isinstance(mpc, RecedingHorizon):
        raise ValueError(f"`mpc` must be a `tdstar.RecedingHorizon`; got "
                         f"{type(mpc).__name__}.")
    bvp = mpc.bvp
    nq, ny = bvp.hamiltonian.nq, bvp.hamiltonian.ny
    if (not isinstance(plan, Solution) or jnp.ndim(plan.zs) != 2
            or plan.zs.shape[1] != 2 * bvp.n):
        raise ValueError(f"`plan` must be one `tdstar.Solution` of states of size "
                         f"{2 * bvp.n} (`mpc.bvp`'s).")
    if not bool(np.asarray(plan.converged)):
        raise ValueError(f"`plan` did not converge: {RESULTS[plan.result]}")
    start = bvp.start._values(nq, ny)
    q0 = start[:nq] if q0 is None else check_float("q0", q0)
    y0 = start[nq:] if y0 is None else check_float("y0", y0)
    if np.shape(q0) != (nq,) or np.shape(y0) != (ny,):
        raise ValueError(f"`q0` and `y0` must have shapes ({nq},) and ({ny},); got "
                         f"{np.shape(q0)} and {np.shape(y0)}.")
    system, controls, nu = _mechanics(bvp.problem)
    if disturbance is None:
        disturbance = jnp.zeros(nu)
    if not callable(disturbance):
        disturbance = check_float("disturbance", disturbance)
        if disturbance.shape != (nu,):
            raise ValueError(f"`disturbance` must have shape ({nu},); got "
                             f"{disturbance.shape}.")
        d = disturbance
        disturbance = _Constant(d)
    out = jax.eval_shape(disturbance, jnp.zeros(()), jnp.zeros(nq), jnp.zeros(ny))
    if getattr(out, "shape", None) != (nu,):
        raise ValueError(f"`disturbance(t, q, y)` must return shape ({nu},); got "
                         f"{getattr(out, 'shape', type(out).__name__)}.")
    points = check_int("points", points)
    check_int("max_steps", max_steps)
    args = traced_args(args)
    plant_args = args if plant_args is None else traced_args(plant_args)
    x0 = jnp.concatenate([jnp.asarray(q0, float), jnp.asarray(y0, float)])
    # The first plan on this configuration's grid, by its own (jitted) evaluation:
    # every later plan has these shapes, and its integrator stays out of the loop.
    plan_ts = node_times(bvp, mpc.segments)
    plan_zs = plan.states(plan_ts)
    return _loop(mpc, system, controls, x0, plan_ts, plan_zs, args, plant_args,
                 disturbance, jnp.asarray(mpc.resolve_times), points, rtol, atol,
                 max_steps)


class _Constant(eqx.Module):
    d: Array

    def __call__(self, t, q, y):
        return self.d


def _plant_field(system, controls, nq, args):
    """`(q, y), u -> (qdot, ydot)` of the controlled system."""

    def f(x, u):
        q, y = x[:nq], x[nq:]
        if controls is None:  # kinematic: the controls are the velocities
            return system.velocity(q, u, args)
        qdot, ydot = system.controlled_equations(q, y, u, args, controls=controls)
        return jnp.concatenate([qdot, ydot])

    return f


@eqx.filter_jit
def _loop(mpc, system, controls, x0, plan_ts, plan_zs, args, plant_args,
          disturbance, resolve_ts, points, rtol, atol, max_steps):
    bvp = mpc.bvp
    ham, problem = bvp.hamiltonian, bvp.problem
    nq, n = ham.nq, bvp.n
    t1 = bvp.t1
    plant = _plant_field(system, controls, nq, plant_args)
    solver = dfx.Tsit5()
    stepsize = dfx.PIDController(rtol=rtol, atol=atol)

    def integrate(field, y0, a, b, ts):
        sol = dfx.diffeqsolve(dfx.ODETerm(field), solver, a, b, None, y0, None,
                              saveat=dfx.SaveAt(ts=ts), stepsize_controller=stepsize,
                              max_steps=max_steps, throw=False)
        return sol.ys, RESULTS.promote(sol.result)

    # A period under a plan's open loop: the plant `x`, the plan's extremal `z`
    # (Hamilton's equations, the model's args) and the running cost `c`.
    def open_field(t, s, _):
        x, z = s[:n], s[n:3 * n]
        u = ham.optimal_controls(z, args)
        ux = plant(x, u + disturbance(t, x[:nq], x[nq:]))
        return jnp.concatenate([ux, ham.vector_field(t, z, args),
                                problem.C(x[:nq], x[nq:], u, args)[None]])

    feedback_last = mpc.final == "feedback"
    last = resolve_ts.shape[0] - 1

    def period(carry, k):
        x, z, c, ts_p, zs_p = carry
        t_k = resolve_ts[k]
        new = _resolve_traced(mpc, t_k, x, ts_p, zs_p, args)
        z = jnp.where(new.converged, new.zs[0], z)
        ts_p = jnp.where(new.converged, new.ts, ts_p)
        zs_p = jnp.where(new.converged, new.zs, zs_p)
        # The plan's open loop to the next re-solve, or after the last one to t1
        # (`final="plan"`); with `final="feedback"` that stretch is integrated
        # after the loop (one branch of one program, not a second copy of it).
        b = jnp.where(k == last, t1, t_k + mpc.dt)
        ts = t_k + (b - t_k) * jnp.arange(points + 1) / points
        s0 = jnp.concatenate([x, z, c[None]])

        def run():
            return integrate(open_field, s0, t_k, b, ts)

        def skip():
            return jnp.broadcast_to(s0, (points + 1, s0.shape[0])), RESULTS.successful

        if feedback_last:
            ys, result = jax.lax.cond(k == last, skip, run)
        else:
            ys, result = run()
        us = jax.vmap(lambda s: ham.optimal_controls(s[n:3 * n], args))(ys)
        end = ys[-1]
        return ((end[:n], end[n:3 * n], end[-1], ts_p, zs_p),
                (ts, ys[:, :n], us, result, new.converged, new.iterations,
                 new.residual, new.zs, new.cost))

    carry = (x0, plan_zs[0], jnp.zeros((), x0.dtype), plan_ts, plan_zs)
    (x, _, c, ts_p, zs_p), outs = jax.lax.scan(period, carry,
                                               jnp.arange(last + 1))
    p_ts, p_x, p_u, p_result, conv, iters, res, plans, costs = outs
    # Each period's output times without its end (the next period's start).
    ts = p_ts[:, :-1].reshape(-1)
    xs = p_x[:, :-1].reshape(-1, n)
    us = p_u[:, :-1].reshape(-1, p_u.shape[-1])
    if feedback_last:
        # The last plan's feedback from the last re-solve to t1.
        t_m = resolve_ts[last]
        fb = _feedback_of(mpc, ts_p, zs_p, args)

        def final_field(t, s, _):
            x = s[:n]
            u = fb(t, x[:nq], x[nq:])
            ux = plant(x, u + disturbance(t, x[:nq], x[nq:]))
            return jnp.concatenate([ux, problem.C(x[:nq], x[nq:], u, args)[None]])

        f_ts = t_m + (t1 - t_m) * jnp.arange(points + 1) / points
        ys, result = integrate(final_field, jnp.concatenate([x, c[None]]), t_m, t1,
                               f_ts)
        f_us = jax.vmap(lambda t, s: fb(t, s[:nq], s[nq:n]))(f_ts, ys)
        ts = jnp.concatenate([ts[:-points], f_ts])
        xs = jnp.concatenate([xs[:-points], ys[:, :n]])
        us = jnp.concatenate([us[:-points], f_us])
        cost = ys[-1, -1]
    else:
        # The last period ran to t1: its end is the loop's.
        ts = jnp.concatenate([ts, t1[None]])
        xs = jnp.concatenate([xs, x[None]])
        us = jnp.concatenate([us, p_u[-1, -1:]])
        cost, result = c, RESULTS.successful
    first = first_failure_among(p_result)
    first = RESULTS.where(first == RESULTS.successful, result, first)
    return RecedingRun(
        ts=ts, q=xs[:, :nq], y=xs[:, nq:], u=us, cost=cost,
        resolve_ts=resolve_ts, converged=conv, iterations=iters, residual=res,
        plans=plans, plan_costs=costs, result=first,
    )


def _feedback_of(mpc: RecedingHorizon, ts, zs, args) -> Feedback:
    """`tdstar.feedback` of the plan `(ts, zs)`, traced: the same fields (the end's
    flowed backwards on the plan's steps), without the host's conjugate-time check
    (`valid_from = t`: on the short last stretch none was met on the sleigh; the
    gain would be NaN or huge at one)."""
    ham = mpc.bvp.hamiltonian
    sol = Solution(converged=jnp.asarray(True), result=RESULTS.successful,
                   iterations=jnp.asarray(0), residual=jnp.zeros(()),
                   cost=jnp.zeros(()), ts=ts, zs=zs, hamiltonian=ham, args=args,
                   integrator=mpc.integrator, steps=mpc.steps)
    per_segment, sub_steps = grid_spacing(mpc.steps)
    E_end = jnp.asarray(_end_directions(mpc.bvp, ham.nq, ham.ny))
    grid_ts, grid_zs, Y, _ = _fields_grid(sol, args, E_end, per_segment, sub_steps)
    return Feedback(ts=grid_ts, zs=grid_zs, fields=Y, hamiltonian=ham, args=args,
                    hold=jnp.asarray(mpc.hold, float), valid_from=grid_ts[0],
                    loop_gain=jnp.asarray(1.0, float), integrator=mpc.integrator,
                    sub_steps=sub_steps)
