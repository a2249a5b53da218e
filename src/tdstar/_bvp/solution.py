"""The `Solution` of a boundary-value problem: an extremal, how it was found, its
cost; dense output, and saving to and loading from `.npz` files."""

import json
import os
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._core.checks import is_traced
from .._core.results import result_code, result_from_code, RESULTS
from .._core.tracing import persistent_jit, top_level
from .._integrators.integrate import AbstractIntegrator
from .._model.hamiltonian import Hamiltonian
from . import files


class Solution(eqx.Module):
    """The result of `tdstar.solve`: an extremal, how it was found, and its cost.

    **Attributes:**

    - `converged`: whether the solve succeeded (a boolean array: per point in a sweep).
    - `result`: a `tdstar.RESULTS` item; `tdstar.RESULTS[sol.result]` is its message.
    - `iterations`: the number of Newton (or other root-finder) iterations.
    - `residual`: the max norm of the final shooting residual (continuity and boundary
        conditions).
    - `cost`: the integral of `hamiltonian.lagrangian` along the extremal, integrated
        with the same integrator and steps as the trajectory.
    - `ts`: the node times, shape `(segments + 1,)`; for a free final time
        (`tdstar.FreeTime`), `t0 + s_k T` with the solved horizon `T`.
    - `zs`: the states at the nodes, shape `(segments + 1, 2 (nq + ny))`; the last is
        the end of the last segment's flow. (When the root finder ends on a
        non-finite step, these and `residual`, `cost` are at its last finite point,
        where `result` found the cause.)
    - `hamiltonian`, `args`, `integrator`, `steps`: what produced it, so that
        `evaluate` can re-integrate (the Hamiltonian is absent after `tdstar.load`
        without one, and so is an integrator that the file cannot rebuild).
    - `conjugate_times`: with `tdstar.solve(..., check_second_order=True)`, the
        conjugate times on `(t0, t1]` that `tdstar.conjugate_points` finds (empty if
        none); `None` when not checked (and after `tdstar.load`: it is not saved).
    - `locally_optimal`: with `check_second_order=True`, the verdict of
        `tdstar.conjugate_points`: the strong Legendre condition holds along the path,
        no conjugate time on `(t0, t1]`, and the fields' flows succeeded (a strict
        local minimum for fixed ends; docs/second_order.md); `None` when not checked
        (not saved either), and when the test does not apply (a Legendre condition
        or Jacobi fields that are degenerate along the extremal; `conjugate_times`
        is then empty, and `tdstar.conjugate_points(bvp, sol).verdict` says why).
        An empty `conjugate_times` alone is not the verdict: a path that violates
        the Legendre condition has none and is no minimum.
    - `cost_error`: from `tdstar.solve`, an estimate of the discretisation error
        `|cost - exact cost|` of `cost` (the integrator's error, not the residual's):
        the segments flowed again from the solved nodes on twice the steps, their
        cost corrected to first order for the defects at the nodes
        (src/tdstar/_shooting/cost_error.py); per point for `tdstar.sweep`. `None`
        where not estimated (`tdstar.direct`, `tdstar.multi_arc`, after
        `tdstar.load`).
    """

    converged: Bool[Array, ""]
    result: RESULTS
    iterations: Int[Array, ""]
    residual: Float[Array, ""]
    cost: Float[Array, ""]
    ts: Float[Array, " N1"]
    zs: Float[Array, "N1 n2"]
    hamiltonian: Hamiltonian | None = None
    args: Any = None
    integrator: AbstractIntegrator | None = eqx.field(static=True, default=None)
    steps: int | None = eqx.field(static=True, default=None)
    conjugate_times: Float[Array, " m"] | None = None
    locally_optimal: Bool[Array, ""] | None = None
    cost_error: Float[Array, ""] | None = None

    @property
    def t1(self) -> Float[Array, ""]:
        """The final time `ts[-1]` (for a free final time, the one solved for; per
        point for a sweep)."""
        return self.ts[..., -1]

    def evaluate(self, t):
        """The extremal `(q, y, pq, py)` at time(s) `t` (scalar or 1-D array).

        Dense output by re-integration from the nearest node on the left, with the
        solve's integrator (for fixed-step integrators, `steps` steps over the partial
        segment, so at least the solve's accuracy).

        **Raises:** `ValueError` if this Solution has no Hamiltonian (loaded without
        one) or `t` has more than one dimension.
        """
        if self.hamiltonian is None:
            raise ValueError(
                "This Solution has no Hamiltonian (loaded with `tdstar.load(path)`): "
                "use `tdstar.load(path, hamiltonian)` to evaluate it."
            )
        t = _times(t)
        if t.ndim > 1:
            raise ValueError(f"`t` must be a scalar or 1-D; got shape {t.shape}.")
        nq, ny = self.hamiltonian.nq, self.hamiltonian.ny
        z = _in_chunks(_evaluate, self, t)
        # The split on the host where `z` is (`_in_chunks`): slicing a JAX array
        # eagerly compiles a program per shape.
        parts = (z[..., :nq], z[..., nq : nq + ny], z[..., nq + ny : 2 * nq + ny],
                 z[..., 2 * nq + ny :])
        return tuple(_to_jax(p) for p in parts)

    def states(self, t) -> Float[Array, "... n2"]:
        """The flat states `z(t)` (same as `evaluate`, not split)."""
        return _to_jax(_in_chunks(_evaluate, self, _times(t)))

    def __getitem__(self, i) -> "Solution":
        """Point `i` (an int, a slice or an index array) of a batch of solutions
        (from `tdstar.sweep`): every array of the batch carries its leading axis.

        **Arguments:**

        - `i`: as numpy indexes an array of the batch's shape: negative ints count
            from the end, slices and boolean masks select. A traced `i` (inside
            `jax.jit`) follows JAX's rules instead: clamped into range.

        **Returns:** the Solution of point `i` (a batch again for a slice or an
        array).

        **Raises:** `ValueError` for a single (unbatched) Solution; `IndexError` for
        an index out of range (`i >= len` or `i < -len`), as numpy.
        """
        batch = jnp.shape(self.converged)
        if not batch:
            raise ValueError("This Solution is not a batch (from `tdstar.sweep`).")
        if not is_traced(i):
            # numpy's rules on an array of the batch's shape: an index out of range
            # (beyond -len, too) raises, where indexing a JAX array would clamp it
            # (`result[10]` of 5 points would be point 4).
            try:
                np.empty(batch, dtype=np.bool_)[jax.tree_util.tree_map(
                    lambda x: np.asarray(x) if isinstance(x, jax.Array) else x, i)]
            except IndexError as e:
                raise IndexError(
                    f"Index {i!r:.60} is out of range for this batch of {batch[0]} "
                    f"Solutions (from `tdstar.sweep`): {e}."
                ) from None
        return jax.tree_util.tree_map(lambda x: x[i] if eqx.is_array(x) else x, self)

    def controls(self, t) -> Float[Array, "... ny"]:
        """The optimal controls `u(t)` along the extremal (scalar or 1-D `t`), from
        the Hamiltonian's `optimal_controls`.

        **Raises:** `ValueError` if the Hamiltonian has no `optimal_controls_fn`.
        """
        return self._along("optimal_controls", t)

    def switching(self, t) -> Float[Array, "... ny"]:
        """The switching function `sigma(t)` of bounded controls along the extremal:
        zero where no bound is active, `> 0` where `u_max` is and `< 0` where `u_min`
        is (`tdstar.OptimalControlProblem(..., bounds=...)`).

        **Raises:** `ValueError` if the Hamiltonian has no `switching_fn`.
        """
        return self._along("switching", t)

    def _along(self, method, t):
        return _to_jax(_in_chunks(_along, self, _times(t), method))

    def save(self, path) -> None:
        """Save to an `.npz` file (`.npz` is appended if `path` lacks it); every array
        round-trips bit for bit.

        The Hamiltonian (a function) is not saved: pass it to
        `tdstar.load(path, hamiltonian)`, which checks it against a fingerprint saved
        here: its value and gradient at the saved nodes, with the saved `args`.
        `args` may be any pytree of arrays built from dicts with string keys, lists,
        tuples and `None`; its structure is stored as JSON beside the arrays (no
        pickling), so it loads back exactly. The integrator is described in the file
        and rebuilt by `load` where the description determines it (see there); every
        field has a checksum, so that `load` refuses a file altered since.

        The write is atomic: into a temporary file in the same folder, then renamed
        over `path`, so that a write that fails (a full disk, an interrupt) leaves an
        existing file at `path` as it was, and no temporary file behind.

        **Arguments:**

        - `path`: the file, a `str` or `os.PathLike`.

        **Raises:** `ValueError` for `args` with anything else in it (a string, a
        function, another object), naming where it sits in `args` (nothing is
        written then); `OSError` from the file system, with any old file intact.
        """
        files.write_atomically(path, solution_arrays(self))


