"""Independent solves (the `tdstar.Independent` mode of `tdstar.sweep`), and the
chunking, padding and progress reporting that every mode shares, with the keeping
of finished chunks on an interrupt (`tdstar.SweepInterrupted`).

Independent solves run one after another on each device (`lax.map`) or vectorised
(`jax.vmap`), sharded over the devices with `jax.shard_map`: the batch is padded to a
multiple of the device count and the padding dropped from the result.
"""

import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .._core.checks import is_traced
from .._core.results import RESULTS
from .._core.tracing import persistent_jit
from .._shooting.continuation_newton import ContinuationNewton, identity_lu, solve_point
from .._shooting.point import empty_point, Point
from .progress import AbstractProgressMeter, NoProgressMeter


_BATCH = "batch"  # the mesh axis the sweep is sharded over


def _devices_tuple(devices):
    return None if devices is None else tuple(devices)


class Independent(eqx.Module):
    """Independent solves, every point from its own guess (or one shared guess).

    **Arguments:**

    - `vmap`: `False` (default): the points one after another on each device
        (`lax.map`). `True`: vectorised with `jax.vmap`. A vmapped loop runs until
        its slowest lane ends and turns early exits into run-every-branch selects:
        on a CPU it is several times slower (BENCHMARKS.md); it is meant for
        accelerators.
    - `devices`: the devices to shard the batch over; default (`None`) all of
        `jax.devices()` (every local device, and every host's under
        `jax.distributed`). Each device solves its share with no communication
        (`jax.shard_map`).

    **Raises:** `ValueError` if `vmap` is not a bool, or `devices` is empty or holds
    something other than `jax.Device`s.
    """

    vmap: bool = False
    devices: tuple | None = eqx.field(default=None, converter=_devices_tuple)

    def __check_init__(self):
        if not isinstance(self.vmap, (bool, np.bool_)):
            raise ValueError(f"`vmap` must be a bool; got {self.vmap!r}.")
        if self.devices is not None:
            if not self.devices:
                raise ValueError("`devices` is empty: give at least one device, or "
                                 "`None` for all of `jax.devices()`.")
            for d in self.devices:
                if not isinstance(d, jax.Device):
                    raise ValueError(
                        "`devices` must hold `jax.Device`s (e.g. `jax.devices()[:2]`); "
                        f"got {d!r}."
                    )


# ---------------------------------------------------------------------------------
# Padding, chunks, progress.
# ---------------------------------------------------------------------------------


def pad(tree, size):
    """Pad the leading axis to `size` by repeating the last entry."""

    def pad_leaf(x):
        extra = size - x.shape[0]
        if extra == 0:
            return x
        return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])

    return jtu.tree_map(pad_leaf, tree)


def slice_tree(tree, start, stop):
    # The whole leaf as it is (one chunk, the usual case): no device op to dispatch.
    return jtu.tree_map(
        lambda x: x if start == 0 and stop >= x.shape[0] else x[start:stop], tree)


def _stack(chunks):
    return jtu.tree_map(lambda *xs: jnp.concatenate(xs), *chunks)


class SweepInterrupted(KeyboardInterrupt):
    """Raised by `tdstar.sweep` when it is interrupted (Ctrl-C: a `KeyboardInterrupt`)
    while it runs in several chunks, outside `jax.jit`: the points finished so far
    are kept, as `tdstar.ShootingError` keeps a sweep's partial results.

    A subclass of `KeyboardInterrupt`: `except KeyboardInterrupt` still catches it,
    and uncaught it ends the program as Ctrl-C does.

    The chunks run in order, and the interrupt is looked for between them: the
    chunks finished before it are kept; the one running when it came is kept if it
    had finished, else dropped (a compiled call cannot be stopped half-way: on a CPU
    Python sees the interrupt only when the running chunk returns, and then drops
    that chunk; on an accelerator, whose calls run asynchronously, the sweep returns
    at once and the dropped chunk's computation may run on in the background). A
    sweep in one chunk (no `chunk_size` below the number of points, no progress
    meter) has nothing to keep: its interrupt is left a plain `KeyboardInterrupt`.

    **Attributes:**

    - `solution`: a batched `tdstar.Solution` over every point of the sweep, as
        `tdstar.sweep` would have returned it: the finished points as they were
        solved, the others not converged, with the result
        `RESULTS.sweep_interrupted`, NaN cost, residual and node states (and node
        times, for a free final time), and 0 iterations. With `tdstar.Arclength`,
        `branch.solution`.
    - `finished`: the number of finished points, the first `finished` of the sweep.
    - `branch`: with `tdstar.Arclength`, the `tdstar.Branch` of the points reached,
        as if the branch had ended there (`branch.size == finished`); else `None`.
    """

    solution = None
    finished = 0
    branch = None


