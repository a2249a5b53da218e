"""Guesses for the shooting solver, all turned into node states outside `jax.jit`.

Whatever the user gives (nothing, a path, a previous Solution, an array), the
compiled solve only ever sees an array of node states, so that the kind of guess never
changes the compiled program.
"""


import functools as ft

import jax
import jax.numpy as jnp
import numpy as np

from .._core.checks import check_float, is_traced
from .._core.grids import linear_path, uniform_grid
from .bvp import BVP, node_times
from .solution import Solution


def _default_guess(bvp: BVP, ts):
    """Linear interpolation of the prescribed (q, y) between the ends; zero costates.

    A component free at one end takes the other end's value (zero if free at both).
    """
    ham = bvp.hamiltonian
    n = bvp.n

    def end_data(end):
        if end is None:
            return np.zeros(n, bool), np.zeros(n)
        return end._masks(ham.nq, ham.ny, "end"), end._values(ham.nq, ham.ny)

    m0, v0 = end_data(bvp.start)
    m1, v1 = end_data(bvp.end)
    states, _ = linear_path(m0, v0, m1, v1, ts, bvp.t0, bvp.horizon())
    xp = np if isinstance(states, np.ndarray) else jnp
    return jnp.asarray(xp.concatenate([states, xp.zeros_like(states)], axis=1))


def guess_horizon(bvp: BVP, guess):
    """The horizon a free final time's solve starts from: a (single) Solution's own,
    `ts[-1] - ts[0]` (a warm start carries `T`), else the `FreeTime` guess. For a
    fixed time, `t1 - t0`."""
    if bvp.free_time and isinstance(guess, Solution) and jnp.ndim(guess.ts) == 1:
        # (In numpy when concrete: one copy to the host, not three device ops.)
        ts = guess.ts if is_traced(guess.ts) else np.asarray(guess.ts)
        return ts[-1] - ts[0]
    return bvp.horizon()


def prepare_guess(bvp: BVP, guess, segments):
    """The node states of any kind of guess, shape `(segments + 1, 2 (nq + ny))`.

    Evaluated here, outside the jitted solve (a callable path vmapped over the node
    times, a Solution on another grid by its own jitted `states`), so that
    `compiled_solve` always receives an array: a new lambda, `functools.partial` or
    Solution as guess does not change the compiled program. Inside a user's `jit`
    (traced times, guess or args) the same code is traced into the caller's program.

    **Raises:** `ValueError` for a guess of the wrong kind, shape or state size.
    """
    checked = _checked_guess(bvp, guess, segments)
    if isinstance(checked, (np.ndarray, jax.Array)):
        return checked  # node states already (no node times needed)
    return guess_nodes(bvp, checked, node_times(bvp, segments))


def _checked_guess(bvp: BVP, guess, segments):
    """Check the guess in Python and reduce a Solution to node states where it can.

    Returns `None`, a callable, an array of node states, or a Solution to evaluate.
    """
    n2 = 2 * bvp.n
    if guess is None or (callable(guess) and not isinstance(guess, Solution)):
        return guess
    if isinstance(guess, Solution):
        if jnp.ndim(guess.zs) == 3:
            raise ValueError(
                "`guess` is a batch of Solutions (from `tdstar.sweep`, node states of "
                f"shape {jnp.shape(guess.zs)}): `tdstar.solve` takes one, e.g. "
                "`jax.tree_util.tree_map(lambda x: x[i], sol)`."
            )
        if jnp.ndim(guess.zs) != 2 or jnp.shape(guess.zs)[1] != n2:
            raise ValueError(
                "`guess` is a Solution with node states of shape "
                f"{jnp.shape(guess.zs)}, but this problem's states have size "
                f"2 (nq + ny) = {n2} (nq={bvp.hamiltonian.nq}, "
                f"ny={bvp.hamiltonian.ny}): it was solved for another system."
            )
        evaluable = guess.hamiltonian is not None and guess.integrator is not None
        if bvp.free_time:
            # The Solution on its own horizon (`guess_horizon`), from its own start:
            # its nodes as they are, or evaluated at the same fractions of it.
            if guess.zs.shape == (segments + 1, n2) or not evaluable:
                if guess.zs.shape != (segments + 1, n2):
                    raise ValueError(
                        f"`guess` is a Solution on {guess.zs.shape[0] - 1} segments "
                        "without a Hamiltonian, so it cannot be evaluated on "
                        f"{segments} segments: load it with `tdstar.load(path, "
                        "hamiltonian)`, or solve with the same `segments`."
                    )
                return guess.zs
            gts = guess.ts if is_traced(guess.ts) else np.asarray(guess.ts)
            ts = uniform_grid(gts[0], gts[-1] - gts[0], segments)
            at_nodes = _nodes_at(guess, ts)
            return guess.states(ts) if at_nodes is None else at_nodes
        try:
            ts = np.asarray(node_times(bvp, segments))
        except (TypeError, jax.errors.ConcretizationTypeError):
            ts = None  # traced times (inside a user's jit)
        if guess.zs.shape == (segments + 1, n2) and (ts is None or not evaluable):
            return guess.zs  # the same segment count: its nodes as they are
        if evaluable:
            # Its nodes where they are this solve's (the same grid, or a finer one
            # that contains it), else dense output (traced: in the caller's program).
            at_nodes = None if ts is None else _nodes_at(guess, ts)
            return guess if at_nodes is None else at_nodes
        raise ValueError(
            f"`guess` is a Solution on {guess.zs.shape[0] - 1} segments without a "
            f"Hamiltonian, so it cannot be evaluated on {segments} segments: load it "
            "with `tdstar.load(path, hamiltonian)`, or solve with the same `segments`."
        )
    shape = np.shape(guess)
    if shape != (segments + 1, n2):
        raise ValueError(
            f"An array `guess` must hold the node states, shape (segments + 1, "
            f"2 (nq + ny)) = ({segments + 1}, {n2}); got shape {shape}."
        )
    return check_float("guess", guess)


