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

from .._core.results import result_code, result_from_code, RESULTS
from .._integrators.integrate import AbstractIntegrator, GaussLegendre
from .._model.hamiltonian import Hamiltonian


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
        `evaluate` can re-integrate (absent after `tdstar.load` without a Hamiltonian).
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
        t = jnp.asarray(t, dtype=float)
        if t.ndim > 1:
            raise ValueError(f"`t` must be a scalar or 1-D; got shape {t.shape}.")
        z = _evaluate(self, jnp.atleast_1d(t))
        if t.ndim == 0:
            z = z[0]
        return self.hamiltonian.split(z) if t.ndim == 0 else _split_batch(
            self.hamiltonian, z
        )

    def states(self, t) -> Float[Array, "... n2"]:
        """The flat states `z(t)` (same as `evaluate`, not split)."""
        t = jnp.asarray(t, dtype=float)
        z = _evaluate(self, jnp.atleast_1d(t))
        return z[0] if t.ndim == 0 else z

    def __getitem__(self, i) -> "Solution":
        """Point `i` (an int, a slice or an index array) of a batch of solutions
        (from `tdstar.sweep`): every array of the batch carries its leading axis.

        **Raises:** `ValueError` for a single (unbatched) Solution.
        """
        if jnp.ndim(self.converged) == 0:
            raise ValueError("This Solution is not a batch (from `tdstar.sweep`).")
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
        t = jnp.asarray(t, dtype=float)
        out = _along(self, method, jnp.atleast_1d(t))
        return out[0] if t.ndim == 0 else out

    def save(self, path) -> None:
        """Save to an `.npz` file (`.npz` is appended if `path` lacks it); every array
        round-trips bit for bit.

        The Hamiltonian (a function) is not saved: pass it to
        `tdstar.load(path, hamiltonian)`. `args` may be any pytree of arrays built
        from dicts with string keys, lists, tuples and `None`; its structure is stored
        as JSON beside the arrays (no pickling), so it loads back exactly.

        **Raises:** `ValueError` for `args` with anything else in it (a string, a
        function, another object), naming where it sits in `args`.
        """
        arrays = dict(
            converged=np.asarray(self.converged),
            result=np.asarray(result_code(self.result)),
            iterations=np.asarray(self.iterations),
            residual=np.asarray(self.residual),
            cost=np.asarray(self.cost),
            ts=np.asarray(self.ts),
            zs=np.asarray(self.zs),
            steps=np.asarray(-1 if self.steps is None else self.steps),
            integrator=np.asarray(_integrator_name(self.integrator)),
        )
        leaves = []
        tree = _encode_args(self.args, "args", leaves)
        arrays["format"] = np.asarray(_FORMAT)
        arrays["args_tree"] = np.asarray(json.dumps(tree))
        for i, leaf in enumerate(leaves):
            arrays[f"args.{i}"] = leaf
        np.savez(path, **arrays)


# The marker of a tdstar solution file, and the arrays every such file holds.
_FORMAT = "tdstar.Solution 1"
_SOLUTION_KEYS = ("converged", "result", "iterations", "residual", "cost", "ts", "zs",
                  "steps", "integrator", "args_tree")


def _encode_args(node, where, leaves):
    """A JSON description of the pytree `node`; its arrays appended to `leaves`.

    Only containers that rebuild exactly are accepted (dict with string keys, list,
    tuple, None), and arrays of booleans or numbers (not strings, not objects).
    """
    if node is None:
        return None
    if type(node) is dict:
        for key in node:
            if not isinstance(key, str):
                raise ValueError(
                    f"`Solution.save` stores dicts with string keys; `{where}` has "
                    f"the key {key!r}."
                )
        return {"dict": [[key, _encode_args(value, f"{where}[{key!r}]", leaves)]
                         for key, value in node.items()]}
    if type(node) in (list, tuple):
        return {type(node).__name__: [
            _encode_args(value, f"{where}[{i}]", leaves) for i, value in enumerate(node)
        ]}
    if isinstance(node, (bool, int, float, complex, np.generic, np.ndarray, jax.Array)):
        array = np.asarray(node)
        if array.dtype.kind in "biufc":
            leaves.append(array)
            return {"array": len(leaves) - 1}
    raise ValueError(
        f"`Solution.save` stores `args` made of arrays (in dicts, lists, tuples or "
        f"None); `{where}` is {type(node).__name__} {node!r:.60}, which cannot be "
        "saved without pickling. Keep such values out of `args`."
    )


def _decode_args(tree, data):
    if tree is None:
        return None
    (kind, content), = tree.items()
    if kind == "array":
        return jnp.asarray(data[f"args.{content}"])
    if kind == "dict":
        return {key: _decode_args(value, data) for key, value in content}
    values = [_decode_args(value, data) for value in content]
    return values if kind == "list" else tuple(values)