def interrupted(finished: int, total: int, branch: bool = False) -> SweepInterrupted:
    """The `SweepInterrupted` of a sweep stopped after `finished` of `total` points
    (of a branch of at most `total`); its `solution` and `branch` are for the
    caller to attach."""
    if branch:
        message = (
            f"tdstar.sweep (tdstar.Arclength) was interrupted after {finished} "
            f"points of the branch (of at most {total}). The branch up to there is "
            "attached as `error.branch` (its Solution also as `error.solution`); to "
            "go on, start another `tdstar.Arclength` from its last point (that "
            "point as `guess`, its parameter value in `args`)."
        )
    else:
        message = (
            f"tdstar.sweep was interrupted after {finished} of {total} points. The "
            "finished points are attached as `error.solution` (the first "
            "`error.finished`; the others have the result "
            "`RESULTS.sweep_interrupted`); to go on, sweep the remaining values, in "
            "continuation with the last converged point as `guess`."
        )
    err = SweepInterrupted(message)
    err.finished = finished
    return err


def chunk_ready(tree) -> bool:
    """Whether every array of `tree` is computed."""
    return all(x.is_ready() for x in jtu.tree_leaves(tree) if isinstance(x, jax.Array))


def wait_until_ready(tree) -> None:
    """Wait for a chunk's results, in short sleeps rather than one blocking call:
    Python runs a Ctrl-C's handler only between its own instructions, so a wait
    inside the runtime would defer the interrupt to the chunk's end. (On a CPU a
    compiled call usually returns finished: nothing to wait for.)"""
    delay = 5e-5
    while not chunk_ready(tree):
        time.sleep(delay)
        delay = min(2 * delay, 2e-3)  # a chunk's end is seen within 2 ms


def unfinished(placeholder: Point, count: int) -> Point:
    """`count` points that an interrupt left unsolved, shaped as the unbatched
    `placeholder` (e.g. `empty_point`): NaN unknowns, cost, residual and end state,
    0 iterations, the result `RESULTS.sweep_interrupted`."""

    def fill(x, value):
        return jnp.full((count,) + jnp.shape(x), value, jnp.result_type(x))

    return Point(
        u=fill(placeholder.u, jnp.nan),
        result=jtu.tree_map(lambda code: fill(code, code),
                            RESULTS.sweep_interrupted),
        iterations=fill(placeholder.iterations, 0),
        residual=fill(placeholder.residual, jnp.nan),
        cost=fill(placeholder.cost, jnp.nan), end=fill(placeholder.end, jnp.nan),
    )


def in_chunks(run, batch: int, chunk_size: int,
              progress_meter: AbstractProgressMeter, placeholder) -> Point:
    """`run(start, stop)` over the chunks of the batch (each result possibly padded),
    reporting to the progress meter; the points, stacked and unpadded.

    **Raises:** `SweepInterrupted` on a `KeyboardInterrupt` when there are several
    chunks, outside `jax.jit`. Its `solution` here is the batch of points: the
    finished ones, then `unfinished(placeholder(), ...)` for the rest (the caller
    makes them a Solution); `placeholder`, `() -> Point`: one point of the right
    shapes, made only then.
    """
    chunks = []
    state = progress_meter.init(batch, "tdstar.sweep")
    several = batch > chunk_size
    start = stop = 0
    points = None  # the running chunk's, once its call has returned
    try:
        for start in range(0, batch, chunk_size):
            stop = min(start + chunk_size, batch)
            points = None
            points = run(start, stop)
            traced = is_traced(points)
            if several and not traced:
                # Each chunk waited for, so that an interrupt finds the finished ones
                # finished (a chain of asynchronous calls would return at once, and
                # the interrupt come after the sweep).
                wait_until_ready(points)
            if jnp.shape(points.cost)[0] != stop - start:
                points = slice_tree(points, 0, stop - start)
            chunks.append(points)
            # Inside a user's `jax.jit` the points are traced: a meter runs on the
            # host between compiled chunks, so there it reports nothing. (Nor is
            # anything counted for the default meter: the count waits for the
            # chunk's results.)
            if not traced and not isinstance(progress_meter, NoProgressMeter):
                state = progress_meter.update(
                    state, stop - start,
                    int(np.sum(np.asarray(points.result != RESULTS.successful))),
                )
    except KeyboardInterrupt as e:
        progress_meter.close(state)
        if not several or is_traced((chunks, points)):
            raise
        done = sum(int(jnp.shape(c.cost)[0]) for c in chunks)
        if points is not None and done == start and chunk_ready(points):
            # The running chunk had finished, but was not kept yet.
            chunks.append(slice_tree(points, 0, stop - start))
            done = stop
        err = interrupted(done, batch)
        err.solution = _stack(chunks + [unfinished(placeholder(), batch - done)])
        raise err from e
    progress_meter.close(state)
    return chunks[0] if len(chunks) == 1 else _stack(chunks)


