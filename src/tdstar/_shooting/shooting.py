"""Boundary-value problems on D by multiple-shooting Newton.

An optimal trajectory of a regular nonholonomic optimal control problem is a solution
of Hamilton's equations on T*D with the state `(q, y)` prescribed on D at both ends
(paper, sections 3 and 4); the costates `(pq, py)` are unknown. `solve` finds them by
multiple shooting: the interval is cut into `segments` pieces, the unknowns are the
costates at `t0` and the full states at the interior nodes, and Newton's method
(optimistix) drives the continuity and boundary residuals to zero. The Jacobian is
exact: forward-mode autodiff through the integrator, one `2n x 2n` block per segment,
vmapped over segments, assembled into the block-bidiagonal shooting matrix.

With a free final time (`tdstar.FreeTime`) the horizon `T` is one more unknown, last
in the vector, and `H(z(t1)) = 0` one more condition, last in the residual. The nodes
sit at `t0 + s_k T`: for an autonomous `H` the flow of `H` over `[t0 + s_k T,
t0 + s_{k+1} T]` is the flow of `T H` over `[s_k, s_{k+1}]` in the rescaled time
(exactly so for the discrete flows too, whose steps scale with `T`), and the
Jacobian's column for `T` is the exact derivative of every segment's discrete flow
map with respect to its end times, one more tangent in the same forward pass.
"""


import dataclasses
import functools as ft

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import optimistix as optx

from .._bvp.bvp import (
    BVP,
    check_bc_count,
    check_mechanics_at_ends,
    embed_start,
    end_cost,
    end_residual,
    fixed_horizon,
    node_times,
    replace_field,
    start_unknowns,
    with_horizon,
)
from .._bvp.guess import guess_horizon, guess_nodes, prepare_guess
from .._bvp.solution import Solution
from .._core.checks import (
    check_instance,
    check_int,
    check_x64,
    is_traced,
    throw_if_failed,
    traced_args,
)
from .._core.custom_types import Args
from .._core.implicit import known_only_if
from .._core.results import first_failure_among, RESULTS, ShootingError
from .._core.round_off import stop_at_round_off
from .._core.tracing import (
    block_jacobian,
    bound_whole,
    jvp_nonzero,
    persistent_jit,
    traced_once,
)
from .._integrators.integrate import AbstractIntegrator, check_integrator, GaussLegendre
from .._model.bounds import check_bounds_at
from .advice import advice
from .block_linear import block_adjoint, block_layout, with_block_solver
from .bounded import bounds_result
from .conjugate import (
    _start_directions,
    check_second_order_bvp,
    conjugate_verdict,
    grid_spacing,
    jacobi_analysis,
    nothing_to_search,
)
from .cost_error import check_rtol, cost_error, refined_steps
from .defaults import default_integrator, default_root_finder


# ---------------------------------------------------------------------------------
# The shooting residual, with its exact block Jacobian.
# ---------------------------------------------------------------------------------


