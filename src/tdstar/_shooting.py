"""Boundary-value problems on D by multiple-shooting Newton.

An optimal trajectory of a regular nonholonomic optimal control problem is a solution
of Hamilton's equations on T*D with the state `(q, y)` prescribed on D at both ends
(paper, sections 3 and 4); the costates `(pq, py)` are unknown. `solve` finds them by
multiple shooting: the interval is cut into `segments` pieces, the unknowns are the
costates at `t0` and the full states at the interior nodes, and Newton's method
(optimistix) drives the continuity and boundary residuals to zero. The Jacobian is
exact: forward-mode autodiff through the integrator, one `2n x 2n` block per segment,
vmapped over segments, assembled into the block-bidiagonal shooting matrix.
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ._custom_types import Args
from ._results import RESULTS
from ._hamiltonian import Hamiltonian
from ._nonholonomic import OptimalControlProblem
from ._misc import check_float, check_int, check_x64, jvp_nonzero, traced_args
from ._integrate import (
    AbstractIntegrator,
    check_integrator,
    flow_segment,
    GaussLegendre,
)

# ---------------------------------------------------------------------------------
# Boundary conditions.
# ---------------------------------------------------------------------------------


def _as_index_tuple(name, value, n):
    value = tuple(int(i) for i in np.atleast_1d(np.asarray(value, dtype=int)))
    for i in value:
        if not 0 <= i < n:
            raise ValueError(f"`{name}` has index {i}, outside 0..{n - 1}.")
    return value


class Fixed(eqx.Module):
    """An end of the trajectory prescribed on D: `q` and `y` given, or some left free.

    A component left free gets the transversality condition instead: its momentum is
    zero there (`pq_i = 0` for a free `q_i`, `py_A = 0` for a free `y_A`), the
    first-order condition for a free end point. Either way an end gives exactly
    `nq + ny` conditions.

    **Arguments:**

    - `q`: the configuration at this end, shape `(nq,)`; `None` leaves all of `q` free.
    - `y`: the adapted velocities at this end, shape `(ny,)`; `None` leaves all free.
    - `free_q`: indices of components of `q` left free (their values in `q` ignored).
    - `free_y`: indices of components of `y` left free.

    **Example:** `tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0], free_y=[1])` fixes the
    position and heading and `y1 = 0`, and leaves `y2` free (so `p2 = 0` there).
    """

    q: Float[Array, " nq"] | None = None
    y: Float[Array, " ny"] | None = None
    free_q: tuple[int, ...] = eqx.field(static=True, default=())
    free_y: tuple[int, ...] = eqx.field(static=True, default=())

    def __init__(self, q=None, y=None, *, free_q=(), free_y=()):
        check_x64("tdstar.Fixed")
        self.q = None if q is None else check_float("q", jnp.asarray(q, dtype=float))
        self.y = None if y is None else check_float("y", jnp.asarray(y, dtype=float))
        self.free_q = tuple(int(i) for i in np.atleast_1d(np.asarray(free_q, int)))
        self.free_y = tuple(int(i) for i in np.atleast_1d(np.asarray(free_y, int)))

    def _masks(self, nq, ny, where):
        """Boolean masks over (q, y) of the fixed components, checked against sizes."""
        masks = []
        for name, value, free, n in (("q", self.q, self.free_q, nq),
                                     ("y", self.y, self.free_y, ny)):
            if value is not None and value.shape != (n,):
                raise ValueError(
                    f"`{where}.{name}` must have shape ({n},) for nq={nq}, ny={ny}; "
                    f"got shape {value.shape}."
                )
            free = _as_index_tuple(f"{where}.free_{name}", free, n)
            mask = np.ones(n, bool) if value is not None else np.zeros(n, bool)
            mask[list(free)] = False
            masks.append(mask)
        return np.concatenate(masks)

    def _values(self, nq, ny):
        q = jnp.zeros(nq) if self.q is None else self.q
        y = jnp.zeros(ny) if self.y is None else self.y
        return jnp.concatenate([q, y])


class BVP(eqx.Module):
    """A two-point boundary-value problem for Hamilton's equations on T*D.

    **Arguments:**

    - `hamiltonian`: a `tdstar.Hamiltonian`, or a `tdstar.OptimalControlProblem`
        (kept as `problem`, for `tdstar.direct`; its Hamiltonian is
        `problem.hamiltonian()`).
    - `t0`, `t1`: the ends of the time interval.
    - `start`, `end`: `tdstar.Fixed(...)` conditions at `t0` and `t1` (each gives
        `nq + ny` conditions), or `None` for none.
    - `bc`: optional escape hatch, `bc(z0, z1, args) -> residual` (a 1-D array), for any
        other condition on the end states.

    **Raises:** `ValueError` if the number of conditions is not `2 (nq + ny)` (the
    count given and the count needed are both named), or an end's arrays have the
    wrong shape.
    """

    hamiltonian: Hamiltonian
    t0: Float[Array, ""]
    t1: Float[Array, ""]
    start: Fixed | None
    end: Fixed | None
    bc: Callable | None = None
    problem: OptimalControlProblem | None = None

    def __init__(self, hamiltonian, t0, t1, start, end, *, bc=None):
        check_x64("tdstar.BVP")
        self.problem = None
        if isinstance(hamiltonian, OptimalControlProblem):
            self.problem, hamiltonian = hamiltonian, hamiltonian.hamiltonian()
        if not isinstance(hamiltonian, Hamiltonian):
            raise ValueError(
                "`hamiltonian` must be a `tdstar.Hamiltonian` or a "
                "`tdstar.OptimalControlProblem`; got "
                f"{type(hamiltonian).__name__}."
            )
        for name, end_ in (("start", start), ("end", end)):
            if end_ is not None and not isinstance(end_, Fixed):
                raise ValueError(
                    f"`{name}` must be a `tdstar.Fixed(q=..., y=...)` or None; got "
                    f"{type(end_).__name__}."
                )
        self.hamiltonian = hamiltonian
        self.t0 = jnp.asarray(t0, dtype=float)
        self.t1 = jnp.asarray(t1, dtype=float)
        self.start, self.end, self.bc = start, end, bc
        n = hamiltonian.nq + hamiltonian.ny
        for name, end_ in (("start", start), ("end", end)):
            if end_ is not None:
                end_._masks(hamiltonian.nq, hamiltonian.ny, name)
        if bc is None:
            counted = n * ((start is not None) + (end is not None))
            if counted != 2 * n:
                raise ValueError(
                    f"The boundary conditions give {counted} conditions but "
                    f"2 (nq + ny) = {2 * n} are needed: give both `start` and `end`, "
                    "or the missing ones through `bc(z0, z1, args)`."
                )

    @property
    def n(self) -> int:
        return self.hamiltonian.nq + self.hamiltonian.ny


def _embed_start(bvp: BVP, unknown):
    """The state at t0 from the `n` unknowns, when `start` is `Fixed`.

    For each component of (q, y): if fixed, the state value is known and its momentum
    unknown; if free, the state is unknown and its momentum zero (transversality).
    """
    ham = bvp.hamiltonian
    mask = bvp.start._masks(ham.nq, ham.ny, "start")
    values = bvp.start._values(ham.nq, ham.ny)
    state = jnp.where(mask, values, unknown)
    momentum = jnp.where(mask, unknown, 0.0)
    return jnp.concatenate([state, momentum])


def _start_unknowns(bvp: BVP, z0):
    """The inverse of `_embed_start` on a full state (for building guesses)."""
    ham = bvp.hamiltonian
    mask = bvp.start._masks(ham.nq, ham.ny, "start")
    n = bvp.n
    return jnp.where(mask, z0[n:], z0[:n])


def _end_residual(bvp: BVP, z1):
    ham = bvp.hamiltonian
    mask = bvp.end._masks(ham.nq, ham.ny, "end")
    values = bvp.end._values(ham.nq, ham.ny)
    n = bvp.n
    return jnp.where(mask, z1[:n] - values, z1[n:])


# ---------------------------------------------------------------------------------
# The shooting residual, with its exact block Jacobian.
# ---------------------------------------------------------------------------------


class Shooting(eqx.Module):
    """Everything the residual needs that is fixed during one solve."""

    bvp: BVP
    integrator: AbstractIntegrator = eqx.field(static=True)
    steps: int | None = eqx.field(static=True)
    segments: int = eqx.field(static=True)

    def node_times(self):
        return self.bvp.t0 + (self.bvp.t1 - self.bvp.t0) * (
            jnp.arange(self.segments + 1) / self.segments
        )

    def nodes(self, u):
        """The states at the `segments` left nodes from the unknowns `u`."""
        n2 = 2 * self.bvp.n
        if self.bvp.start is not None and self.bvp.bc is None:
            first = _embed_start(self.bvp, u[: self.bvp.n])
            rest = u[self.bvp.n :].reshape(self.segments - 1, n2)
        else:
            first = u[:n2]
            rest = u[n2:].reshape(self.segments - 1, n2)
        return jnp.concatenate([first[None], rest])

    def unknowns(self, nodes):
        """The inverse of `nodes`, for guesses."""
        if self.bvp.start is not None and self.bvp.bc is None:
            first = _start_unknowns(self.bvp, nodes[0])
        else:
            first = nodes[0]
        return jnp.concatenate([first, nodes[1:].reshape(-1)])

    def segment(self, z, a, b, args):
        z1, result, _ = flow_segment(
            self.integrator, self.bvp.hamiltonian, z, a, b, self.steps, args
        )
        return z1, result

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
            parts.append(_end_residual(self.bvp, ends[-1]))
        if self.bvp.bc is not None:
            parts.append(jnp.ravel(self.bvp.bc(nodes[0], ends[-1], args)))
        return jnp.concatenate(parts)


def _over_segments(fn, *xs):
    """Map `fn` over the segments.

    A sequential `lax.map`, not `vmap`: on a CPU, vmap of these small solves gives no
    speed-up (XLA does not vectorise across the batch), while it turns the integrator's
    early-exit `while_loop`s and `cond`s into run-every-branch `select`s (measured:
    vmap over 8 segments 1.5-2x slower than the loop).
    """
    return jax.lax.map(lambda x: fn(*x), xs)


def plain_residual(u, args, shooting):
    """The shooting residual, differentiated by plain autodiff through the flows."""
    nodes = shooting.nodes(u)
    ts = shooting.node_times()
    ends, _ = _over_segments(
        lambda z, a, b: shooting.segment(z, a, b, args), nodes, ts[:-1], ts[1:]
    )
    return shooting.assemble(nodes, ends, args)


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
    ts = shooting.node_times()

    def one(z, a, b):
        # Value and the 2n x 2n Jacobian of one segment's flow map, in one pass.
        def f(z):
            z1, _ = shooting.segment(z, a, b, args)
            return z1, z1

        jac, z1 = jax.jacfwd(f, has_aux=True)(z)
        return z1, jac

    ends, blocks = _over_segments(one, nodes, ts[:-1], ts[1:])
    out = shooting.assemble(nodes, ends, args)
    # The tangent: d ends = blocks @ d nodes (+ d ends / d args . t_args), then the same
    # linear assembly.
    t_u = jnp.zeros_like(u) if t_u is None else t_u
    # `nodes` is affine in `u`: its tangent is the linear part.
    t_nodes = shooting.nodes(t_u) - shooting.nodes(jnp.zeros_like(u))
    t_ends = jnp.einsum("kij,kj->ki", blocks, t_nodes)
    if t_args is not None:
        def ends_of_args(a_):
            e, _ = _over_segments(
                lambda z, a, b: shooting.segment(z, a, b, a_), nodes, ts[:-1], ts[1:]
            )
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
    return out, t_out


# ---------------------------------------------------------------------------------
# The Solution.
# ---------------------------------------------------------------------------------


class ShootingError(RuntimeError):
    """Raised by `tdstar.solve(..., throw=True)` when the solve fails."""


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
    - `ts`: the node times, shape `(segments + 1,)`.
    - `zs`: the states at the nodes, shape `(segments + 1, 2 (nq + ny))`; the last is
        the end of the last segment's flow.
    - `hamiltonian`, `args`, `integrator`, `steps`: what produced it, so that
        `evaluate` can re-integrate (absent after `tdstar.load` without a Hamiltonian).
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

    def save(self, path) -> None:
        """Save to an `.npz` file; every array round-trips bit for bit.

        The Hamiltonian (a function) is not saved: pass it to
        `tdstar.load(path, hamiltonian)`. `args` must be `None`, an array, or a dict
        of arrays.

        **Raises:** `ValueError` for `args` of another kind.
        """
        arrays = dict(
            converged=np.asarray(self.converged),
            result=np.asarray(self.result._value),
            iterations=np.asarray(self.iterations),
            residual=np.asarray(self.residual),
            cost=np.asarray(self.cost),
            ts=np.asarray(self.ts),
            zs=np.asarray(self.zs),
            steps=np.asarray(-1 if self.steps is None else self.steps),
            integrator=np.asarray(_integrator_name(self.integrator)),
        )
        if self.args is None:
            arrays["args_kind"] = np.asarray("none")
        elif isinstance(self.args, dict):
            arrays["args_kind"] = np.asarray("dict")
            for key, value in self.args.items():
                arrays[f"args.{key}"] = np.asarray(value)
        elif eqx.is_array_like(self.args):
            arrays["args_kind"] = np.asarray("array")
            arrays["args"] = np.asarray(self.args)
        else:
            raise ValueError(
                "`Solution.save` stores `args` that are None, an array or a dict of "
                f"arrays; got {type(self.args).__name__}."
            )
        np.savez(path, **arrays)


def _integrator_name(integrator) -> str:
    if isinstance(integrator, GaussLegendre):
        return f"GaussLegendre:{integrator.stages}:{integrator.max_newton}"
    from ._integrate import SymplecticEuler

    if isinstance(integrator, SymplecticEuler):
        return f"SymplecticEuler:{integrator.max_newton}"
    # Adaptive diffrax solvers are not reconstructed from a file.
    return ""


def _integrator_from_name(name: str):
    from ._integrate import SymplecticEuler

    kind, *rest = name.split(":")
    if kind == "GaussLegendre":
        return GaussLegendre(int(rest[0]), int(rest[1]))
    if kind == "SymplecticEuler":
        return SymplecticEuler(int(rest[0]))
    return None


def result_from_value(value) -> RESULTS:
    return eqx.tree_at(lambda r: r._value, RESULTS.successful, jnp.asarray(value))


def _split_batch(hamiltonian, zs):
    nq, ny = hamiltonian.nq, hamiltonian.ny
    return (zs[:, :nq], zs[:, nq : nq + ny], zs[:, nq + ny : 2 * nq + ny],
            zs[:, 2 * nq + ny :])


@eqx.filter_jit
def _evaluate(sol: Solution, t):
    ts = sol.ts
    k = jnp.clip(jnp.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)

    def one(k, t):
        z, _, _ = flow_segment(
            sol.integrator, sol.hamiltonian, sol.zs[k], ts[k], t, sol.steps, sol.args
        )
        return z

    return jax.vmap(one)(k, t)


def load(path, hamiltonian: Hamiltonian | None = None) -> Solution:
    """Load a `Solution` saved with `Solution.save`.

    **Arguments:**

    - `path`: the `.npz` file.
    - `hamiltonian`: the Hamiltonian it was solved for; needed for `evaluate` (and for
        warm starts onto another grid). Without it, the node states still serve as a
        guess on the same grid.

    **Returns:** the `Solution`, its arrays equal bit for bit to those saved. The
    fixed-step integrators are restored; an adaptive one is not, and such a Solution
    loads without its Hamiltonian (its nodes still serve as a guess on the same grid).
    """
    with np.load(path, allow_pickle=False) as data:
        kind = str(data["args_kind"])
        if kind == "none":
            args = None
        elif kind == "dict":
            args = {
                key[len("args."):]: jnp.asarray(data[key])
                for key in data.files
                if key.startswith("args.")
            }
        else:
            args = jnp.asarray(data["args"])
        steps = int(data["steps"])
        integrator = _integrator_from_name(str(data["integrator"]))
        return Solution(
            converged=jnp.asarray(data["converged"]),
            result=result_from_value(data["result"]),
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


# ---------------------------------------------------------------------------------
# Guesses and the entry point.
# ---------------------------------------------------------------------------------


def _default_guess(bvp: BVP, ts):
    """Linear interpolation of the prescribed (q, y) between the ends; zero costates.

    A component free at one end takes the other end's value (zero if free at both).
    """
    ham = bvp.hamiltonian
    n = bvp.n

    def end_data(end):
        if end is None:
            return np.zeros(n, bool), jnp.zeros(n)
        return end._masks(ham.nq, ham.ny, "end"), end._values(ham.nq, ham.ny)

    m0, v0 = end_data(bvp.start)
    m1, v1 = end_data(bvp.end)
    a = jnp.where(m0, v0, jnp.where(m1, v1, 0.0))
    b = jnp.where(m1, v1, jnp.where(m0, v0, 0.0))
    s = ((ts - bvp.t0) / (bvp.t1 - bvp.t0))[:, None]
    states = (1 - s) * a + s * b
    return jnp.concatenate([states, jnp.zeros_like(states)], axis=1)


def prepare_guess(bvp: BVP, guess, segments):
    """Check the guess in Python (no JAX dispatch) and reduce it to what `compiled_solve` needs.

    Returns `None`, a callable, an array of node states, or a Solution to evaluate.
    """
    n2 = 2 * bvp.n
    if guess is None or (callable(guess) and not isinstance(guess, Solution)):
        return guess
    if isinstance(guess, Solution):
        evaluable = guess.hamiltonian is not None and guess.integrator is not None
        if guess.zs.shape == (segments + 1, n2):
            try:
                t0, t1 = float(bvp.t0), float(bvp.t1)
                ts = t0 + (t1 - t0) * np.arange(segments + 1) / segments
                same = np.array_equal(np.asarray(guess.ts), ts)
            except (TypeError, jax.errors.ConcretizationTypeError):
                same = True  # traced times (inside a user's jit): same segment count
            if same or not evaluable:
                return guess.zs
        if evaluable:
            return guess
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


def guess_nodes(bvp: BVP, guess, ts):
    """The node states from a prepared guess (inside the jitted solve)."""
    ham = bvp.hamiltonian
    if guess is None:
        return _default_guess(bvp, ts)
    if isinstance(guess, Solution):
        return guess.states(ts)
    if callable(guess):
        parts = jax.vmap(guess)(ts)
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


def _cost_integrand(hamiltonian, args):
    return lambda t, z: hamiltonian.lagrangian(z, args)


def final_pass(shooting: Shooting, nodes, args):
    """Every segment flowed from `nodes` with the cost riding along.

    Returns the residual vector, the cost (the integrator's own quadrature of the
    running cost), the segments' end states, and what the flows alone say: the first
    failing segment's result, else `nonfinite_state` for a non-finite residual or
    cost, else `successful`. Shared by `tdstar.solve` and `tdstar.sweep`, so that both
    report a point's residual and cost alike.
    """
    ts = shooting.node_times()
    ham = shooting.bvp.hamiltonian

    def segment(z, a, b):
        return flow_segment(
            shooting.integrator, ham, z, a, b, shooting.steps, args,
            _cost_integrand(ham, args),
        )

    ends, seg_results, costs = _over_segments(segment, nodes, ts[:-1], ts[1:])
    residual = shooting.assemble(nodes, ends, args)
    cost = jnp.sum(costs)
    seg_ok = jnp.all(seg_results == RESULTS.successful)
    first_bad = jnp.argmax(~(seg_results == RESULTS.successful))
    result = RESULTS.where(
        seg_ok, RESULTS.successful, result_from_value(seg_results._value[first_bad])
    )
    finite = jnp.all(jnp.isfinite(residual)) & jnp.isfinite(cost)
    return residual, cost, ends, RESULTS.where(finite, result, RESULTS.nonfinite_state)


@eqx.filter_jit
def compiled_solve(shooting: Shooting, guess, args, root_finder, max_steps):
    nodes = guess_nodes(shooting.bvp, guess, shooting.node_times())
    u0 = shooting.unknowns(nodes[:-1])
    fn = lambda u, args: shooting_residual(u, args, shooting)  # noqa: E731
    root = optx.root_find(
        fn, root_finder, u0, args, max_steps=max_steps, throw=False
    )
    nodes = shooting.nodes(root.value)
    R, cost, ends, flows_result = final_pass(shooting, nodes, args)
    residual = jnp.max(jnp.abs(R))
    # The most specific message wins: a failing segment, then non-finite numbers (both
    # in `flows_result`), then the root finder's own verdict (translated into advice
    # for shooting).
    result = RESULTS.promote(root.result)
    result = RESULTS.where(
        result == RESULTS.nonlinear_max_steps_reached, RESULTS.shooting_max_steps,
        result,
    )
    result = RESULTS.where(
        result == RESULTS.nonlinear_divergence, RESULTS.shooting_diverged, result
    )
    result = RESULTS.where(flows_result == RESULTS.successful, result, flows_result)
    return Solution(
        converged=result == RESULTS.successful,
        result=result,
        iterations=root.stats["num_steps"],
        residual=residual,
        cost=cost,
        ts=shooting.node_times(),
        zs=jnp.concatenate([nodes, ends[-1:]]),
        hamiltonian=shooting.bvp.hamiltonian,
        args=args,
        integrator=shooting.integrator,
        steps=shooting.steps,
    )


DEFAULT_SEGMENTS = 8
DEFAULT_STEPS = 8
# Newton's cauchy termination stops once a step is below atol + rtol |u| with the
# residual below atol: by quadratic convergence the iterate after a step of 1e-8 is
# accurate to ~1e-16, so 1e-8 saves an iteration without costing accuracy (the final
# residual is reported, measured ~1e-14 on the obstacle problem).
DEFAULT_ROOT_FINDER = optx.Newton(rtol=1e-8, atol=1e-8)


def solve(
    bvp: BVP,
    args: Args = None,
    *,
    guess=None,
    segments: int = DEFAULT_SEGMENTS,
    integrator: AbstractIntegrator = GaussLegendre(3),
    steps: int | None = None,
    root_finder=None,
    max_steps: int = 64,
    throw: bool = True,
) -> Solution:
    """Solve a boundary-value problem on D by multiple-shooting Newton.

    **Arguments:**

    - `bvp`: a `tdstar.BVP`.
    - `args`: passed to the Hamiltonian; traced (Python floats inside are made
        arrays), so a new value (a new `kappa`) reuses the compiled solve.
    - `guess`: the starting point. `None` (default): the prescribed `(q, y)`
        interpolated linearly between the ends, zero costates. A callable
        `t -> (q, y)` or `t -> (q, y, pq, py)`: a path (costates zero if not given).
        A previous `tdstar.Solution` (a warm start; evaluated on this solve's nodes, so
        it may have another segment count or interval). An array of node states,
        shape `(segments + 1, 2 (nq + ny))`.
    - `segments`: the number of shooting segments (1 is single shooting). More
        segments tame the exponential sensitivity of the costates.
    - `integrator`: `tdstar.GaussLegendre(stages)` (default, 3 stages),
        `tdstar.SymplecticEuler()` or `tdstar.Adaptive(diffrax_solver, ...)`.
    - `steps`: for fixed-step integrators, the steps per segment (`None`, the
        default, means 8). For `tdstar.Adaptive` (or a bare diffrax solver, which
        means `Adaptive(solver)`), `None` adapts the steps to its tolerances and an
        int `N` means `N` constant steps per segment with that solver.
    - `root_finder`: an optimistix root finder or least-squares solver; default
        `optimistix.Newton(rtol=1e-8, atol=1e-8)` (on its steps: the solution is then
        accurate to ~1e-16 by quadratic convergence; `residual` reports it). For
        hard starts try
        `optimistix.LevenbergMarquardt(rtol, atol)` or `optimistix.Dogleg(rtol, atol)`.
    - `max_steps`: the most root-finder iterations.
    - `throw`: raise `tdstar.ShootingError` (or, inside `jax.jit`, an equinox runtime
        error) if the solve fails; if `False`, return the Solution with
        `converged=False` and its `result`.

    **Returns:** a `tdstar.Solution`.

    **Raises:**

    - `ValueError` for a malformed problem or guess (wrong shapes, counts, kinds).
    - `tdstar.ShootingError` with `throw=True` when the solve fails; its message
        gives the result, the residual reached, the iterations, and what to try.
    """
    check_x64("tdstar.solve")
    if not isinstance(bvp, BVP):
        raise ValueError(f"`bvp` must be a `tdstar.BVP`; got {type(bvp).__name__}.")
    segments = check_int("segments", segments)
    max_steps = check_int("max_steps", max_steps)
    integrator, steps = check_integrator(integrator, steps, DEFAULT_STEPS)
    if root_finder is None:
        root_finder = DEFAULT_ROOT_FINDER
    args = traced_args(args)
    shooting = Shooting(bvp, integrator, steps, int(segments))
    guess = prepare_guess(bvp, guess, int(segments))
    sol = compiled_solve(shooting, guess, args, root_finder, max_steps)
    if throw:
        sol = raise_if_failed(sol)
    return sol


def raise_if_failed(sol: Solution) -> Solution:
    if isinstance(sol.converged, jax.core.Tracer):
        # Inside a user's jit: no concrete numbers to report.
        return sol.result.error_if(sol, ~sol.converged)
    if not bool(jnp.all(sol.converged)):
        raise ShootingError(
            f"tdstar.solve failed: {RESULTS[sol.result]}\n"
            f"Residual reached: {np.max(np.asarray(sol.residual)):.3e} after "
            f"{np.max(np.asarray(sol.iterations))} iterations.\n"
            "What to try: more `segments` (multiple shooting tames the costates' "
            "sensitivity); another `root_finder` "
            "(`optimistix.LevenbergMarquardt(rtol=1e-10, atol=1e-10)` or "
            "`optimistix.Dogleg(...)` for a poor guess); a better `guess` (a path "
            "`t -> (q, y)` or a previous Solution); or continuation in a parameter "
            "from an easier problem (`tdstar.sweep(..., mode='continuation')`). Pass "
            "`throw=False` to get the Solution anyway."
        )
    return sol
