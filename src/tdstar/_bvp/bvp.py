"""Boundary-value problems on D: the ends (`Fixed`), a free horizon (`FreeTime`) and
the problem (`BVP`).

An end fixes the state `(q, y)` on D, or leaves components free with their
transversality conditions; `BVP` holds the Hamiltonian, the interval (or a free final
time) and the two ends, checks that they give `2 (nq + ny)` conditions, and maps the
shooting unknowns at the start to a state (`embed_start`) and the state at the end to
its conditions (`end_residual`).
"""

import copy
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._core.checks import check_float, check_x64, is_traced
from .._core.grids import uniform_grid
from .._core.tracing import persistent_jit
from .._model.hamiltonian import Hamiltonian
from .._model.nonholonomic import check_values
from .._model.problem import OptimalControlProblem
from .terminal import check_terminal_cost, terminal_gradient, terminal_value


def _index_tuple(name, value):
    """Indices given as ints (or an integer array): no silent truncation.

    **Raises:** `ValueError` for a non-integer, a boolean or a repeated index.
    """
    array = np.atleast_1d(np.asarray(value))
    if array.ndim != 1:
        raise ValueError(f"`{name}` must be a 1-D sequence of indices; got {value!r}.")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(
            f"`{name}` must hold integer indices; got {value!r} (dtype {array.dtype})."
        )
    indices = tuple(int(i) for i in array)
    if len(set(indices)) != len(indices):
        raise ValueError(f"`{name}` repeats an index: {value!r}.")
    return indices


def _as_index_tuple(name, value, n):
    value = _index_tuple(name, value)
    for i in value:
        if not 0 <= i < n:
            raise ValueError(f"`{name}` has index {i}, outside 0..{n - 1}.")
    return value