class Shooting(eqx.Module):
    """Everything the residual needs that is fixed during one solve.

    The unknowns `u` are the start's unknowns (or its full state, with `bc`), the
    interior node states and, for a free final time, the horizon `T` last.
    """

    bvp: BVP
    integrator: AbstractIntegrator = eqx.field(static=True)
    steps: int | None = eqx.field(static=True)
    segments: int = eqx.field(static=True)

    @property
    def free_time(self) -> bool:
        return self.bvp.free_time

    def horizon(self, u):
        """`T = t1 - t0`: the last unknown for a free final time, else fixed."""
        return u[-1] if self.free_time else self.bvp.t1 - self.bvp.t0

    def node_times(self, u):
        """The node times for the unknowns `u` (which give `T` when it is free)."""
        return node_times(self.bvp, self.segments, self.horizon(u))

    def fractions(self):
        """The nodes' fractions `s_k = k / segments` of the interval."""
        return jnp.arange(self.segments + 1) / self.segments

    def with_horizon(self, horizon) -> "Shooting":
        """The same, starting a free final time's solve from `horizon`."""
        return eqx.tree_at(lambda s: s.bvp, self, with_horizon(self.bvp, horizon))

    def nodes(self, u):
        """The states at the `segments` left nodes from the unknowns `u`."""
        n2 = 2 * self.bvp.n
        if self.free_time:
            u = u[:-1]
        if self.bvp.start is not None and self.bvp.bc is None:
            first = embed_start(self.bvp, u[: self.bvp.n])
            rest = u[self.bvp.n :].reshape(self.segments - 1, n2)
        else:
            first = u[:n2]
            rest = u[n2:].reshape(self.segments - 1, n2)
        return jnp.concatenate([first[None], rest])

    def unknowns(self, nodes, horizon=None):
        """The inverse of `nodes`, for guesses; for a free final time with the
        horizon `horizon` (default: the `FreeTime` guess) appended."""
        if self.bvp.start is not None and self.bvp.bc is None:
            first = start_unknowns(self.bvp, nodes[0])
        else:
            first = nodes[0]
        parts = [first, nodes[1:].reshape(-1)]
        if self.free_time:
            horizon = self.bvp.horizon() if horizon is None else horizon
            parts.append(jnp.reshape(jnp.asarray(horizon, dtype=float), (1,)))
        return jnp.concatenate(parts)

    def segment(self, z, a, b, args):
        z1, result, _ = self.integrator.segment(
            self.bvp.hamiltonian, z, a, b, args, self.steps
        )
        # A failed segment's end state (a stage solve short of round-off) is finite
        # but wrong: made NaN, it stops the root finder at this iterate (a non-finite
        # residual fails the linear solve), where the final pass finds the cause,
        # instead of letting Newton go on with a wrong residual.
        z1 = jnp.where(result == RESULTS.successful, z1, jnp.nan)
        return z1, result

    def flows(self, nodes, a, b, args):
        """`segment` on every segment, `(ends, results)`: the integrator's
        `segments`, so a lockstep integrator steps all of them in one loop."""
        ends, results, _ = self.integrator.segments(
            self.bvp.hamiltonian, nodes, a, b, args, self.steps
        )
        ok = results == RESULTS.successful
        return jnp.where(ok[:, None], ends, jnp.nan), results

    def assemble(self, nodes, ends, args):
        """Residual from node states and segment end states (all linear but `bc`)."""
        parts = []
        if self.bvp.start is not None and self.bvp.bc is not None:
            z0 = nodes[0]
            n = self.bvp.n
            mask = self.bvp.start._masks(self.bvp.hamiltonian.nq,
                                         self.bvp.hamiltonian.ny, "start")
            values = self.bvp.start._values(self.bvp.hamiltonian.nq,
                                            self.bvp.hamiltonian.ny)
            parts.append(jnp.where(mask, z0[:n] - values, z0[n:]))
        parts.append((ends[:-1] - nodes[1:]).reshape(-1))
        if self.bvp.end is not None:
            parts.append(end_residual(self.bvp, ends[-1], args))
        if self.bvp.bc is not None:
            bc_residual = self.bvp.bc(nodes[0], ends[-1], args)
            check_bc_count(self.bvp, bc_residual)
            parts.append(jnp.ravel(bc_residual))
        return jnp.concatenate(parts)

    def free_time_condition(self, end, args):
        """The free final time's condition `H(z(t1)) = 0`, shape `(1,)` (empty for a
        fixed time): the maximum principle's transversality condition for a free
        `t1` with an autonomous `H`, time-independent ends and no terminal cost."""
        if not self.free_time:
            return jnp.zeros((0,), end.dtype)
        return self.bvp.hamiltonian(end, args)[None]

    def residual(self, nodes, ends, args):
        """All the conditions: `assemble`'s, then the free final time's."""
        return jnp.concatenate(
            [self.assemble(nodes, ends, args),
             self.free_time_condition(ends[-1], args)]
        )


def plain_residual(u, args, shooting):
    """The shooting residual, differentiated by plain autodiff through the flows."""
    nodes = shooting.nodes(u)
    ts = shooting.node_times(u)
    ends, _ = shooting.flows(nodes, ts[:-1], ts[1:], args)
    return shooting.residual(nodes, ends, args)


def _flows_and_blocks(shooting: Shooting, u, args):
    """Every segment's end state and the Jacobian of its flow map, `(ends, blocks)`."""
    nodes = shooting.nodes(u)
    ts = shooting.node_times(u)
    free = shooting.free_time
    # The blocks, and for a free final time one more column each: the derivative
    # with respect to T of the segments from t0 + s_k T to t0 + s_(k+1) T, the exact
    # derivative of the discrete flow map, whose step h = (s_(k+1) - s_k) T / steps
    # is differentiated with the stage solves, implicitly.
    s = shooting.fractions()
    T = shooting.horizon(u)

    def flows(x, p):
        a, b = ts[:-1], ts[1:]
        if free:
            a, b = a + s[:-1] * (p[0] - T), b + s[1:] * (p[0] - T)
        ends, _ = shooting.flows(x, a, b, args)
        return ends

    p = T[None] if free else jnp.zeros((0,), nodes.dtype)
    return block_jacobian(flows, nodes, p)


# Traced once per configuration: a trust-region root finder linearises the residual
# twice in its program (at the start and in its loop), a sweep in each of its loops.
_flows_and_blocks = traced_once(_flows_and_blocks)


# The same, with the exact block Jacobian as its JVP (below).
shooting_residual = eqx.filter_custom_jvp(plain_residual)