# ---------------------------------------------------------------------------------
# Independent solves: map or vmap, sharded over devices.
# ---------------------------------------------------------------------------------


def _independent_point(shooting, root_finder, u0, args, max_steps,
                       vmap=False) -> Point:
    # A cold start: no Jacobian to carry, and no rejection of slowly contracting
    # steps (Newton from a user's guess may well need a few).
    carried = (*identity_lu(u0.shape[0]), False)
    point, _, _ = solve_point(shooting, root_finder, u0, args, carried, False,
                              max_steps, branchless=vmap)
    return point


def _local(shooting, root_finder, fixed, max_steps, vmap, u0, dyn):
    def one(u, d):
        return _independent_point(shooting, root_finder, u, eqx.combine(d, fixed),
                                  max_steps, vmap)

    if vmap:
        return jax.vmap(one)(u0, dyn)
    return jax.lax.map(lambda x: one(*x), (u0, dyn))


@persistent_jit
def _independent(shooting, root_finder, fixed, u0, dyn, *, max_steps, vmap, mesh):
    # `u0` is always a batch (one guess is broadcast), so that one guess or many use
    # the same compiled program.
    if mesh is None:
        return _local(shooting, root_finder, fixed, max_steps, vmap, u0, dyn)
    # `shard_map`, not the SPMD partitioner: each device runs its own points with no
    # communication at all (partitioned, the batched while loops would all-reduce
    # their predicates at every iteration). shard_map takes arrays only, split into
    # what is replicated and what is split over the batch axis; the static parts
    # (the Hamiltonian's code, the integrator's configuration) are closed over.
    rep_dynamic, rep_static = eqx.partition((shooting, root_finder, fixed),
                                            eqx.is_array)

    def body(rep_dynamic, u0, dyn):
        shooting_, root_finder_, fixed_ = eqx.combine(rep_dynamic, rep_static)
        return _local(shooting_, root_finder_, fixed_, max_steps, vmap, u0, dyn)

    split = PartitionSpec(_BATCH)
    return jax.shard_map(
        body, mesh=mesh, in_specs=(PartitionSpec(), split, split), out_specs=split,
        check_vma=False,
    )(rep_dynamic, u0, dyn)


def check_devices(mode: Independent, root_finder) -> list:
    """The devices a sweep in `mode` runs on.

    **Raises:** `ValueError` for an optimistix `root_finder` on several devices.
    """
    devices = list(jax.devices() if mode.devices is None else mode.devices)
    if len(devices) > 1 and not isinstance(root_finder, ContinuationNewton):
        # lineax's structure checks reject the shapes of `jax.shard_map`'s manual mesh
        # (lineax issue #185, open for lineax 0.1 with jax 0.10), and every optimistix
        # root finder solves its linear systems with lineax.
        raise ValueError(
            f"`root_finder` {type(root_finder).__name__} (optimistix, through lineax) "
            f"cannot run sharded over {len(devices)} devices with this lineax version: "
            "use the default `tdstar.ContinuationNewton()`, or "
            "`tdstar.Independent(devices=[one device])`."
        )
    return devices


def run_independent(mode: Independent, shooting, root_finder, fixed, dyn, u0, batch,
                    chunk_size, progress_meter, max_steps) -> Point:
    """The points of independent solves from the batch of unknowns `u0`."""
    devices = check_devices(mode, root_finder)
    mesh = Mesh(np.asarray(devices), (_BATCH,)) if len(devices) > 1 else None
    per_call = math.ceil(chunk_size / len(devices)) * len(devices)

    def run(start, stop):
        chunk_dyn = pad(slice_tree(dyn, start, stop), per_call)
        chunk_u0 = pad(u0[start:stop], per_call)
        if mesh is not None and not is_traced((chunk_dyn, chunk_u0)):
            # Built shard by shard from the (identical) values every process holds, so
            # that under `jax.distributed` each process places only its own devices'
            # shards of the global batch.
            split = NamedSharding(mesh, PartitionSpec(_BATCH))
            chunk_dyn, chunk_u0 = jtu.tree_map(
                lambda x: jax.make_array_from_callback(
                    x.shape, split, lambda index, x=np.asarray(x): x[index]
                ),
                (chunk_dyn, chunk_u0),
            )
        return _independent(shooting, root_finder, fixed, chunk_u0, chunk_dyn,
                            max_steps=max_steps, vmap=bool(mode.vmap), mesh=mesh)

    return in_chunks(run, batch, chunk_size, progress_meter,
                     lambda: empty_point(shooting, u0.shape[1]))