def solution_arrays(sol: Solution) -> dict:
    """The fields of `sol`'s file, as `Solution.save` writes them (digest included;
    also the part of a `tdstar.ConstrainedSolution`'s file that holds each arc).

    **Raises:** `ValueError` for `args` that cannot be saved (`Solution.save`).
    """
    arrays = dict(
        converged=np.asarray(sol.converged),
        result=np.asarray(result_code(sol.result)),
        iterations=np.asarray(sol.iterations),
        residual=np.asarray(sol.residual),
        cost=np.asarray(sol.cost),
        ts=np.asarray(sol.ts),
        zs=np.asarray(sol.zs),
        steps=np.asarray(-1 if sol.steps is None else sol.steps),
        integrator=np.asarray(json.dumps(files.describe_integrator(sol.integrator))),
    )
    leaves = []
    tree = files.encode_args(sol.args, "args", leaves)
    arrays["format"] = np.asarray(files.FORMAT)
    arrays["args_tree"] = np.asarray(json.dumps(tree))
    for i, leaf in enumerate(leaves):
        arrays[f"args.{i}"] = leaf
    if sol.hamiltonian is not None:
        arrays.update(files.fingerprint(sol.hamiltonian, sol.zs, sol.args))
    arrays["digest"] = files.digests(arrays)
    return arrays