@shooting_residual.def_jvp
def _residual_jvp(primals, tangents):
    u, args, shooting = primals
    t_u, t_args, t_shooting = tangents
    if t_shooting is not None and jtu.tree_leaves(t_shooting):
        raise NotImplementedError(
            "Derivatives with respect to the problem's fields (times, boundary data) "
            "are not supported; pass parameters through `args`."
        )
    nodes = shooting.nodes(u)
    ts = shooting.node_times(u)
    free = shooting.free_time
    n2 = 2 * shooting.bvp.n
    # The flows and their Jacobians depend on the primal alone: bound whole, a
    # linearisation (optimistix's Newton) does not partially evaluate their loops.
    ends, blocks = bound_whole(_flows_and_blocks, shooting, u, args)
    out = shooting.residual(nodes, ends, args)
    # The tangent: d ends = blocks @ d nodes (+ d ends / dT . dT + d ends / d args .
    # t_args), then the same linear assembly.
    t_u = jnp.zeros_like(u) if t_u is None else t_u
    # equinox passes a symbolic zero as `None` leaf by leaf: `args` not being
    # differentiated is `{"kappa": None}`, not `None`. Tested leaf by leaf, so that a
    # linearisation in `u` alone does not trace the flows a third time.
    if not jtu.tree_leaves(t_args):
        t_args = None
    # `nodes` is affine in `u`: its tangent is the linear part.
    t_nodes = shooting.nodes(t_u) - shooting.nodes(jnp.zeros_like(u))
    t_ends = jnp.einsum("kij,kj->ki", blocks[:, :, :n2], t_nodes)
    if free:
        t_ends = t_ends + blocks[:, :, n2] * t_u[-1]
    if t_args is not None:
        def ends_of_args(a_):
            e, _ = shooting.flows(nodes, ts[:-1], ts[1:], a_)
            return e

        t_ends = t_ends + jvp_nonzero(ends_of_args, args, t_args)
    # `assemble` is linear in (nodes, ends) apart from constants and `bc`.
    if shooting.bvp.bc is None:
        zeros = shooting.assemble(jnp.zeros_like(nodes), jnp.zeros_like(ends), args)
        t_out = shooting.assemble(t_nodes, t_ends, args) - zeros
    else:
        _, t_out = jax.jvp(
            lambda n_, e_: shooting.assemble(n_, e_, args),
            (nodes, ends),
            (t_nodes, t_ends),
        )
        if t_args is not None:
            # `bc` may also depend on args directly.
            t_out = t_out + jvp_nonzero(
                lambda a: shooting.assemble(nodes, ends, a), args, t_args
            )
    if free:
        # `H(z(t1)) = 0`, through the last end state and directly through `args`.
        _, t_h = jax.jvp(lambda e: shooting.free_time_condition(e, args),
                         (ends[-1],), (t_ends[-1],))
        if t_args is not None:
            t_h = t_h + jvp_nonzero(
                lambda a: shooting.free_time_condition(ends[-1], a), args, t_args
            )
        t_out = jnp.concatenate([t_out, t_h])
    return out, t_out



def _cost_integrand(hamiltonian, args):
    return lambda t, z: hamiltonian.lagrangian(z, args)


def final_pass(shooting: Shooting, u, args):
    """Every segment flowed from the nodes of the unknowns `u` with the cost riding
    along.

    Returns the residual vector, the cost (the integrator's own quadrature of the
    running cost), the segments' end states, and what the flows alone say: the first
    failing segment's own result (max steps, stage solve failure), else
    `nonfinite_state` for a non-finite residual or cost, else `successful`. Shared by
    `tdstar.solve` and `tdstar.sweep`, so that both report a point's residual and cost
    alike.
    """
    nodes = shooting.nodes(u)
    ts = shooting.node_times(u)
    ham = shooting.bvp.hamiltonian

    ends, seg_results, costs = shooting.integrator.segments(
        ham, nodes, ts[:-1], ts[1:], args, shooting.steps, _cost_integrand(ham, args)
    )
    residual = shooting.residual(nodes, ends, args)
    cost = jnp.sum(costs) + end_cost(shooting.bvp, ends[-1], args)
    return residual, cost, ends, flows_result(seg_results, residual, cost)


