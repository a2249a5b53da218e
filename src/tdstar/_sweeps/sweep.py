"""`tdstar.sweep`: one boundary-value problem over many values of `args`.

The paper chooses the obstacle strength `kappa` by solving for several values and
comparing costs (section 3.3); users of indirect methods live on continuation, since
the hardest part of shooting is the initial guess and a path of solutions from an
easy problem to a hard one is how they get it. `sweep` is the entry point; the work is
in its parts here in `_sweeps/`: `continuation.py` (the `Continuation` mode),
`batching.py` (the `Independent` mode, chunks, padding, sharding, interrupts),
`arclength.py` with `walk.py` and `corrector.py` (the `Arclength` mode), `args.py`
(which leaves are swept, and the points as a Solution), `progress.py`; and below,
`_shooting/continuation_newton.py` (the default root finder) and
`_shooting/sensitivity.py` for derivatives along a sweep.

Every inner solve runs with `throw=False`: a failing point gets its own result code
and never aborts the sweep nor disturbs its neighbours. An interrupt (Ctrl-C) between
chunks keeps the chunks finished (`tdstar.SweepInterrupted`).
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._bvp.bvp import BVP, node_times, with_horizon
from .._bvp.guess import guess_horizon, guess_nodes, prepare_guess
from .._bvp.solution import Solution
from .._core.checks import (
    check_instance,
    check_int,
    check_x64,
    is_traced,
    throw_if_failed,
)
from .._core.custom_types import Args
from .._core.results import result_at, RESULTS, ShootingError
from .._core.tracing import persistent_jit
from .._integrators.integrate import AbstractIntegrator, check_integrator
from .._shooting.continuation_newton import ContinuationNewton
from .._shooting.defaults import default_integrator
from .._shooting.shooting import DEFAULT_SEGMENTS, DEFAULT_STEPS, Shooting
from .arclength import Arclength, Branch, run_arclength
from .args import batched_guess, split_args, to_solution
from .batching import Independent, run_independent, SweepInterrupted
from .constrained_sweep import ConstrainedSweep, sweep_constrained
from .continuation import Continuation, continuation_points, run_continuation
from .progress import AbstractProgressMeter, NoProgressMeter


# The string shorthands of `mode`, kept so that callers passing a string still work.
_MODE_SHORTHANDS = {
    "continuation": Continuation(),
    "map": Independent(),
    "vmap": Independent(vmap=True),
}


def sweep(
    bvp: BVP,
    args: Args,
    *,
    guess=None,
    mode: Continuation | Independent | Arclength | str = Continuation(),
    in_axes: Any = 0,
    segments: int = DEFAULT_SEGMENTS,
    integrator: AbstractIntegrator | None = None,
    steps: int | None = None,
    root_finder=None,
    max_steps: int = 64,
    chunk_size: int | None = None,
    progress_meter: AbstractProgressMeter = NoProgressMeter(),
    throw: bool = False,
) -> Solution | Branch | ConstrainedSweep:
    """Solve a boundary-value problem for many values of a parameter in `args`.

    **Arguments:**

    - `bvp`: a `tdstar.BVP`.
    - `args`: the parameter values: a pytree (e.g. `{"kappa": jnp.linspace(0.5, 0.01,
        1000)}`) whose swept leaves share a leading axis, one entry per point. With
        `mode=tdstar.Arclength(...)`, the starting value of the followed parameter
        instead (a scalar, e.g. `{"lam": 1.0}`): the branch chooses the values.
    - `guess`: as for `tdstar.solve` (`None`, a path `t -> (q, y[, pq, py])`, a
        `Solution`, or an array of node states), for the first point in continuation
        and for every point in independent solves. For independent solves it may
        also be a batch: a batched `Solution` (e.g. an earlier sweep) on the same
        segments, or an array of shape `(batch, segments + 1, 2 (nq + ny))`.
    - `mode`: `tdstar.Continuation(predictor=..., max_halvings=...)` (default, the
        fastest for an ordered sweep: each solve warm-started from the previous
        ones, failed steps halved) or `tdstar.Independent(vmap=..., devices=...)`
        (independent solves, sharded over devices). The strings `"continuation"`,
        `"map"` and `"vmap"` are shorthands for `Continuation()`, `Independent()`
        and `Independent(vmap=True)`. `tdstar.Arclength(parameter, ds, max_steps,
        ...)`: pseudo-arclength continuation in one scalar parameter, through folds,
        locating folds and branch points (docs/arclength.md).
    - `in_axes`: which leaves of `args` are swept, as for `jax.vmap`: `0` (default,
        all) or a pytree prefix of `args` with `0` (swept) and `None` (fixed) leaves.
    - `segments`, `integrator`, `steps`, `max_steps`: as for `tdstar.solve`.
    - `root_finder`: `None` (default) means `tdstar.ContinuationNewton()` (Newton
        with its Jacobian carried from point to point and recomputed only when the
        iteration contracts slowly). An optimistix root finder (e.g.
        `optimistix.Newton(rtol=1e-8, atol=1e-8)`, then each point is exactly what
        `tdstar.solve` returns from the same start) may be given in any mode, on one
        device.
    - `chunk_size`: run the sweep in chunks of this many points, one compiled call
        each (the same compiled function for every chunk; the last is padded). By
        default one call for the whole sweep, or chunks of about 2% with a progress
        meter. In several chunks, an interrupt (Ctrl-C) keeps the finished ones:
        see `tdstar.SweepInterrupted`.
    - `progress_meter`: `tdstar.NoProgressMeter()` (default), `tdstar.
        TextProgressMeter()` (a line on stderr) or `tdstar.TqdmProgressMeter()`,
        updated after every chunk. Not available inside `jax.jit`.
    - `throw`: if `True`, raise `tdstar.ShootingError` when any point failed (the
        Solution is attached to the error as `error.solution`). Default `False`: a
        sweep's partial results are always returned, with per-point status.

    **Returns:** a `tdstar.Solution` in which every array has a leading batch axis, one
    entry per parameter value: per-point `converged`, `result`, `iterations` (in
    continuation, the total over the point's sub-steps and rejected attempts),
    `residual`, `cost`, node times `ts` (for a free final time, each point's own:
    `sol.t1` is the solved final time per point), node states `zs`, and `args`
    (that point's values). Point `i`
    as a Solution of its own: `jax.tree.map(lambda x: x[i], sol)`; dense output of
    all points: `eqx.filter_vmap(lambda s: s.evaluate(ts))(sol)`. For independent
    solves on several devices the arrays are sharded over them. Derivatives along
    the sweep: `tdstar.sensitivity(bvp, sol)`. A continuation step that could not
    be completed has the result `RESULTS.continuation_step_rejected`. A point whose
    parameter value or guess is not finite has the result `RESULTS.nonfinite_state`
    and NaN cost and residual, in every mode. With
    `tdstar.Arclength`, a `tdstar.Branch` instead: that Solution over the branch's
    points (`branch.solution`) with the parameter values, arclengths and tangents
    along it, and the folds and branch points located.
    For a problem with state `constraints`, a `tdstar.ConstrainedSweep`: one
    `tdstar.ConstrainedSolution` per point, solved one call after another (the arcs
    may change along the sweep), in `Continuation` each from the previous point's
    solution and again from no guess where that fails (`fell_back`); there
    `segments` is per arc, `integrator` and `steps` default to `solve_constrained`'s,
    and `tdstar.Arclength`, `chunk_size` and `jax.jit` are refused.

    **Raises:**

    - `ValueError` for a `mode` that is neither a mode object nor a shorthand,
        swept leaves of `args` with different leading sizes or no swept leaf, a
        batch of guesses in continuation, `predictor="tangent"` with an optimistix
        `root_finder`, an optimistix `root_finder` on several devices (lineax
        cannot yet run inside `jax.shard_map`), or a `progress_meter` inside
        `jax.jit` or with several processes (`jax.distributed`); for
        `tdstar.Arclength`, a parameter that is not in `args` (named) or not a real
        scalar, a starting value outside `[p_min, p_max]`, `in_axes` other than 0, or
        a `root_finder` other than `tdstar.ContinuationNewton`; and as
        `tdstar.solve` for a malformed problem or guess.
    - `tdstar.ShootingError` with `throw=True` if any point failed.
    - `tdstar.SweepInterrupted` (a `KeyboardInterrupt`) on an interrupt (Ctrl-C)
        while the sweep runs in several chunks, outside `jax.jit`: the points
        finished attached as `error.solution` (the others marked
        `RESULTS.sweep_interrupted`), and with `tdstar.Arclength` the branch so far
        as `error.branch`.
    """
    check_x64("tdstar.sweep")
    check_instance("bvp", bvp, BVP, "tdstar.BVP")
    if getattr(bvp.problem, "constraints", None) is not None:
        # Its arcs may change along the sweep: a loop of solve_constrained.
        return sweep_constrained(
            bvp, args, guess=guess, mode=_as_mode(mode), in_axes=in_axes,
            segments=check_int("segments", segments), integrator=integrator,
            steps=steps, root_finder=root_finder,
            max_steps=check_int("max_steps", max_steps), chunk_size=chunk_size,
            progress_meter=progress_meter, throw=throw)
    mode = _as_mode(mode)
    segments = check_int("segments", segments)
    max_steps = check_int("max_steps", max_steps)
    chunk_size = check_int("chunk_size", chunk_size, optional=True)
    integrator, steps = check_integrator(*default_integrator(integrator, steps),
                                         DEFAULT_STEPS)
    if root_finder is None:
        root_finder = ContinuationNewton()
    if isinstance(mode, Arclength):
        return _sweep_arclength(bvp, args, mode, guess, in_axes, segments, integrator,
                                steps, root_finder, max_steps, chunk_size,
                                progress_meter, throw)
    continuation = isinstance(mode, Continuation)
    if continuation and mode.predictor == "tangent" and not isinstance(
        root_finder, ContinuationNewton
    ):
        raise ValueError(
            "`Continuation(predictor='tangent')` uses the Jacobian carried by "
            "`tdstar.ContinuationNewton`; with `root_finder` "
            f"{type(root_finder).__name__} use 'secant' or 'quadratic'."
        )
    dyn, fixed, batch = split_args(args, in_axes, continuation)
    _check_progress_meter(progress_meter, is_traced((dyn, fixed)))

    # A free final time starts from the FreeTime guess, or a Solution's own horizon.
    bvp = with_horizon(bvp, guess_horizon(bvp, guess))
    shooting = Shooting(bvp, integrator, steps, segments)
    if chunk_size is None:
        chunk_size = progress_meter.chunk_size(batch)
    chunk_size = min(chunk_size, batch)
    if (continuation and chunk_size == batch
            and isinstance(progress_meter, NoProgressMeter)):
        # Nothing to report between chunks: the whole continuation in one program.
        nodes = _initial_unknowns(shooting, guess, batch, True, nodes_only=True)
        sol = _continuation_in_one_call(
            shooting, root_finder, fixed, dyn, nodes,
            jnp.asarray(int(mode.max_halvings)), batch, predictor=mode.predictor,
            max_steps=max_steps)
    else:
        u0 = _initial_unknowns(shooting, guess, batch, continuation)
        run = run_continuation if continuation else run_independent
        try:
            points = run(mode, shooting, root_finder, fixed, dyn, u0, batch,
                         chunk_size, progress_meter, max_steps)
        except SweepInterrupted as err:
            # The points kept, finished and not, as the Solution the sweep returns;
            # the unsolved ones' node states all NaN (not the boundary values that
            # the problem fixes, which `to_solution` would put in).
            sol = to_solution(shooting, err.solution, dyn, fixed, batch)
            unsolved = ~sol.converged & (sol.result == RESULTS.sweep_interrupted)
            err.solution = eqx.tree_at(
                lambda s: s.zs, sol,
                jnp.where(unsolved[:, None, None], jnp.nan, sol.zs))
            raise
        sol = to_solution(shooting, points, dyn, fixed, batch)
    if throw:
        sol = _raise_if_any_failed(sol)
    return sol


def _as_mode(mode) -> Continuation | Independent | Arclength:
    if isinstance(mode, (Continuation, Independent, Arclength)):
        return mode
    if isinstance(mode, str) and mode in _MODE_SHORTHANDS:
        return _MODE_SHORTHANDS[mode]
    raise ValueError(
        "`mode` must be `tdstar.Continuation(...)`, `tdstar.Independent(...)`, "
        "`tdstar.Arclength(...)` or one of the shorthands "
        f"{tuple(_MODE_SHORTHANDS)}; got {mode!r}."
    )


def _sweep_arclength(bvp, args, mode, guess, in_axes, segments, integrator, steps,
                     root_finder, max_steps, chunk_size, progress_meter,
                     throw) -> Branch:
    if not (isinstance(in_axes, int) and in_axes == 0):
        raise ValueError(
            "`in_axes` does not apply to `tdstar.Arclength`: `args` holds the "
            f"parameter's starting value and the rest is fixed; got {in_axes!r}."
        )
    _check_progress_meter(progress_meter, is_traced(args))
    shooting = Shooting(bvp, integrator, steps, segments)
    u0 = _initial_unknowns(shooting, guess, 1, True)
    batch = mode.max_steps
    chunk_size = progress_meter.chunk_size(batch) if chunk_size is None else chunk_size
    chunk_size = min(chunk_size, batch)
    branch = run_arclength(mode, shooting, root_finder, args, u0, chunk_size,
                           progress_meter, max_steps)
    if throw:
        sol = branch.solution
        # Inside jit the arrays keep `max_steps` entries: those past the branch's
        # end are not failures.
        past_end = jnp.arange(sol.converged.shape[0]) >= branch.size
        _raise_if_any_failed(eqx.tree_at(lambda s: s.converged, sol,
                                         sol.converged | past_end))
    return branch


def _check_progress_meter(progress_meter, traced: bool) -> None:
    if not isinstance(progress_meter, AbstractProgressMeter):
        raise ValueError(
            "`progress_meter` must be a `tdstar.AbstractProgressMeter` (e.g. "
            f"`tdstar.TextProgressMeter()`); got {progress_meter!r}."
        )
    if isinstance(progress_meter, NoProgressMeter):
        return
    if traced:
        raise ValueError(
            "`progress_meter` needs concrete `args`: inside `jax.jit` the sweep is one "
            "traced call and there is nothing to report until it ends."
        )
    if jax.process_count() > 1:
        raise ValueError(
            "`progress_meter` reads each chunk's results on this host, which under "
            f"`jax.distributed` ({jax.process_count()} processes) holds only its own "
            "devices' shards: use `tdstar.NoProgressMeter()` (and `chunk_size` if "
            "needed)."
        )


def _initial_unknowns(shooting: Shooting, guess, batch: int, continuation: bool,
                      nodes_only: bool = False):
    """The shooting unknowns to start from: one vector in continuation, a batch of
    them (one guess broadcast, or a batch of guesses) for independent solves. With
    `nodes_only` (continuation), the guess's node states instead."""
    bvp, segments = shooting.bvp, shooting.segments
    ts = node_times(bvp, segments)
    guesses = batched_guess(bvp, guess, ts, segments, batch)
    if guesses is not None:
        if continuation:
            raise ValueError(
                "Continuation starts from one `guess` (for its first value); a batch "
                "of guesses is for independent solves (`tdstar.Independent()`)."
            )
        # For a free final time, a batch of Solutions brings each its own horizon.
        if isinstance(guess, Solution):
            horizons = guess.ts[:, -1] - guess.ts[:, 0]
        else:
            horizons = jnp.broadcast_to(bvp.horizon(), (batch,))
        return jax.vmap(shooting.unknowns)(guesses[:, :-1], horizons)
    nodes = guess_nodes(bvp, prepare_guess(bvp, guess, segments), ts)
    if nodes_only:
        return nodes
    return _unknowns_of_nodes(shooting, nodes, None if continuation else batch)


@persistent_jit
def _continuation_in_one_call(shooting: Shooting, root_finder, fixed, dyn, nodes,
                              max_halvings, batch: int, *, predictor, max_steps):
    """A continuation in one chunk and its Solution, as one program: the guess's
    unknowns, the path and the points (`continuation_points`), and `to_solution`.
    (As four programs with the host between them, a short sweep spent a noticeable
    part of its time outside its compiled solves.)"""
    points = continuation_points(shooting, root_finder, fixed, dyn,
                                 shooting.unknowns(nodes[:-1]), max_halvings,
                                 predictor=predictor, max_steps=max_steps)
    return to_solution(shooting, points, dyn, fixed, batch)


@persistent_jit
def _unknowns_of_nodes(shooting: Shooting, nodes, batch: int | None):
    """The unknowns of the node states `nodes`, broadcast to `batch` copies unless
    `None`. (Compiled: op by op, the slicing and reshaping would dispatch many small
    operations per sweep.)"""
    u0 = shooting.unknowns(nodes[:-1])
    return u0 if batch is None else jnp.broadcast_to(u0, (batch,) + u0.shape)


def _raise_if_any_failed(sol: Solution) -> Solution:
    """`tdstar.ShootingError` naming the failed points outside `jit` (the partial
    results attached), equinox's runtime error inside (`throw_if_failed`)."""

    def error():
        converged = np.asarray(sol.converged)
        failed = np.flatnonzero(~converged)
        first = int(failed[0])
        shown = ", ".join(str(i) for i in failed[:10]) + (
            ", ..." if failed.size > 10 else ""
        )
        err = ShootingError(
            f"tdstar.sweep: {failed.size} of {converged.size} points failed (indices "
            f"{shown}). The first, point {first}: "
            f"{RESULTS[result_at(sol.result, first)]}\n"
            "The partial results are attached as `error.solution`; pass "
            "`throw=False` to get them returned. In continuation, try a finer "
            "sequence of values, more `Continuation(max_halvings=...)`, or another "
            "`predictor`."
        )
        err.solution = sol
        return err

    # Inside jit, the first failing point's message (a batch of results has one
    # message per point; equinox raises with the first failing one).
    return throw_if_failed(sol, sol.result, ~sol.converged, error)