def _check_finite(name, x):
    """Refuse inf and nan in a concrete array (traced ones are the solve's to check)."""
    if not is_traced(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        raise ValueError(f"`{name}` must be finite; got {np.asarray(x).tolist()}.")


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
        self.q = None if q is None else check_float("q", q)
        self.y = None if y is None else check_float("y", y)
        self.free_q = _index_tuple("free_q", free_q)
        self.free_y = _index_tuple("free_y", free_y)
        for name, value, free in (("q", self.q, self.free_q),
                                  ("y", self.y, self.free_y)):
            if value is not None:
                if value.ndim != 1:
                    raise ValueError(f"`{name}` must be 1-D; got shape {value.shape}.")
                _as_index_tuple(f"free_{name}", free, value.shape[0])
                _check_finite(name, value)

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
        # In numpy when concrete: no device dispatch on the host path of every call
        # (`tdstar.direct`'s, the default guess's); traced, in the caller's program.
        xp = jnp if is_traced((self.q, self.y)) else np
        q = xp.zeros(nq) if self.q is None else xp.asarray(self.q, float)
        y = xp.zeros(ny) if self.y is None else xp.asarray(self.y, float)
        return xp.concatenate([q, y])


class FreeTime(eqx.Module):
    """A free final time: `tdstar.BVP(h, t0, tdstar.FreeTime(guess), start, end)`.

    The horizon `T = t1 - t0` becomes an unknown of the shooting problem, with one
    more condition, the maximum principle's `H(z(t1)) = 0` (for the free final time
    of a problem with an autonomous Hamiltonian, time-independent ends and a terminal
    cost, if any, independent of time, as `BVP`'s `terminal_cost` is;
    docs/free_time.md). The shooting nodes sit at `t0 + s_k T` for fixed
    fractions `s_k` of the interval, so every segment is the flow of `T H` over
    `ds = 1 / segments` in the rescaled time `s = (t - t0) / T`: the solved `t1`, the
    node times and `Solution.evaluate` are all in physical time.

    A minimum-time problem needs a running cost that does not vanish, `L = 1 + ...`:
    with tdstar's convention `H = pA ydot^A + pq_i rho^i_A y^A - L`, a constant `c`
    added to the cost is `- c` added to `H` (docs/free_time.md).

    **Arguments:**

    - `guess`: a positive, finite guess of the horizon `T = t1 - t0`, the starting
        point of the shooting Newton iteration for `T` (a `tdstar.Solution` given as
        `guess` to `tdstar.solve` brings its own horizon instead). For a BVP built
        from a `tdstar.OptimalControlProblem` without a guess, `tdstar.solve` seeds
        the shooting with `tdstar.direct` on the fixed horizon `guess`.

    **Raises:** `ValueError` naming `guess` if it is not a finite scalar `> 0` (a
    traced guess, inside `jax.jit`, is not checked).
    """

    guess: Float[Array, ""]

    def __init__(self, guess):
        check_x64("tdstar.FreeTime")
        guess = _check_time("guess", guess)
        if not is_traced(guess) and not float(guess) > 0:
            raise ValueError(
                "`guess`, the horizon T = t1 - t0 to start from, must be > 0; got "
                f"{float(guess)}."
            )
        self.guess = guess


class BVP(eqx.Module):
    """A two-point boundary-value problem for Hamilton's equations on T*D.

    **Arguments:**

    - `hamiltonian`: a `tdstar.Hamiltonian`, or a `tdstar.OptimalControlProblem`
        (kept as `problem`, for `tdstar.direct`; its Hamiltonian is
        `problem.hamiltonian()`).
    - `t0`, `t1`: the ends of the time interval; `t1` may be
        `tdstar.FreeTime(guess)`, a free final time (solved for, with the condition
        `H(z(t1)) = 0`; docs/free_time.md).
    - `start`, `end`: `tdstar.Fixed(...)` conditions at `t0` and `t1` (each gives
        `nq + ny` conditions), or `None` for none.
    - `bc`: optional escape hatch, `bc(z0, z1, args) -> residual` (a 1-D array), for any
        other condition on the end states. With a free final time it gives the same
        conditions as for a fixed one (they may not depend on time: a `bc` cannot
        see `t1`); `H(z(t1)) = 0` is added for the extra unknown.
    - `terminal_cost`: optional, `terminal_cost(q, y, args) -> scalar`, a cost
        `phi(x(t1))` added to the running cost's integral. The components that `end`
        leaves free get the transversality condition `p(t1) = -d phi / dx` in place
        of `p = 0` (`tdstar._bvp.terminal`); with a free final time `H(z(t1)) = 0`
        stays (`phi` does not depend on time). It may depend only on free
        components. `tdstar.direct` adds it to the discrete cost, and the Solution's
        `cost` includes it.

    **Raises:** `ValueError` if the number of conditions is not `2 (nq + ny)` (the
    count given and the count needed are both named; with `bc`, when the solve first
    traces it), an end's arrays have the wrong shape, `bc` is not callable, a
    `terminal_cost` is not callable, is given without `end` or with an `end` that
    fixes every component (when the solve traces it: depends on a fixed
    component, named, or does not return a real scalar), or the
    times are not finite scalars with `t1 > t0`. Traced times (a BVP built inside
    `jax.jit`) are checked by the solve instead: `RESULTS.invalid_interval`.
    """

    hamiltonian: Hamiltonian
    t0: Float[Array, ""]
    t1: Float[Array, ""] | FreeTime
    start: Fixed | None
    end: Fixed | None
    bc: Callable | None = None
    problem: OptimalControlProblem | None = None
    terminal_cost: Callable | None = None

    def __init__(self, hamiltonian, t0, t1, start, end, *, bc=None,
                 terminal_cost=None):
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
        if bc is not None and not callable(bc):
            raise ValueError(
                "`bc` must be a function `bc(z0, z1, args) -> residual` or None; got "
                f"{type(bc).__name__}."
            )
        self.hamiltonian = hamiltonian
        self.t0 = _check_time("t0", t0)
        self.t1 = t1 if isinstance(t1, FreeTime) else _check_time("t1", t1)
        if (not isinstance(t1, FreeTime) and not is_traced((self.t0, self.t1))
                and not float(self.t1) > float(self.t0)):
            raise ValueError(
                f"The interval must run forward: `t1 > t0`; got t0={float(self.t0)}, "
                f"t1={float(self.t1)}."
            )
        self.start, self.end, self.bc = start, end, bc
        self.terminal_cost = _check_terminal(terminal_cost, end, hamiltonian)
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

    @property
    def free_time(self) -> bool:
        """Whether the final time is free (`t1` is a `tdstar.FreeTime`)."""
        return isinstance(self.t1, FreeTime)

    def horizon(self) -> Float[Array, ""]:
        """`t1 - t0` (a JAX array); for a free final time, the guess of it."""
        if self.free_time:
            return self.t1.guess
        return self.t1 - self.t0

    def valid_interval(self, horizon=None) -> Bool[Array, ""]:
        """Whether `t0` and the horizon are finite and the horizon `> 0` (for traced
        times, and for a solved free horizon, checked in the solve)."""
        horizon = self.horizon() if horizon is None else horizon
        return jnp.isfinite(self.t0) & jnp.isfinite(horizon) & (horizon > 0)


def _check_time(name, t):
    if not is_traced(t) and np.issubdtype(np.asarray(t).dtype, np.integer):
        t = np.asarray(t, dtype=float)  # an integer time is exact as a float
    t = check_float(name, t)
    if t.shape != ():
        raise ValueError(f"`{name}` must be a scalar; got shape {t.shape}.")
    _check_finite(name, t)
    return t


def _condition_counts(bvp: BVP):
    """The conditions given by `start` and `end` (each `nq + ny` or none)."""
    return bvp.n * (bvp.start is not None), bvp.n * (bvp.end is not None)


def check_bc_count(bvp: BVP, bc_residual):
    """Trace-time check that `bc` makes the shooting system square.

    A non-square system would be solved in the least-squares sense (lineax picks QR)
    and reported as converged at a point that is not a solution of the problem posed.
    """
    if jnp.ndim(bc_residual) > 1:
        raise ValueError(
            "`bc(z0, z1, args)` must return a scalar or a 1-D array of conditions; got "
            f"shape {jnp.shape(bc_residual)}."
        )
    n_bc = int(jnp.size(bc_residual))
    n_start, n_end = _condition_counts(bvp)
    if n_start + n_end + n_bc != 2 * bvp.n:
        raise ValueError(
            f"The boundary conditions give {n_start + n_end + n_bc} conditions "
            f"(start {n_start}, end {n_end}, bc {n_bc}) but 2 (nq + ny) = "
            f"{2 * bvp.n} are needed: `bc(z0, z1, args)` must return "
            f"{2 * bvp.n - n_start - n_end}."
        )


def embed_start(bvp: BVP, unknown):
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


def start_unknowns(bvp: BVP, z0):
    """The inverse of `embed_start` on a full state (for building guesses)."""
    ham = bvp.hamiltonian
    mask = bvp.start._masks(ham.nq, ham.ny, "start")
    n = bvp.n
    return jnp.where(mask, z0[n:], z0[:n])


def end_residual(bvp: BVP, z1, args=None):
    """The end's conditions at `z1`: a fixed component's value, a free one's
    transversality condition `p = 0`, or `p + d phi / dx = 0` with a terminal cost
    (`tdstar._bvp.terminal`)."""
    ham = bvp.hamiltonian
    mask = bvp.end._masks(ham.nq, ham.ny, "end")
    values = bvp.end._values(ham.nq, ham.ny)
    n = bvp.n
    momentum = z1[n:]
    if bvp.terminal_cost is not None:
        check_terminal_cost(bvp.terminal_cost, ham.nq, ham.ny, mask, args)
        momentum = momentum + terminal_gradient(bvp.terminal_cost, ham.nq, ham.ny,
                                                z1[:n], args)
    return jnp.where(mask, z1[:n] - values, momentum)


def end_cost(bvp: BVP, z1, args):
    """The terminal cost at the end state `z1` (zero without one)."""
    if bvp.terminal_cost is None:
        return jnp.zeros(())
    ham = bvp.hamiltonian
    return terminal_value(bvp.terminal_cost, ham.nq, ham.ny, z1[: bvp.n], args)


def _check_terminal(terminal_cost, end, hamiltonian):
    if terminal_cost is None:
        return None
    if not callable(terminal_cost):
        raise ValueError(
            "`terminal_cost` must be a function `terminal_cost(q, y, args) -> "
            f"scalar` or None; got {type(terminal_cost).__name__}."
        )
    if end is None:
        raise ValueError(
            "`terminal_cost` needs `end` as a `tdstar.Fixed` (its free components get "
            "the transversality condition `p = -d terminal_cost / dx`); conditions "
            "given through `bc` have none."
        )
    if end._masks(hamiltonian.nq, hamiltonian.ny, "end").all():
        raise ValueError(
            "`terminal_cost` was given but `end` fixes every component of (q, y): "
            "there is nothing for it to weigh. Leave the penalised components free "
            "(`tdstar.Fixed(q=None)`, `free_q=...`, `free_y=...`)."
        )
    return terminal_cost


def node_times(bvp: BVP, segments: int, horizon=None):
    """The node times `t0 + s_k T`, `s_k = k / segments`, for the horizon `T`
    (default `bvp.horizon()`: `t1 - t0`, or a free final time's guess)."""
    horizon = bvp.horizon() if horizon is None else horizon
    return uniform_grid(bvp.t0, horizon, segments)


def replace_field(module, name: str, value):
    """A shallow copy of an equinox Module with the field `name` replaced, its other
    fields shared. Unlike `eqx.tree_at` it does not flatten and rebuild the tree (a
    BVP, its problem and Hamiltonian), which is costly on every free-time solve's
    host path; no converter or check runs, so it is for values of the field's type
    already checked."""
    new = copy.copy(module)
    object.__setattr__(new, name, value)
    return new


def with_horizon(bvp: BVP, horizon) -> BVP:
    """For a free final time, the same BVP with `horizon` as the guess of `T` (what
    the compiled solve starts from, a traced leaf: a new value does not recompile);
    a fixed-time BVP unchanged."""
    if not bvp.free_time:
        return bvp
    t1 = replace_field(bvp.t1, "guess", jnp.asarray(horizon, dtype=float))
    return replace_field(bvp, "t1", t1)


def fixed_horizon(bvp: BVP, horizon) -> BVP:
    """The fixed-time BVP on `[t0, t0 + horizon]` (for a free final time's seed)."""
    return replace_field(bvp, "t1", bvp.t0 + jnp.asarray(horizon, dtype=float))


@persistent_jit
def _mechanics_at(system, qs, args):
    return jax.vmap(lambda q: (system.G(q, args), system.rho(q, args)))(qs)


def check_mechanics_at_ends(bvp: BVP, args) -> None:
    """For a BVP built from a problem, check its metric and frame at the prescribed
    boundary configurations, with the `args` of the call (concrete): the metric
    symmetric and positive definite, the frame of full rank, both finite
    (`NonholonomicSystem.check`). A metric that is not symmetric gave a wrong
    Hamiltonian (the built one reads one triangle of `G^D`), one that is singular or
    indefinite a failure deep inside. Does nothing for a Hamiltonian given by hand,
    traced values, or ends without a prescribed `q`.

    **Raises:** `ValueError` naming the failed check and the boundary point.
    """
    problem = bvp.problem
    if problem is None or problem.ny == 0:
        return  # (a kinematic system has no metric; its frame's shape is checked
        # where it is traced)
    points = [(name, end.q) for name, end in (("t0", bvp.start), ("t1", bvp.end))
              if end is not None and end.q is not None]
    if not points or is_traced((args, [q for _, q in points])):
        return
    qs = np.stack([np.asarray(q, float) for _, q in points])
    G, rho = _mechanics_at(problem.system, qs, args)
    for (name, _), q, g, r in zip(points, qs, np.asarray(G), np.asarray(rho)):
        check_values(g, r, problem.ny,
                     f"at the boundary configuration q({name}) = {np.array2string(q)}")