def final_pass_with_fields(shooting: Shooting, u, args, second_order):
    """`final_pass` with the Jacobi fields of the second-order test along: one pass
    over the segments computes the flows, the cost, and the derivatives of the flow
    with respect to the start's unknowns at every step point (`jacobi_analysis`), so
    that `check_second_order=True` costs the fields' tangents and not the flows
    again. `second_order` is `(per_segment, sub_steps)`, static. Returns
    `final_pass`'s four outputs and the grid for `conjugate_verdict`."""
    per_segment, sub_steps = second_order
    # The fields' initial directions depend only on which start components are
    # fixed (static): a constant of the program.
    E = _start_directions(shooting.bvp)
    nodes = shooting.nodes(u)
    ts = shooting.node_times(u)
    ham = shooting.bvp.hamiltonian
    grid, seg_results, costs = jacobi_analysis(
        shooting.bvp.problem, ham, shooting.integrator, ts, nodes, args, E,
        per_segment, sub_steps, _cost_integrand(ham, args),
    )
    # The last state of each segment's pieces is that segment's end.
    ends = grid[1][1:].reshape(shooting.segments, per_segment, -1)[:, -1]
    residual = shooting.residual(nodes, ends, args)
    cost = jnp.sum(costs) + end_cost(shooting.bvp, ends[-1], args)
    return residual, cost, ends, flows_result(seg_results, residual, cost), grid


def flows_result(seg_results: RESULTS, residual, cost) -> RESULTS:
    """What the flows alone say: the first failing segment's own code, else
    `nonfinite_state` for a non-finite residual or cost, else `successful`."""
    result = first_failure_among(seg_results)
    finite = jnp.all(jnp.isfinite(residual)) & jnp.isfinite(cost)
    # A failing segment's own code is the cause; the non-finite numbers that usually
    # come with it are its symptom, so they do not overwrite it.
    return RESULTS.where(
        (result == RESULTS.successful) & ~finite, RESULTS.nonfinite_state, result
    )


def _solve_from(shooting: Shooting, guess, args, root_finder, max_steps, final):
    """The solve from `guess`, the node states (`prepare_guess`'s output), with
    `final(shooting, u, args)` as the pass at the root: `(Solution, extra)`, `extra`
    what `final` returns after the flows' result.

    (Other kinds of guess are accepted, but a callable or Solution here becomes part
    of the compiled program: `tdstar.solve` never passes one.)
    """
    bvp = shooting.bvp
    nodes = guess_nodes(bvp, guess, node_times(bvp, shooting.segments))
    # For a free final time, the horizon to start from is the `FreeTime` guess.
    u0 = shooting.unknowns(nodes[:-1])
    # The auxiliary output is the point of the last evaluation: when a linear solve
    # fails (a singular Jacobian, a non-finite residual), the root finder ends on a
    # non-finite iterate from which the flows say nothing; the final pass then looks
    # at that last point instead, where the cause is.
    fn = lambda u, args: (shooting_residual(u, args, shooting), u)  # noqa: E731
    # (A trust region's rejections at the round-off floor end the solve there.)
    # (Many segments: the Newton steps and the implicit adjoint solve the block
    # structure, not lineax's dense matrix; block_linear.py.)
    layout = block_layout(shooting)
    root = optx.root_find(
        fn, stop_at_round_off(with_block_solver(root_finder, layout)), u0, args,
        max_steps=max_steps, throw=False, has_aux=True, adjoint=block_adjoint(layout),
    )
    u = jnp.where(
        jnp.all(jnp.isfinite(root.value)), root.value, jax.lax.stop_gradient(root.aux)
    )
    nodes = shooting.nodes(u)
    R, cost, ends, flows_result, *extra = final(shooting, u, args)
    residual = jnp.max(jnp.abs(R))
    result = _first_cause(shooting, u, flows_result, RESULTS.promote(root.result))
    # A bounded problem's failures that its bounds explain say so (bounded.py).
    result = bounds_result(shooting.bvp.problem, shooting.bvp.hamiltonian, nodes,
                           args, result)
    converged = result == RESULTS.successful
    # A non-finite state has no cost: the final pass from the root finder's last
    # finite point (a NaN guess stops it at once) would report a made-up one.
    cost = jnp.where(result == RESULTS.nonfinite_state, jnp.nan, cost)
    # The cost's discretisation error, from a finer pass in this same program.
    # (Of the running cost's quadrature: the terminal cost is exact.)
    error = cost_error(shooting.bvp, shooting.integrator, shooting.steps, nodes,
                       shooting.node_times(u), args,
                       cost - end_cost(shooting.bvp, ends[-1], args))
    sol = Solution(
        converged=converged,
        result=result,
        iterations=root.stats["num_steps"],
        residual=jax.lax.stop_gradient(residual),
        cost=known_only_if(converged, cost, args),
        ts=known_only_if(converged, shooting.node_times(u), args),
        zs=known_only_if(converged, jnp.concatenate([nodes, ends[-1:]]), args),
        hamiltonian=shooting.bvp.hamiltonian,
        args=args,
        integrator=shooting.integrator,
        steps=shooting.steps,
        cost_error=error,
    )
    return sol, extra


