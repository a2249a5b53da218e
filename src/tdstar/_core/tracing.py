"""How tdstar's programs are traced, differentiated and compiled: forward mode over
the non-zero tangents, block Jacobians, functions traced once per shapes, bindings
that `jax.linearize` keeps whole, the per-program XLA options chosen from the
machine, and the test for a top-level call.
"""

import functools as ft
import os
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from .cache import cache_folder, Programs
from .checks import is_traced


def jvp_nonzero(fn, primal, tangent):
    """`jax.jvp(fn, (primal,), (tangent,))[1]` where `None` leaves of `tangent` are
    symbolic zeros, as equinox's `filter_custom_jvp` passes them.

    Only the leaves with a tangent are differentiated; the rest are held fixed.
    """
    return jvp_where_nonzero(fn, primal, tangent)[1]


def jvp_where_nonzero(fn, primal, tangent):
    """`jax.jvp(fn, (primal,), (tangent,))`, `(out, tangent_out)`, with `None` leaves of
    `tangent` held fixed (symbolic zeros, as `jvp_nonzero`)."""
    is_none = lambda t: t is None  # noqa: E731
    diff = jtu.tree_map(
        lambda t, p: None if t is None else p, tangent, primal, is_leaf=is_none
    )
    rest = jtu.tree_map(
        lambda t, p: p if t is None else None, tangent, primal, is_leaf=is_none
    )
    return jax.jvp(lambda d: fn(eqx.combine(d, rest)), (diff,), (tangent,))


# Per-program XLA:CPU options for `tdstar.direct`'s midpoint program, many small
# kernels in loops. XLA orders a program's kernels ("thunks") for concurrency by
# default, so that independent ones may run side by side on its thread pool;
# `SEQUENTIAL` asks for the memory-optimised (sequential) order instead, and
# `ONE_THREAD` turns Eigen's own threads off as well, so that the small kernels run
# on the calling thread. On a machine of two cores that made the program faster
# (BENCHMARKS.md, bench_schedule; the shooting solves, which had the sequential order
# too, gained nothing from it any more and compile with XLA's defaults); where more
# cores are free the concurrency order may pay, so the options are chosen from the
# machine at run time: applied where the process may run on at most two cores, XLA's
# defaults elsewhere. The
# numbers differ at round-off (~6e-14) between the two. TDSTAR_CPU_SCHEDULE in the
# environment overrides the choice ("sequential" or "default"), and a scheduler named
# in the user's XLA_FLAGS is left alone.
SEQUENTIAL = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}
ONE_THREAD = {"xla_cpu_multi_thread_eigen": False}
SCHEDULE_VARIABLE = "TDSTAR_CPU_SCHEDULE"
_SCHEDULES = ("auto", "sequential", "default")


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def sequential_schedule() -> bool:
    """Whether tdstar's programs get the sequential kernel order on this machine:
    `TDSTAR_CPU_SCHEDULE` if set, else whether at most two cores are usable.

    **Raises:** `ValueError` if `TDSTAR_CPU_SCHEDULE` is not one of its values.
    """
    choice = os.environ.get(SCHEDULE_VARIABLE, "auto").strip().lower() or "auto"
    if choice not in _SCHEDULES:
        raise ValueError(
            f"The environment variable {SCHEDULE_VARIABLE} must be one of "
            f"{', '.join(_SCHEDULES)}; it is {choice!r}."
        )
    if choice == "auto":
        return _usable_cores() <= 2
    return choice == "sequential"