class AlongArcs(eqx.Module):
    """Evaluation along an extremal made of arcs, each a `tdstar.Solution` (`arcs`),
    with the times between them (`_breaks`): `tdstar.Arcs`' switching times,
    `tdstar.ConstrainedSolution`'s touch times. At a break, the arc after it."""

    def _per_arc(self, method: str, t):
        """Each arc's `Solution.<method>` at the times `t` (scalar or 1-D) that lie on
        it: concrete times are split between the arcs (each arc evaluated only on its
        own: a barrier arc's flow may not extend past its ends), traced ones
        evaluated on every arc and selected."""
        t = jnp.asarray(t, dtype=float)
        ts = jnp.atleast_1d(t)
        breaks = self._breaks
        if is_traced((ts, breaks)):
            k = jnp.searchsorted(breaks, ts, side="right")
            values = jnp.stack([getattr(arc, method)(ts) for arc in self.arcs])
            out = jnp.take_along_axis(values, k[None, :, None], axis=0)[0]
        else:
            ts_np = np.asarray(ts)
            k = np.searchsorted(np.asarray(breaks), ts_np, side="right")
            parts = {j: np.asarray(getattr(self.arcs[j], method)(
                jnp.asarray(ts_np[k == j]))) for j in np.unique(k)}
            width = next(iter(parts.values())).shape[-1]
            out = np.empty((ts_np.shape[0], width))
            for j, values in parts.items():
                out[k == j] = values
            out = jnp.asarray(out)
        return out[0] if t.ndim == 0 else out

    def states(self, t) -> Float[Array, "... n2"]:
        """The flat states `z(t)` (scalar or 1-D `t`), each from its own arc."""
        return self._per_arc("states", t)

    def evaluate(self, t):
        """`(q, y, pq, py)` at `t` (scalar or 1-D), split as `tdstar.Solution` does."""
        h = self.arcs[0].hamiltonian
        z = self.states(t)
        if jnp.ndim(t) == 0:
            return h.split(z)
        return tuple(jax.vmap(h.split)(z))

    def controls(self, t) -> Float[Array, "... ny"]:
        """The controls `u(t)`, each from its own arc (at their bounds or interior,
        as `tdstar.Arcs`' structure says)."""
        return self._per_arc("controls", t)


def _times(t):
    """The times asked for, float64: a numpy array where concrete (no JAX dispatch),
    else the traced array."""
    if is_traced(t):
        return jnp.asarray(t, dtype=float)
    return np.asarray(t, dtype=float)