@persistent_jit
def compiled_solve(shooting: Shooting, guess, args, root_finder,
                   max_steps) -> Solution:
    """The compiled solve from the node states `guess` (`_solve_from`)."""
    return _solve_from(shooting, guess, args, root_finder, max_steps, final_pass)[0]


@persistent_jit
def compiled_solve_with_fields(shooting: Shooting, guess, args, root_finder,
                               max_steps, second_order):
    """The compiled solve whose final pass also carries the Jacobi fields
    (`final_pass_with_fields`, `second_order = (per_segment, sub_steps)`, static):
    `(Solution, grid, quiet)`, `quiet` the flag `nothing_to_search(grid)`."""
    sol, (grid,) = _solve_from(
        shooting, guess, args, root_finder, max_steps,
        ft.partial(final_pass_with_fields, second_order=second_order))
    return sol, grid, nothing_to_search(grid)


def _first_cause(shooting: Shooting, u, flows_result: RESULTS,
                 root_result: RESULTS) -> RESULTS:
    """One result code for a solve: the first cause wins, not its symptoms.

    In order: an invalid (traced) interval, or a free final time solved to `T <= 0`
    (`horizon_result`); then `first_cause`'s order.
    """
    return horizon_result(shooting, u, first_cause(flows_result, root_result))


def first_cause(flows_result: RESULTS, root_result: RESULTS) -> RESULTS:
    """The flows' and the root finder's codes as one, the first cause winning:
    a failing segment's own code (an adaptive integrator's max steps, a stage solve
    failure); a singular shooting Jacobian (lineax's `singular`: a finite residual
    but a non-finite Newton step); non-finite numbers (in the final flows, or a
    non-finite residual met by the root finder); then the root finder's own verdict,
    translated into advice for shooting. Shared with `tdstar.multi_arc`.
    """
    nonfinite = (flows_result == RESULTS.nonfinite_state) | (
        root_result == RESULTS.nonfinite_input
    ) | (root_result == RESULTS.nonfinite)
    segment_failed = (flows_result != RESULTS.successful) & (
        flows_result != RESULTS.nonfinite_state
    )
    result = RESULTS.where(
        root_result == RESULTS.nonlinear_max_steps_reached,
        RESULTS.shooting_max_steps,
        root_result,
    )
    result = RESULTS.where(
        result == RESULTS.nonlinear_divergence, RESULTS.shooting_diverged, result
    )
    result = RESULTS.where(nonfinite, RESULTS.nonfinite_state, result)
    result = RESULTS.where(
        root_result == RESULTS.singular, RESULTS.singular_jacobian, result
    )
    return RESULTS.where(segment_failed, flows_result, result)


def horizon_result(shooting: Shooting, u, result: RESULTS) -> RESULTS:
    """`result`, unless the interval is invalid: traced times with `t1 <= t0`
    (`invalid_interval`), or a free final time whose solved horizon `T` is not
    finite and positive (`nonpositive_horizon`: a root of the equations, but no
    trajectory forward in time)."""
    bvp = shooting.bvp
    bad = RESULTS.nonpositive_horizon if bvp.free_time else RESULTS.invalid_interval
    valid = bvp.valid_interval(shooting.horizon(u))
    return RESULTS.where(valid, result, bad)


DEFAULT_SEGMENTS = 8
DEFAULT_STEPS = 8