@ft.cache
def cpu_compiler_options(one_thread: bool = False) -> dict:
    """The per-program XLA options tdstar compiles its programs with on a CPU:
    `SEQUENTIAL` (and `ONE_THREAD` if `one_thread`) where `sequential_schedule()`,
    this jaxlib accepts them (checked once, on a trivial program), the default
    backend is the CPU, and XLA_FLAGS says nothing of the scheduler (nor, for the
    other, of Eigen's threads); otherwise none."""
    flags = os.environ.get("XLA_FLAGS", "")
    if ("scheduler" in flags or jax.default_backend() != "cpu"
            or not sequential_schedule()):
        return {}
    options = dict(SEQUENTIAL)
    if one_thread and "multi_thread_eigen" not in flags:
        options.update(ONE_THREAD)
    try:
        jax.jit(lambda x: x + 1, compiler_options=options).lower(1.0).compile()
    except Exception:  # an older jax (no `compiler_options`) or XLA (no such option)
        return {} if not one_thread else cpu_compiler_options()
    return options


_PROBE = np.zeros(())


def top_level(*trees) -> bool:
    """Whether a call with the arguments `trees` is a top-level program: none of
    them is traced, and no program is being staged (where one is, an operation even
    on a constant returns a tracer; under `grad` or `vmap` it does not, and a call
    whose arguments are all constants there is compiled as a program of its own)."""
    return not is_traced(trees) and not isinstance(jax.lax.neg(_PROBE),
                                                   jax.core.Tracer)


def scheduled_jit(
    applies: Callable[..., bool], one_thread: bool = False
) -> Callable[[Callable], Callable]:
    """A decorator: `eqx.filter_jit(fn)`, compiled with
    `cpu_compiler_options(one_thread)` when called at the top level with arguments
    for which `applies(*args, **kwargs)`, and kept in tdstar's persistent cache
    (`_core/cache.py`) when called at the top level.

    The options are settled at the first call, not at import (which must not start
    JAX's backends). Under a transformation (a caller's `jax.jit`, `grad`, `vmap`)
    the call is the plain `eqx.filter_jit(fn)`: JAX takes per-program options only for
    a top-level program, and a staged call is compiled with its caller's.
    """

    def decorator(fn: Callable) -> Callable:
        plain = eqx.filter_jit(fn)
        programs = Programs(fn)

        @ft.cache
        def scheduled():
            options = cpu_compiler_options(one_thread)
            return eqx.filter_jit(fn, compiler_options=options) if options else plain

        @ft.wraps(fn)
        def call(*args, **kwargs):
            if not top_level(args, kwargs):
                return plain(*args, **kwargs)
            use = applies(*args, **kwargs)
            jitted = scheduled() if use else plain
            if cache_folder() is None:
                return jitted(*args, **kwargs)
            options = (cpu_compiler_options(one_thread) or None) if use else None
            return programs(plain, options, jitted, args, kwargs)

        return call

    return decorator


def _never(*args, **kwargs) -> bool:
    return False


def persistent_jit(fn: Callable) -> Callable:
    """`eqx.filter_jit(fn)`, whose top-level programs are kept in tdstar's persistent
    cache (`_core/cache.py`; `scheduled_jit` with XLA's default options)."""
    return scheduled_jit(_never)(fn)


class _Static(eqx.Module):
    """The non-array leaves of a call's arguments and their structure, hashable, as
    a static argument of `jax.jit`."""

    leaves: tuple = eqx.field(static=True)
    treedef: Any = eqx.field(static=True)


def traced_once(fn: Callable) -> Callable:
    """`fn`, traced once per structure, non-array values and array shapes of its
    arguments, and inlined into its caller.

    A function that tdstar calls many times while tracing one program (the
    Hamiltonian's vector field in every step, stage residual and stage Jacobian of
    an integrator; the Lagrangian on D^(2) in every block of the direct method), most
    of them under jvp and vmap, is then traced once: JAX transforms the cached
    jaxpr of the call instead of running the user's Python again. `inline=True`
    puts the call's operations into the caller's program, as without it (a call left
    in the program stops XLA fusing across it, which makes flows slower). Where a
    non-array argument cannot be hashed, `fn` is called directly.
    """

    @ft.partial(jax.jit, static_argnums=1, inline=True)
    def call(arrays, static):
        leaves = [a if s is None else s for a, s in zip(arrays, static.leaves)]
        return fn(*jtu.tree_unflatten(static.treedef, leaves))

    @ft.wraps(fn)
    def wrapper(*args):
        leaves, treedef = jtu.tree_flatten(args)
        is_array = [eqx.is_array(x) for x in leaves]
        arrays = [x if a else None for x, a in zip(leaves, is_array)]
        static = _Static(tuple(None if a else x for x, a in zip(leaves, is_array)),
                         treedef)
        try:
            hash(static)
        except TypeError:
            return fn(*args)
        return call(arrays, static)

    return wrapper


