"""Multi-arc shooting: the exact extremal of a bounded-control problem, once its
structure (the sequence of arcs) is known.

The barrier homotopy (`tdstar._bounds`) gives, for each `epsilon > 0`, a smooth
extremal; its limit is the bounded problem's, but at any `epsilon` it is an
approximation, and the fixed-step integrators lose their order at a switch. As
HamPath does, `multi_arc` takes the structure read off such a solution (on each arc,
each control at `u_max`, at `u_min`, or interior) and solves the exact problem:
Hamilton's equations of the arc's own Hamiltonian (the control fixed at its bound,
or the unconstrained maximiser for an interior control) on each arc, the state and
costate continuous at the junctions, and the junction times unknowns fixed by the
switching conditions `sigma_c = 0` for the control `c` that changes there, taken on
the side of the junction where `c` is at a bound (on an interior arc `sigma_c`
vanishes identically: `junction_side`). Each arc is smooth, so the integrator keeps
its order: the switching times come out to round-off.

Unknowns: the `n` shooting unknowns at `t0` (as `tdstar.solve`), the full state at
each of the `K - 1` junctions, and the `K` durations of the arcs. Conditions:
continuity at the junctions, one switching condition per junction, the end
conditions, and `sum of durations = t1 - t0` for a fixed horizon, or the maximum
principle's `H = 0` at the end for a free one (`tdstar.FreeTime`).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .._bvp.bvp import BVP, embed_start, end_cost, end_residual, start_unknowns
from .._bvp.solution import AlongArcs, Solution
from .._core.checks import (
    check_instance,
    check_int,
    check_x64,
    throw_if_failed,
    traced_args,
)
from .._core.custom_types import Args
from .._core.results import RESULTS, ShootingError
from .._core.round_off import stop_at_round_off
from .._core.tracing import persistent_jit
from .._integrators.integrate import AbstractIntegrator, check_integrator, GaussLegendre
from .._model.bounds import check_bounds_at
from .._model.hamiltonian import Hamiltonian
from .._model.problem import cost_is_affine, OptimalControlProblem
from .shooting import first_cause, flows_result


# The fraction of the box's width within which a control of the guess counts as at
# its bound, when the structure is read off a barrier solution.
_AT_BOUND = 1e-3
_GRID = 4001
# A run of vanishing switching function longer than this fraction of the horizon is
# a singular arc, not a crossing.
_SINGULAR = 0.02


def _arc_controls(problem: OptimalControlProblem, pattern, q, y, py, args,
                  interior: bool):
    """The controls on an arc: each at its bound (`+1` max, `-1` min) or interior
    (`0`: the unconstrained maximiser of a cost quadratic in `u`). `pattern` may be
    traced (one entry per control); `interior` says (statically) whether any arc has
    an interior control, so that the maximiser is computed only then."""
    u_min, u_max = problem.control_bounds(args)
    _, GD, _ = problem.system._drift(q, y, args)
    w = problem._w(GD, py)
    # Interior controls: the unconstrained maximiser, each component's own for a
    # separable cost (the clip route's, unclipped).
    free = (problem._quadratic_controls(q, y, w, args) if interior
            else jnp.zeros_like(w))
    return jnp.where(pattern > 0, u_max, jnp.where(pattern < 0, u_min, free))


class _ArcH(eqx.Module):
    """The pre-Hamiltonian `py.ydot(u) + pq.qdot - C(q, y, u)` at the controls of an
    arc's pattern, which rides in `args = (args, pattern)`: one Hamiltonian for every
    arc, so that the arcs share one compiled flow. The pattern selects the controls
    elementwise (no `lax.switch` over the arcs' kinds, whose every branch each
    derivative of the flow would trace and run)."""

    problem: OptimalControlProblem
    interior: bool = eqx.field(static=True)

    def __call__(self, q, y, pq, py, args_pattern):
        args, pattern = args_pattern
        u = _arc_controls(self.problem, pattern, q, y, py, args, self.interior)
        return self.problem.pre_hamiltonian(q, y, pq, py, u, args)


class _ArcControls(eqx.Module):
    problem: OptimalControlProblem
    interior: bool = eqx.field(static=True)

    def __call__(self, q, y, pq, py, args_pattern):
        args, pattern = args_pattern
        return _arc_controls(self.problem, pattern, q, y, py, args, self.interior)


def _arc_hamiltonian(problem, structure) -> Hamiltonian:
    interior = any(0 in arc for arc in structure)
    return Hamiltonian(_ArcH(problem, interior), nq=problem.nq, ny=problem.ny,
                       optimal_controls_fn=_ArcControls(problem, interior))


class Arcs(AlongArcs):
    """The result of `tdstar.multi_arc`: an extremal made of arcs.

    **Fields:**

    - `converged`, `result`, `iterations`, `residual`, `cost`: as for
        `tdstar.Solution` (`cost` integrates the cost without any barrier, plus the
        terminal cost).
    - `t0`, `t1`: the ends (`t1` solved for a free final time).
    - `switching_times`: the `K - 1` junctions, in increasing order.
    - `structure`: for each of the `K` arcs, one entry per control: `+1` at `u_max`,
        `-1` at `u_min`, `0` interior.
    - `arcs`: one `tdstar.Solution` per arc, with the arc's own Hamiltonian.

    **Methods:** `evaluate(t)`, `states(t)`, `controls(t)` along the whole extremal,
    as for `tdstar.Solution`.
    """

    converged: Bool[Array, ""]
    result: RESULTS
    iterations: Int[Array, ""]
    residual: Float[Array, ""]
    cost: Float[Array, ""]
    t0: Float[Array, ""]
    t1: Float[Array, ""]
    switching_times: Float[Array, " K1"]
    arcs: tuple[Solution, ...]
    structure: tuple[tuple[int, ...], ...] = eqx.field(static=True)

    @property
    def _breaks(self):
        return self.switching_times


def _runs(mask):
    """The `[a, b)` index ranges where a boolean array is True."""
    edges = np.diff(np.r_[0, mask.astype(int), 0])
    return zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0])


def structure_of(problem: OptimalControlProblem, sol: Solution, args=None,
                 *, grid: int = _GRID) -> tuple[tuple[tuple[int, ...], ...], Array]:
    """Read the arcs off a solution of the bounded (typically barrier) problem.

    On a grid of `grid` times, each control is classified at `u_max` (`+1`), at
    `u_min` (`-1`) or interior (`0`): for a cost without a quadratic part in `u`, by
    the sign of the switching function (such a problem is bang-bang off singular
    arcs, and where it stays below 1e-3 of its largest value for longer than 2% of
    the horizon the arc is singular, class `0`); otherwise by whether it lies within
    `1e-3` of the box's width of a bound.
    Runs of equal classes are the arcs.

    **Returns:** `(structure, junctions)`, the junction times estimated as the
    midpoints between the grid points where the class changes.
    """
    args = sol.args if args is None else args
    ts = np.linspace(float(sol.ts[0]), float(sol.ts[-1]), grid)
    if problem.quadratic and cost_is_affine(problem, args):
        sigma = np.asarray(sol.switching(ts))
        cls = np.where(sigma >= 0, 1, -1)
        # A singular arc: sigma vanishes on an interval, not at a crossing. Where
        # |sigma| stays below 1e-3 of its largest value for longer than 2% of the
        # horizon, the control is neither bang: class 0 (multi_arc refuses it).
        small = np.abs(sigma) <= _AT_BOUND * np.max(np.abs(sigma), axis=0)
        for c in range(cls.shape[1]):
            for a, b in _runs(small[:, c]):
                if b - a > _SINGULAR * grid:
                    cls[a:b, c] = 0
    else:
        u = np.asarray(sol.controls(ts))
        u_min, u_max = (np.asarray(b) for b in problem.control_bounds(args))
        width = np.where(np.isfinite(u_max - u_min), u_max - u_min, 1.0)
        cls = np.where(u_max - u <= _AT_BOUND * width, 1,
                       np.where(u - u_min <= _AT_BOUND * width, -1, 0))
    change = np.nonzero(np.any(cls[1:] != cls[:-1], axis=1))[0]
    structure = tuple(tuple(int(c) for c in cls[i]) for i in np.r_[0, change + 1])
    junctions = 0.5 * (ts[change] + ts[change + 1])
    return structure, jnp.asarray(junctions)


def multi_arc(
    bvp: BVP,
    guess: Solution,
    args: Args = None,
    *,
    structure=None,
    integrator: AbstractIntegrator = GaussLegendre(3),
    steps: int = 16,
    root_finder=None,
    max_steps: int = 64,
    throw: bool = True,
) -> Arcs:
    """The exact extremal of a bounded-control problem by multi-arc shooting.

    **Arguments:**

    - `bvp`: a `tdstar.BVP` built from a `tdstar.OptimalControlProblem` with
        `bounds`, with `start` and `end` given (no `bc`); its `t1` fixed or a
        `tdstar.FreeTime`.
    - `guess`: a `tdstar.Solution` of the same problem (typically the last point of
        a barrier homotopy, `tdstar.sweep` in `args["epsilon"]`), from which the
        structure (unless given), the junction times and the initial states and
        costates are taken.
    - `args`: as for `tdstar.solve` (default: the guess's `args`). The arcs'
        Hamiltonians do not use `args["epsilon"]`.
    - `structure`: optional, the arcs: a sequence of `K` arcs, each a sequence of
        one entry per control, `+1` (at `u_max`), `-1` (at `u_min`) or `0`
        (interior, for a cost quadratic in `u` with a diagonal Hessian). Default:
        read off `guess` (`tdstar.structure_of`). Consecutive arcs must differ in
        exactly one control.
    - `integrator`, `steps`: the fixed-step integrator and its steps per arc.
    - `root_finder`: default `optimistix.Newton(rtol=1e-10, atol=1e-10)`.
    - `max_steps`, `throw`: as for `tdstar.solve`.

    **Returns:** a `tdstar.Arcs`. Its `result` is `arc_order_lost` only for a solve
    that matched every condition with an arc of non-positive duration; a solve that
    failed otherwise (a singular Jacobian, non-finite numbers) reports that cause.

    **Raises:** `ValueError` for a BVP not built from a bounded problem, a guess
    that is not a `tdstar.Solution`, a malformed structure, or `bounds(args)` with
    `u_min >= u_max` at these `args`;
    `tdstar.ShootingError` with `throw=True` when the solve fails.
    """
    check_x64("tdstar.multi_arc")
    check_instance("bvp", bvp, BVP, "tdstar.BVP")
    problem = bvp.problem
    if problem is None or problem.bounds is None:
        raise ValueError(
            "`tdstar.multi_arc` needs a BVP built from a "
            "`tdstar.OptimalControlProblem` with `bounds`."
        )
    if problem.ny == 0:
        raise ValueError(
            "`tdstar.multi_arc` takes mechanical problems only; for a kinematic one "
            "(`tdstar.KinematicSystem`) solve with `tdstar.solve` (`saturation="
            "'clip'` or `'barrier'`)."
        )
    if bvp.start is None or bvp.end is None or bvp.bc is not None:
        raise ValueError("`tdstar.multi_arc` needs `start` and `end`, and no `bc`.")
    if not problem.quadratic:
        raise ValueError(
            "`tdstar.multi_arc` needs a cost declared `quadratic=True` (a cost "
            "without u, as minimum time's C = 1, counts): the controls of an "
            "interior arc are then the unconstrained maximiser in closed form."
        )
    check_instance("guess", guess, Solution, "tdstar.Solution")
    integrator, steps = check_integrator(integrator, steps, 16)
    steps = check_int("steps", steps)
    max_steps = check_int("max_steps", max_steps)
    args = traced_args(guess.args if args is None else args)
    check_bounds_at(problem, args)
    found, junctions = structure_of(problem, guess, args)
    if structure is None:
        structure = found
    else:
        structure = _check_structure(structure, problem.ny)
        if len(structure) != len(found):
            raise ValueError(
                f"`structure` has {len(structure)} arcs but the guess shows "
                f"{len(found)} ({found}): give a guess with that structure."
            )
    if cost_is_affine(problem, args) and any(0 in arc for arc in structure):
        k = next(k for k, arc in enumerate(structure) if 0 in arc)
        raise ValueError(
            f"The structure has a singular arc (arc {k}, {structure[k]}: a control "
            "whose switching function vanishes on an interval, neither bang): "
            "`tdstar.multi_arc` handles bang and bound/interior arcs, not singular "
            "ones. The homotopy's solution is then the answer at its `epsilon`."
        )
    for k in range(len(structure) - 1):
        if sum(a != b for a, b in zip(structure[k], structure[k + 1])) != 1:
            raise ValueError(
                f"Arcs {k} and {k + 1} of `structure` ({structure[k]} -> "
                f"{structure[k + 1]}) must differ in exactly one control: one "
                "switching condition fixes one junction time."
            )
    t0 = bvp.t0
    t1 = guess.ts[-1]
    taus = jnp.concatenate([jnp.atleast_1d(t0), junctions, jnp.atleast_1d(t1)])
    z_nodes = guess.states(taus[:-1])
    if root_finder is None:
        root_finder = optx.Newton(rtol=1e-10, atol=1e-10)
    return _multi_arc_solve(bvp, structure, integrator, steps, z_nodes, taus, args,
                            root_finder, max_steps, throw)


def _check_structure(structure, ny):
    try:
        structure = tuple(tuple(int(c) for c in arc) for arc in structure)
    except TypeError as e:
        raise ValueError(
            "`structure` must be a sequence of arcs, each a sequence of +1, -1 or 0 "
            f"per control; got {structure!r}."
        ) from e
    for arc in structure:
        if len(arc) != ny or any(c not in (-1, 0, 1) for c in arc):
            raise ValueError(
                f"Each arc of `structure` must have {ny} entries in (+1, -1, 0); got "
                f"{arc}."
            )
    return structure


def junction_side(before, after) -> tuple[int, int]:
    """The control `c` that changes at a junction between arcs of patterns `before`
    and `after`, and the side (`0`: the arc before, `1`: the arc after) on whose
    controls its switching condition `sigma_c = 0` is taken.

    On an interior arc the control is the unconstrained maximiser, at which
    `sigma_c = w_c - dC/du_c` vanishes identically: a condition taken there is
    `0 = 0`, a zero row of the shooting Jacobian that fixes no junction time. On a
    bounded arc `sigma_c` (at the bound) is the multiplier of the box, which
    crosses zero where the unconstrained maximiser reaches the bound: that is the
    junction's condition. So it is taken on the bounded side, the arc before for a
    bound-to-interior junction or a switch between bounds (where, for a cost affine
    in `u`, `sigma` does not depend on `u` and either side gives the same), the arc
    after for an interior-to-bound one.
    """
    c = int(np.nonzero(np.asarray(before) != np.asarray(after))[0][0])
    return c, int(before[c] == 0)


class _MultiArc(eqx.Module):
    """The multi-arc shooting residual for one structure (a pytree: a new `args` or
    new boundary values reuse the compiled solve)."""

    bvp: BVP
    structure: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    integrator: AbstractIntegrator = eqx.field(static=True)
    steps: int = eqx.field(static=True)

    @property
    def K(self) -> int:
        return len(self.structure)

    def ham(self) -> Hamiltonian:
        return _arc_hamiltonian(self.bvp.problem, self.structure)

    def patterns(self):
        """Each arc's pattern, `(K, ny)`: the controls' `+1`, `-1` or `0`."""
        return jnp.array(self.structure, dtype=float)

    def unpack(self, x):
        n, K = self.bvp.n, self.K
        first = embed_start(self.bvp, x[:n])
        rest = x[n:n + 2 * n * (K - 1)].reshape(K - 1, 2 * n)
        return jnp.concatenate([first[None], rest]), x[n + 2 * n * (K - 1):]

    def pack(self, z_nodes, durations):
        return jnp.concatenate([start_unknowns(self.bvp, z_nodes[0]),
                                z_nodes[1:].reshape(-1), durations])

    def flows(self, x, args, integrand=False):
        """Every arc flowed over its duration, in one `lax.map` (one compiled flow)."""
        nodes, durations = self.unpack(x)
        ham = self.ham()

        def one(z, duration, pattern):
            a = (args, pattern)
            cost = (lambda t, z_: ham.lagrangian(z_, a)) if integrand else None
            return self.integrator.segment(ham, z, 0.0, duration, a, self.steps, cost)

        ends, results, costs = jax.lax.map(lambda c: one(*c),
                                           (nodes, durations, self.patterns()))
        return nodes, durations, ends, results, jnp.sum(costs)

    def residual(self, x, args):
        nodes, durations, ends, _, _ = self.flows(x, args)
        return self.residual_of_flows(nodes, durations, ends, args)

    def residual_of_flows(self, nodes, durations, ends, args):
        """The residual from the arcs' flows (`flows`' first three outputs)."""
        bvp, problem, structure = self.bvp, self.bvp.problem, self.structure
        ham = self.ham()
        parts = [(ends[:-1] - nodes[1:]).reshape(-1)]
        for k in range(self.K - 1):
            # The switching condition of the one control that changes here, taken
            # at the junction with the controls of the side on which that control is
            # at a bound (`junction_side`).
            c, side = junction_side(structure[k], structure[k + 1])
            pattern = structure[k + side]
            q, y, _, py = ham.split(ends[k])
            u = _arc_controls(problem, np.asarray(pattern), q, y, py, args,
                              0 in pattern)
            parts.append(problem.switching_at(q, y, py, u, args)[c][None])
        parts.append(end_residual(bvp, ends[-1], args))
        if bvp.free_time:
            parts.append(ham(ends[-1], (args, self.patterns()[-1]))[None])
        else:
            parts.append((jnp.sum(durations) - (bvp.t1 - bvp.t0))[None])
        return jnp.concatenate(parts)


def arcs_result(result: RESULTS, durations) -> RESULTS:
    """`result`, or `arc_order_lost` where the solve succeeded (finite durations
    that match every condition) but some arc's duration is not positive. A failed
    solve keeps its own code: its durations may be NaN, which says nothing about
    the order of the junctions."""
    lost = (result == RESULTS.successful) & jnp.any(durations <= 0)
    return RESULTS.where(lost, RESULTS.arc_order_lost, result)


@persistent_jit
def _compiled(shooting: _MultiArc, x0, args, root_finder, max_steps):
    root = optx.root_find(shooting.residual, stop_at_round_off(root_finder), x0,
                          args, max_steps=max_steps, throw=False)
    x = root.value
    nodes, durations, ends, results, cost = shooting.flows(x, args, integrand=True)
    # With the terminal cost, as `tdstar.solve`'s cost has it (the end conditions
    # already hold its transversality, `end_residual`).
    cost = cost + end_cost(shooting.bvp, ends[-1], args)
    # From the same flows (the integrand changes no state): one copy of the arcs'
    # flows in the program instead of two.
    R = shooting.residual_of_flows(nodes, durations, ends, args)
    res = jnp.max(jnp.abs(R))
    # The codes as `tdstar.solve` reports them, then the arcs' own failure.
    result = first_cause(flows_result(results, R, cost),
                         RESULTS.promote(root.result))
    result = arcs_result(result, durations)
    return nodes, durations, ends, cost, res, result, root.stats["num_steps"]


def _multi_arc_solve(bvp, structure, integrator, steps, z_nodes, taus, args,
                     root_finder, max_steps, throw):
    shooting = _MultiArc(bvp, structure, integrator, steps)
    x0 = shooting.pack(z_nodes, jnp.diff(taus))
    nodes, durations, ends, cost, res, result, iterations = _compiled(
        shooting, x0, args, root_finder, max_steps
    )
    taus = bvp.t0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum(durations)])
    converged = result == RESULTS.successful
    ham = shooting.ham()
    arcs = tuple(
        Solution(
            converged=converged, result=result, iterations=iterations, residual=res,
            cost=cost, ts=taus[k:k + 2], zs=jnp.stack([nodes[k], ends[k]]),
            hamiltonian=ham, args=(args, pattern), integrator=integrator,
            steps=steps,
        )
        for k, pattern in enumerate(shooting.patterns())
    )
    out = Arcs(converged=converged, result=result, iterations=iterations,
               residual=res, cost=cost, t0=taus[0], t1=taus[-1],
               switching_times=taus[1:-1], arcs=arcs, structure=structure)
    if throw:
        out = throw_if_failed(
            out, out.result, ~out.converged,
            lambda: ShootingError(
                f"tdstar.multi_arc failed: {RESULTS[out.result]}\nResidual reached: "
                f"{float(out.residual):.3e} after {int(out.iterations)} iterations. "
                "What to try: a guess closer to the bounded problem (a smaller "
                "`epsilon` of the homotopy), more `steps`, or another `structure`."
            ),
        )
    return out