def solve(
    bvp: BVP,
    args: Args = None,
    *,
    guess=None,
    segments: int = DEFAULT_SEGMENTS,
    integrator: AbstractIntegrator | None = None,
    steps: int | None = None,
    root_finder=None,
    max_steps: int = 64,
    throw: bool = True,
    check_second_order: bool = False,
    rtol: float | None = None,
) -> Solution:
    """Solve a boundary-value problem on D by multiple-shooting Newton.

    **Arguments:**

    - `bvp`: a `tdstar.BVP`.
    - `args`: passed to the Hamiltonian; traced (Python floats inside are made
        arrays), so a new value (a new `kappa`) reuses the compiled solve.
    - `guess`: the starting point. `None` (default): the prescribed `(q, y)`
        interpolated linearly between the ends, zero costates. (For a free final
        time, every guess but a Solution is taken on the `FreeTime` guess's horizon;
        a Solution brings its own horizon, `ts[-1] - ts[0]`.) A callable
        `t -> (q, y)` or `t -> (q, y, pq, py)`: a path (costates zero if not given).
        A previous `tdstar.Solution` (a warm start; evaluated on this solve's nodes, so
        it may have another segment count or interval). An array of node states,
        shape `(segments + 1, 2 (nq + ny))`. Every kind is evaluated on the node
        times before the compiled solve, so a new guess never recompiles it. For a
        BVP built from a `tdstar.OptimalControlProblem`, `None` means the solution of
        `tdstar.direct(bvp, args)` (at least 64 nodes), the discrete variational
        problem of the paper's section 6, which needs no guess at all (for a free
        final time, on the fixed horizon of the `FreeTime` guess); `"linear"` asks
        for the linear guess instead.
    - `segments`: the number of shooting segments (1 is single shooting). More
        segments tame the exponential sensitivity of the costates. From 32 on, the
        Newton system (and the implicit adjoint's) is solved by its block structure,
        in memory and time linear in the segments, where lineax's dense LU is
        quadratic in memory (optimistix's `Newton`, `Chord`, `Dogleg` and
        `GaussNewton` with their default linear solver; BENCHMARKS.md, bench_scale).
    - `integrator`: `None` (default): `tdstar.RungeKutta(diffrax.Tsit5())`, explicit
        order 5, on 16 steps per segment (BENCHMARKS.md, bench_defaults); or
        `tdstar.RungeKutta()` (DOP853: faster once compiled, longer to compile),
        `tdstar.GaussLegendre(stages)` (symplectic, implicit: for long horizons),
        `tdstar.SymplecticEuler()` or `tdstar.Adaptive(diffrax_solver, ...)`.
    - `steps`: for fixed-step integrators, the steps per segment (`None`, the
        default, means 16 with no integrator named, 8 with one named). For
        `tdstar.Adaptive` (or a bare diffrax solver, which means
        `Adaptive(solver)`), `None` adapts the steps to its tolerances and an
        int `N` means `N` constant steps per segment with that solver.
    - `root_finder`: an optimistix root finder or least-squares solver; default
        a globalised Newton (`GlobalNewton(rtol=1e-8, atol=1e-8)`, in
        `tdstar._shooting.globalised`): Newton's method, the same iterations as
        `optimistix.Newton` on a regular problem (tolerances on its steps: the
        solution is then accurate to ~1e-16 by quadratic convergence; `residual`
        reports it), switching to Levenberg-Marquardt's damped steps where a
        Newton step is not finite (a singular Jacobian: a free final time or a
        nonholonomic system from a guess at rest, a family of extremals that is
        not isolated) or grows the residual 1e4-fold (from 32 `segments`, where
        the steps solve the block structure, Newton's steps alone: the damped
        step would need the dense Jacobian). For hard starts also try
        `optimistix.LevenbergMarquardt(rtol, atol)` or `optimistix.Dogleg(rtol, atol)`
        (these trust-region solvers also stop at a rejected step once the residual
        is below their `atol`: at round-off their acceptance test is noise, and
        they would otherwise shrink the region for several more iterations).
        With an explicit `tdstar.RungeKutta` (the default) its Newton mode keeps
        the Jacobian and its LU while each step reduces the residual 10-fold
        (`chord=10`: residuals are much cheaper than Jacobians there), to the
        residual's round-off; `tdstar.ContinuationNewton()` (chord iterations to
        1e-12 in the unknowns, not globalised) is about as fast warm.
    - `max_steps`: the most root-finder iterations.
    - `throw`: raise `tdstar.ShootingError` (or, inside `jax.jit`, an equinox runtime
        error) if the solve fails; if `False`, return the Solution with
        `converged=False` and its `result`.
    - `rtol`: a relative tolerance on the cost's discretisation error: `None`
        (default) solves on the `steps` given (as above) and reports the error's
        estimate in `Solution.cost_error`; a float solves, then re-solves from that
        solution on more steps per segment (powers of two times `steps`, up to
        4096, each one compiled program) until `cost_error <= rtol |cost|`. The
        defaults (8 segments of 16 Tsit5 steps) reach `1e-8` on the obstacle down
        to kappa = 0.01 (2.5e-9 there), but not on every problem.
        Fixed-step integrators only (`tdstar.Adaptive` with `steps=None` adapts
        its steps to its own tolerances).
    - `check_second_order`: also run the second-order test of
        `tdstar.conjugate_points` in the final pass, and set the Solution's
        `conjugate_times` and `locally_optimal` (`None` where the test does not
        apply: a degenerate Legendre condition or degenerate Jacobi fields, whose
        reason `conjugate_points(bvp, sol).verdict` gives).

    **Returns:** for a problem with `constraints`, a `tdstar.ConstrainedSolution`
    (`tdstar.solve_constrained`, with this call's integrator, steps, root finder,
    `max_steps` and `throw`; `segments` per arc its own; `guess` only a
    `tdstar.ConstrainedSolution`, a warm start on its segments). Otherwise
    a `tdstar.Solution` (for a free final time, its `t1` and node times
    `ts` those solved for).

    **Raises:**

    - `ValueError` for a malformed problem or guess (wrong shapes, counts, kinds),
        or control bounds `bounds(args)` with `u_min >= u_max` at these `args`. (A
        bounded problem whose end conditions the controls cannot reach fails with
        `RESULTS.controls_saturated`; bounds traced with their `args` and found
        empty when the solve runs give `RESULTS.infeasible_bounds`.)
    - `ValueError`, for a BVP built from a problem, for a metric that is not
        symmetric positive definite or a frame not of full rank at a prescribed
        boundary configuration (`NonholonomicSystem.check`), and for a barrier
        weight `args["epsilon"] <= 0`.
    - `tdstar.ShootingError` with `throw=True` when the solve fails; its message
        gives the result, the residual reached, the iterations, and what to try.
    - `ValueError` for `check_second_order=True` under `jax.jit` or with a `bvp`
        whose start is not a `tdstar.Fixed`.
    """
    check_x64("tdstar.solve")
    if not isinstance(check_second_order, bool):
        raise ValueError(
            f"`check_second_order` must be a bool; got {check_second_order!r}."
        )
    check_instance("bvp", bvp, BVP, "tdstar.BVP")
    if getattr(bvp.problem, "constraints", None) is not None:
        # State constraints, which the Hamiltonian alone would ignore: the
        # interior-penalty seed and the touch-point shooting.
        from .constrained import solve_from_solve

        # (No integrator named: solve_constrained's own default.)
        integrator = GaussLegendre(3) if integrator is None else integrator
        return solve_from_solve(bvp, args, guess=guess, integrator=integrator,
                                steps=steps, root_finder=root_finder,
                                max_steps=max_steps, throw=throw,
                                check_second_order=check_second_order)
    segments = check_int("segments", segments)
    max_steps = check_int("max_steps", max_steps)
    integrator, steps = check_integrator(*default_integrator(integrator, steps),
                                         DEFAULT_STEPS)
    rtol = check_rtol(rtol, integrator, steps)
    if root_finder is None:
        root_finder = default_root_finder(integrator)
    args = traced_args(args)
    # Bounds given as `bounds(args)`: checked here, on concrete values, before the
    # compiled solve traces them.
    check_bounds_at(bvp.problem, args)
    check_mechanics_at_ends(bvp, args)
    guess = _default_seed(bvp, guess, args, segments)
    # A free final time starts from the FreeTime guess, or a Solution's own horizon.
    bvp = with_horizon(bvp, guess_horizon(bvp, guess))
    shooting = Shooting(bvp, integrator, steps, int(segments))
    nodes = prepare_guess(bvp, guess, int(segments))
    if rtol is not None:
        shooting, nodes, sol = _to_tolerance(shooting, nodes, args, root_finder,
                                             max_steps, rtol)
        if not check_second_order:
            return raise_if_failed(sol, bvp) if throw else sol
        bvp = shooting.bvp
        nodes = prepare_guess(bvp, sol, shooting.segments)
    if not check_second_order:
        sol = compiled_solve(shooting, nodes, args, root_finder, max_steps)
        return raise_if_failed(sol, bvp) if throw else sol
    _check_second_order(bvp, nodes, args)
    per_segment, sub_steps = grid_spacing(shooting.steps)
    sol, grid, quiet = compiled_solve_with_fields(
        shooting, nodes, args, root_finder, max_steps, (per_segment, sub_steps))
    if throw:
        sol = raise_if_failed(sol, bvp)
    if not bool(np.asarray(sol.converged)):
        return sol
    verdict = conjugate_verdict(bvp, sol, args, grid, quiet, sub_steps)
    # (`dataclasses.replace` rebuilds the Solution from its fields: half the time of
    # `eqx.tree_at`, which flattens the whole tree with the Hamiltonian.)
    return dataclasses.replace(sol, conjugate_times=verdict.conjugate_times,
                               locally_optimal=verdict.locally_optimal)