@eqx.filter_custom_jvp
def bound_whole(fn, *xs):
    """`fn(*xs)`, which `jax.linearize` binds as one call when every `x` is known.

    The JVP is `fn`'s own (plain autodiff), so this changes no derivative. What it
    changes is the cost of tracing: JAX's linearisation partially evaluates every
    loop of a function it linearises, inputs known or not, but binds a
    `custom_jvp` call with known inputs without looking inside. The shooting
    residual's JVP rule computes each segment's flow and Jacobian from the primal
    alone: bound whole, they are traced once, not once more by the partial
    evaluation. `fn` must be a function of `xs` only (no closed-over arrays).
    """
    return fn(*xs)


@bound_whole.def_jvp
def _bound_whole_jvp(primals, tangents):
    fn, *xs = primals
    _, *t_xs = tangents
    return jvp_where_nonzero(lambda ys: fn(*ys), tuple(xs), tuple(t_xs))


def evaluate_now(jitted, *args, compiler_options=None):
    """`jitted(*args)` for an `eqx.filter_jit` function of concrete arguments,
    computed now as one compiled program, also while a caller is being traced.

    Called plainly inside a trace, a jitted function is staged into the caller; under
    `jax.ensure_compile_time_eval` it runs op by op, each operation compiled as a
    program of its own (a structure sample of `_nonholonomic`: about 60 small
    compiles instead of one). The ahead-of-time path neither stages nor splits, and
    JAX caches its lowering and compilation like a call's.

    `compiler_options` are XLA's, for this program only. The program is kept in
    tdstar's persistent cache (`_core/cache.py`).

    Raises `TypeError` (JAX's) for a traced argument.
    """
    def compiled(*args):
        return jitted.lower(*args).compile(compiler_options)(*args)

    if cache_folder() is None:
        return compiled(*args)
    return _EVALUATED(jitted, compiler_options, compiled, args, {})


_EVALUATED = Programs()




def block_jacobian(flows, x, p, has_aux=False):
    """`flows(x, p)` and its blocks, for independent rows: row `i` of the output
    depends on row `i` of `x` (shape `(k, m)`) and on the shared parameters `p`
    (shape `(l,)`) alone, as segments' end states on their nodes do.

    **Returns:** `(y, blocks)`, `blocks[i] = d y[i] / d (x[i], p)` of shape
    `(k, ..., m + l)`: `m + l` tangents, each pushed through every row at once (row
    `i` of a tangent's image is then exactly column `j` of block `i`), instead of the
    `k (m + l)` a full Jacobian would take. With a `lockstep` integrator the rows
    are stepped together; otherwise `segments` maps over them and each tangent runs
    segment by segment, as `jax.jacfwd` of each segment would. With `has_aux`,
    `flows` returns `(y, aux)` and `(y, blocks, aux)` is returned (`aux` not
    differentiated).
    """
    m = x.shape[1]
    eye = jnp.eye(m + p.shape[0], dtype=x.dtype)

    def column(e):
        return jax.jvp(flows, (x, p), (jnp.broadcast_to(e[:m], x.shape), e[m:]),
                       has_aux=has_aux)

    out_axes = (None, -1, None) if has_aux else (None, -1)
    return jax.vmap(column, out_axes=out_axes)(eye)