def _to_jax(x):
    """A JAX array of `x`; a numpy array by `jax.device_put` (`jnp.asarray` compiles a
    program per new shape)."""
    return jax.device_put(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x


# Dense output at the top level runs `CHUNK` times at a time through one compiled
# program, whatever number of times is asked for: a program per number of times
# compiled for a second or more at each new length (issue 31). In the program, a
# loop over the batches of `BATCH` times that hold the times asked for (its trip
# count is an argument), each batch a vmap as before: a single time costs a batch's
# flows, not a chunk's, and each time is computed alone, so that its value does not
# depend on the others (the same as one vmap over all the times; tests/
# test_compile_once.py).
CHUNK = 64
BATCH = 8


def _in_chunks(fn, sol: Solution, t, *rest):
    """The values at the times `t` (a scalar or 1-D) of `fn(sol, times, *rest)`, a
    vmap over `times` (`_evaluate`, `_along`): the scalar's value, or the values
    stacked along the first axis.

    At the top level, `_in_batches` on each chunk, dispatched one by one and put
    together on the host (a numpy array: an eager concatenation or slice of JAX
    arrays would compile a program per length). Inside a transformation, the caller
    compiles its own program: `fn` on all the times in it, as before.
    """
    scalar = t.ndim == 0
    t = t.reshape(-1)
    if not top_level(sol, t):
        out = fn(sol, t, *rest)
        return out[0] if scalar else out
    n = t.shape[0]
    chunks = max(1, -(-n // CHUNK))
    # Padded with a time asked for (within the interval: the padding costs no more
    # than the rest), in the last batch only.
    last = t[-1] if n else np.asarray(sol.ts)[0]
    t = np.concatenate([t, np.full(chunks * CHUNK - n, last)])
    outs = [_in_batches(sol, t[i * CHUNK : (i + 1) * CHUNK],
                        np.asarray(min(CHUNK, n - i * CHUNK)), fn, *rest)
            for i in range(chunks)]
    out = np.concatenate([np.asarray(o) for o in outs])[:n]
    return out[0] if scalar else out


@persistent_jit
def _in_batches(sol: Solution, t, n, fn, *rest):
    """`fn(sol, times, *rest)` on the first `n` (traced) of the `CHUNK` times `t`, a
    batch of `BATCH` at a time; the rows past the batches that hold them are zeros."""
    batches = t.reshape(CHUNK // BATCH, BATCH)
    shape = jax.eval_shape(lambda b: fn(sol, b, *rest), batches[0])
    out = jnp.zeros((CHUNK // BATCH, *shape.shape), shape.dtype)
    out = jax.lax.fori_loop(
        0, (n + BATCH - 1) // BATCH,
        lambda i, out: out.at[i].set(fn(sol, batches[i], *rest)), out)
    return out.reshape(CHUNK, *shape.shape[1:])


@persistent_jit
def _along(sol: Solution, t, method: str):
    """The states at the times `t` and the Hamiltonian's `method` at them, in one
    program (an eager vmap would be dispatched op by op)."""
    z = _evaluate(sol, t)
    return jax.vmap(lambda z_: getattr(sol.hamiltonian, method)(z_, sol.args))(z)


@persistent_jit
def _evaluate(sol: Solution, t):
    """The states at the times `t` (1-D), each integrated from the node on its left."""
    ts = sol.ts
    k = jnp.clip(jnp.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)

    def one(k, t):
        z, _, _ = sol.integrator.segment(
            sol.hamiltonian, sol.zs[k], ts[k], t, sol.args, sol.steps
        )
        return z

    return jax.vmap(one)(k, t)


def load(
    path, hamiltonian: Hamiltonian | None = None, *,
    integrator: AbstractIntegrator | None = None,
) -> Solution:
    """Load a `Solution` saved with `Solution.save`.

    As `equinox.tree_deserialise_leaves` takes the part of a model that a file cannot
    hold, `load` takes the Hamiltonian (a function) and checks it, instead of
    trusting it: `load(path)` gives the saved arrays without a Hamiltonian, for every
    integrator; `load(path, hamiltonian)` gives a Solution that `evaluate` can
    re-integrate (with its integrator), or raises: it never drops the Hamiltonian
    given.

    **Arguments:**

    - `path`: the `.npz` file (`.npz` may be left off, as `save` allows).
    - `hamiltonian`: the Hamiltonian it was solved for; needed for `evaluate`,
        `controls`, `sensitivity` and warm starts onto another grid. It is checked
        against the fingerprint in the file: its value and gradient at the saved
        nodes, with the saved `args`, must agree with those saved to `1e-9` of the
        size of its terms there (the largest of `|H|`, `|dH|` and `sum_i |z_i dH_i|`
        over the nodes of a point: a few ulps of that are the round-off of the same
        function compiled elsewhere). Without it, the node states still serve as a
        guess on the same grid.
    - `integrator`: the integrator it was solved with, needed only where the file
        cannot rebuild it: `tdstar.GaussLegendre`, `tdstar.SymplecticEuler`,
        `tdstar.RungeKutta` and `tdstar.Adaptive` with a diffrax solver built with
        its defaults (`diffrax.Tsit5()`) are rebuilt; a solver with other settings
        and an integrator of your own are recorded by their type only, and must be
        passed. One passed is checked against the file's (the whole description, or
        the type where only that is recorded).

    **Returns:** the `Solution`, its arrays (and `args`, structure included) equal
    bit for bit to those saved. For a batch (a sweep), the Hamiltonian's arrays are
    given the batch's leading axes, as `tdstar.sweep` gives them, so that `sol[i]` is
    point `i` with its Hamiltonian.

    **Raises:** `ValueError`, naming the file (and the field), for a file that is not
    a tdstar solution (another `.npz`, an `.npy`, a truncated or damaged file); for a
    field that `Solution.save` does not write (a wrong dtype or shape, `zs` that does
    not match `ts`, `steps` beyond `2**20`, an `args_tree` or `integrator` that does
    not parse, a result code that is not one of `tdstar.RESULTS`), that contradicts
    another (`converged` against `result`, a converged solve with a non-finite
    `residual`, `cost`, `ts` or `zs`) or that does not match its checksum (altered
    after saving); for a `hamiltonian` of another state size or that differs from the
    fingerprint, or given for a file without one (saved from a Solution without a
    Hamiltonian, or by tdstar before the fingerprint: load it without one and solve
    again with it as the guess); for a Hamiltonian without the `integrator` the file
    cannot rebuild, or an `integrator` that is not the file's.
    """
    path = os.fspath(path)
    if not os.path.exists(path) and os.path.exists(path + ".npz"):
        path = path + ".npz"
    return solution_from_arrays(path, files.read_arrays(path), hamiltonian,
                                integrator)


def solution_from_arrays(path: str, data: dict, hamiltonian, integrator) -> Solution:
    """`tdstar.load`'s Solution from the fields `data` of a file (all its checks;
    `path` names the file, or the part of one, in its errors)."""
    legacy, description, rebuilt, args_tree = files.check_fields(path, data)
    args = files.decode_args(args_tree, data)
    if integrator is not None:
        if not isinstance(integrator, AbstractIntegrator):
            raise ValueError(
                f"`integrator` must be a tdstar integrator; got "
                f"{type(integrator).__name__}."
            )
        files.check_integrator_given(integrator, description, repr(path))
        rebuilt = integrator
    zs = data["zs"]
    batch = zs.shape[:-2]
    if hamiltonian is not None:
        if not isinstance(hamiltonian, Hamiltonian):
            raise ValueError(
                f"`hamiltonian` must be a `tdstar.Hamiltonian`; got "
                f"{type(hamiltonian).__name__}."
            )
        if hamiltonian.size != zs.shape[-1]:
            raise ValueError(
                f"{path!r} holds states of size {zs.shape[-1]}, but `hamiltonian` has "
                f"2 (nq + ny) = {hamiltonian.size} (nq={hamiltonian.nq}, "
                f"ny={hamiltonian.ny}): it is another system's."
            )
        if "fingerprint.H" not in data:
            raise ValueError(
                f"{path!r} has no fingerprint of its Hamiltonian ("
                + ("written by tdstar before the fingerprint" if legacy else
                   "saved from a Solution without a Hamiltonian")
                + "), so `hamiltonian` cannot be checked against it: load it without "
                "one and solve again with it as the guess, on the same grid."
            )
        if rebuilt is None and description is not None:
            raise ValueError(
                f"{path!r} was solved with {files.label(description)}, which a file "
                "cannot rebuild: pass it, `tdstar.load(path, hamiltonian, "
                "integrator=...)`."
            )
        if batch:
            # As `tdstar.sweep` gives it: every array with the batch's leading axes.
            hamiltonian = jax.tree_util.tree_map(
                lambda x: jnp.broadcast_to(jnp.asarray(x), batch + jnp.shape(x))
                if eqx.is_array_like(x) else x, hamiltonian)
        saved = {k: data[k] for k in ("fingerprint.H", "fingerprint.dH")}
        mismatch = files.fingerprint_mismatch(
            saved, files.fingerprint(hamiltonian, zs, args), zs)
        if mismatch is not None:
            raise ValueError(
                f"{path!r} was solved for another Hamiltonian than `hamiltonian`: "
                f"{mismatch}, with the saved `args`."
            )
    steps = int(data["steps"])
    return Solution(
        converged=jnp.asarray(data["converged"]),
        result=result_from_code(data["result"]),
        iterations=jnp.asarray(data["iterations"]),
        residual=jnp.asarray(data["residual"]),
        cost=jnp.asarray(data["cost"]),
        ts=jnp.asarray(data["ts"]),
        zs=jnp.asarray(zs),
        hamiltonian=hamiltonian,
        args=args,
        integrator=rebuilt,
        steps=None if steps < 0 else steps,
    )