def _to_tolerance(shooting: Shooting, nodes, args, root_finder, max_steps, rtol):
    """`solve(..., rtol=...)`: solves on more steps, each from the last solution,
    until the cost's error estimate is within `rtol` (`refined_steps`). Returns the
    last `(shooting, nodes, Solution)`. (Concrete values needed: under `jax.jit`
    the estimate cannot choose a static step count.)"""
    if is_traced((nodes, args, shooting)):
        raise ValueError("`rtol` needs concrete values (the steps it chooses are "
                         "static): solve outside `jax.jit`, or give `steps`.")
    while True:
        sol = compiled_solve(shooting, nodes, args, root_finder, max_steps)
        new = (refined_steps(shooting.integrator, shooting.steps, sol.cost_error,
                             sol.cost, rtol)
               if bool(np.asarray(sol.converged)) else None)
        if new is None:
            return shooting, nodes, sol
        bvp = with_horizon(shooting.bvp, guess_horizon(shooting.bvp, sol))
        shooting = Shooting(bvp, shooting.integrator, new, shooting.segments)
        nodes = prepare_guess(bvp, sol, shooting.segments)


def _check_second_order(bvp: BVP, nodes, args) -> None:
    """What `check_second_order=True` needs, checked before anything is compiled."""
    if is_traced((nodes, args, bvp)):
        raise ValueError(
            "`check_second_order=True` needs concrete values (the number of conjugate "
            "times is known only from them): solve outside `jax.jit`, or call "
            "`tdstar.conjugate_points(bvp, sol)` afterwards."
        )
    check_second_order_bvp(bvp, "`check_second_order=True`")