def _nodes_at(sol: Solution, ts):
    """`sol`'s node states at the times `ts` where every one of them is a node of
    `sol` (to round-off), else `None`.

    The usual warm starts ask for exactly that: a direct solution seeding shooting (its
    nodes a multiple of the segments), a Solution on a finer grid. Read off the nodes,
    the guess needs no dense output, whose compilation (a vmapped segment flow) costs
    far more than the solve it seeds. Dense output at a node returns the node state,
    so the guess is the same. Traced values: `None`.
    """
    try:
        ts = np.asarray(ts, dtype=float)
        nodes = np.asarray(sol.ts, dtype=float)
        zs = np.asarray(sol.zs)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return None
    k = np.clip(np.searchsorted(nodes, ts), 0, nodes.size - 1)
    left = np.clip(k - 1, 0, nodes.size - 1)
    k = np.where(np.abs(nodes[left] - ts) < np.abs(nodes[k] - ts), left, k)
    # Node times computed two ways (t0 + T k / N against t0 + T j / M) differ by a
    # few ulps of the interval.
    scale = np.finfo(float).eps * 16 * max(1.0, np.max(np.abs(nodes)))
    if not np.all(np.abs(nodes[k] - ts) <= scale):
        return None
    return jnp.asarray(zs[k])


@ft.partial(jax.jit, static_argnums=0)
def _jitted_path(path, ts):
    return jax.vmap(path)(ts)


def _path_on_nodes(path, ts):
    """A path evaluated on the node times, as one small compiled program cached per
    path function: evaluated op by op, a path written with `jax.jacfwd` or
    `jax.grad` dispatches each of its many operations on every solve (and compiles
    each of its primitives on the first). A new function compiles only this small
    program, never the solve. Paths that cannot be hashed are evaluated op by op."""
    try:
        hash(path)
    except TypeError:
        return jax.vmap(path)(ts)
    return _jitted_path(path, ts)


def guess_nodes(bvp: BVP, guess, ts):
    """The node states at times `ts` from a checked guess of any kind.

    `guess` is `None` (the default guess), a callable path, a Solution or an array of
    node states (returned as it is); `tdstar.solve` and `tdstar.sweep` call it
    outside their jitted solves, through `prepare_guess`.
    """
    ham = bvp.hamiltonian
    if guess is None:
        return _default_guess(bvp, ts)
    if isinstance(guess, Solution):
        return guess.states(ts)
    if callable(guess):
        parts = _path_on_nodes(guess, ts)
        if not isinstance(parts, tuple) or len(parts) not in (2, 4):
            raise ValueError(
                "A callable `guess` must map t to `(q, y)` or `(q, y, pq, py)`; it "
                f"returned {type(parts).__name__}"
                + (f" of length {len(parts)}." if isinstance(parts, tuple) else ".")
            )
        shapes = [(ham.nq,), (ham.ny,), (ham.nq,), (ham.ny,)]
        names = ["q", "y", "pq", "py"]
        for name, part, shape in zip(names, parts, shapes):
            if jnp.shape(part)[1:] != shape:
                raise ValueError(
                    f"`guess(t)` must return {name} of shape {shape}; got shape "
                    f"{jnp.shape(part)[1:]}."
                )
        parts = [jnp.asarray(p, dtype=float) for p in parts]
        if len(parts) == 2:
            parts = parts + [jnp.zeros_like(parts[0]), jnp.zeros_like(parts[1])]
        return jnp.concatenate(parts, axis=1)
    return jnp.asarray(guess)