def _integrator_name(integrator) -> str:
    if isinstance(integrator, GaussLegendre):
        return f"GaussLegendre:{integrator.stages}:{integrator.max_newton}"
    from .._integrators.integrate import SymplecticEuler

    if isinstance(integrator, SymplecticEuler):
        return f"SymplecticEuler:{integrator.max_newton}"
    # Adaptive diffrax solvers are not reconstructed from a file.
    return ""


def _integrator_from_name(name: str):
    from .._integrators.integrate import SymplecticEuler

    kind, *rest = name.split(":")
    if kind == "GaussLegendre":
        return GaussLegendre(int(rest[0]), int(rest[1]))
    if kind == "SymplecticEuler":
        return SymplecticEuler(int(rest[0]))
    return None




def _split_batch(hamiltonian, zs):
    nq, ny = hamiltonian.nq, hamiltonian.ny
    return (zs[:, :nq], zs[:, nq : nq + ny], zs[:, nq + ny : 2 * nq + ny],
            zs[:, 2 * nq + ny :])


@eqx.filter_jit
def _along(sol: Solution, method: str, t):
    # One compiled program for the states and the Hamiltonian's `method` at them (an
    # eager vmap would be dispatched op by op).
    z = _evaluate(sol, t)
    return jax.vmap(lambda z_: getattr(sol.hamiltonian, method)(z_, sol.args))(z)


@eqx.filter_jit
def _evaluate(sol: Solution, t):
    ts = sol.ts
    k = jnp.clip(jnp.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)

    def one(k, t):
        z, _, _ = sol.integrator.segment(
            sol.hamiltonian, sol.zs[k], ts[k], t, sol.args, sol.steps
        )
        return z

    return jax.vmap(one)(k, t)


def load(path, hamiltonian: Hamiltonian | None = None) -> Solution:
    """Load a `Solution` saved with `Solution.save`.

    **Arguments:**

    - `path`: the `.npz` file (`.npz` may be left off, as `save` allows).
    - `hamiltonian`: the Hamiltonian it was solved for; needed for `evaluate` (and for
        warm starts onto another grid). Without it, the node states still serve as a
        guess on the same grid.

    **Returns:** the `Solution`, its arrays (and `args`, structure included) equal
    bit for bit to those saved. The fixed-step integrators are restored; an adaptive
    one is not, and such a Solution loads without its Hamiltonian (its nodes still
    serve as a guess on the same grid).

    **Raises:** `ValueError` for a file that is not a tdstar solution (another `.npz`
    or `.npy`) or whose result code is not one of `tdstar.RESULTS`.
    """
    path = os.fspath(path)
    if not os.path.exists(path) and os.path.exists(path + ".npz"):
        path = path + ".npz"
    not_ours = (
        f"{path!r} is not a tdstar solution file (one written by `Solution.save`)"
    )
    try:
        data = np.load(path, allow_pickle=False)
    except ValueError as e:  # neither .npy nor .npz, or a pickled object array
        raise ValueError(f"{not_ours}: {e}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"{not_ours}: it holds a single array (an .npy file).")
    with data:
        missing = [key for key in ("format",) + _SOLUTION_KEYS if key not in data.files]
        if missing or str(data["format"]) != _FORMAT:
            raise ValueError(
                f"{not_ours}: "
                + (f"it lacks {', '.join(missing)}." if missing
                   else f"its format is {str(data['format'])!r}, not {_FORMAT!r}.")
            )
        code = data["result"]
        if not np.issubdtype(code.dtype, np.integer) or not np.all(
            (0 <= code) & (code < len(RESULTS))
        ):
            raise ValueError(
                f"{path!r} holds the result code {code.tolist()!r}, which is not one "
                f"of `tdstar.RESULTS` (0..{len(RESULTS) - 1}): the file was altered "
                "or written by another version of tdstar."
            )
        args = _decode_args(json.loads(str(data["args_tree"])), data)
        steps = int(data["steps"])
        integrator = _integrator_from_name(str(data["integrator"]))
        return Solution(
            converged=jnp.asarray(data["converged"]),
            result=result_from_code(code),
            iterations=jnp.asarray(data["iterations"]),
            residual=jnp.asarray(data["residual"]),
            cost=jnp.asarray(data["cost"]),
            ts=jnp.asarray(data["ts"]),
            zs=jnp.asarray(data["zs"]),
            hamiltonian=hamiltonian if integrator is not None else None,
            args=args,
            integrator=integrator,
            steps=None if steps < 0 else steps,
        )