# The direct solve that seeds a problem-built BVP without a guess: at least this many
# nodes (a multiple of the segments, so that the seed's nodes include the shooting
# nodes). Coarser seeds near a singular cost (the obstacle's centre) were seen to
# start the flows too far off.
DIRECT_SEED_NODES = 64


def _default_seed(bvp: BVP, guess, args, segments: int):
    """`guess`, or for `None` on a BVP built from an `OptimalControlProblem` (ends
    fixed or free, no `bc`, concrete `args`), the solution of `tdstar.direct`: the
    linear default guess is at rest, where a nonholonomic system's shooting Jacobian
    is singular. For a free final time, `direct` with its horizon free too (on the
    FreeTime guess's fixed horizon if that fails). `"linear"` asks for the linear
    guess explicitly."""
    if isinstance(guess, str):
        if guess != "linear":
            raise ValueError(
                f"`guess` given as a string must be 'linear'; got {guess!r}."
            )
        return None
    if (guess is not None or bvp.problem is None or bvp.bc is not None
            or bvp.start is None or bvp.end is None):
        return guess
    from .._direct.direct import direct  # direct builds on this module

    nodes = segments * -(-DIRECT_SEED_NODES // segments)
    if bvp.problem.bounds is not None:
        # Bounded controls: the seed is the unbounded problem's optimum (a guess
        # only; the shooting then solves the maximum condition on the box). A cost
        # without u has no unbounded optimum: there a guess is needed.
        # (`saturation` is a static field, which `eqx.tree_at` cannot replace.)
        unbounded = dataclasses.replace(bvp.problem, bounds=None, saturation=None)
        bvp = replace_field(bvp, "problem", unbounded)
    # (Traced `args`, inside a user's `jit`: the same seed, computed in the user's
    # program, so that the call means the same there; it converged eagerly and
    # failed with `singular_jacobian` under `jit` when the seed was skipped.)
    seed = direct(bvp, args, nodes=nodes, throw=False)
    if not bvp.free_time:
        return seed

    # The discrete problem with its horizon free did not converge from the straight
    # line: on the FreeTime guess's fixed horizon it is an easier problem, and its
    # Solution brings that horizon to the shooting as the guess of T.
    def fixed():
        return direct(fixed_horizon(bvp, bvp.horizon()), args, nodes=nodes,
                      throw=False)

    if not is_traced(seed.converged):
        return seed if bool(seed.converged) else fixed()
    # Traced: the fixed-horizon solve runs only where the first did not converge.
    dynamic, static = eqx.partition(seed, eqx.is_array)
    return eqx.combine(jax.lax.cond(seed.converged, lambda: dynamic,
                                    lambda: eqx.filter(fixed(), eqx.is_array)),
                       static)


def raise_if_failed(sol: Solution, bvp: BVP | None = None) -> Solution:
    """`tdstar.ShootingError` with the residual reached, the iterations and what to
    try for `bvp` (`advice`) outside `jit`; equinox's runtime error with the
    result's message inside."""
    return throw_if_failed(
        sol, sol.result, ~sol.converged,
        lambda: ShootingError(
            f"tdstar.solve failed: {RESULTS[sol.result]}\n"
            f"Residual reached: {_number(np.max, sol.residual, '.3e')} after "
            f"{_number(np.max, sol.iterations, 'd')} iterations.\n"
            "What to try: more `segments` (multiple shooting tames the costates' "
            "sensitivity); another `root_finder` "
            "(`optimistix.LevenbergMarquardt(rtol=1e-10, atol=1e-10)` or "
            "`optimistix.Dogleg(...)` for a poor guess); a better `guess` (a path "
            "`t -> (q, y)` or a previous Solution); or continuation in a parameter "
            "from an easier problem (`tdstar.sweep`). Pass `throw=False` to get the "
            "Solution anyway.\n" + advice(bvp)
        ),
    )


def _number(reduce, x, spec: str) -> str:
    """`reduce(x)` formatted, or a note where `x` is traced (the failure of a solve
    differentiated by `jax.grad` is known, its residual only to the trace)."""
    try:
        return format(reduce(np.asarray(x)), spec)
    except (jax.errors.TracerArrayConversionError,
            jax.errors.ConcretizationTypeError):
        return "(traced)"
