"""`tdstar.ConstrainedSolution`, the answer of `tdstar.solve_constrained`
(`tdstar._shooting.constrained`): the arcs of a state-constrained extremal between its
junctions (touch points, the ends of boundary arcs), what a warm start reads off it,
and its file (`ConstrainedSolution.save`, `ConstrainedSolution.load`)."""

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._bvp import files
from .._bvp.bvp import BVP
from .._bvp.solution import (
    AlongArcs,
    Solution,
    solution_arrays,
    solution_from_arrays,
)
from .._core.checks import check_instance
from .._core.results import result_code, result_from_code, RESULTS
from .._model.constraints import interior_problem, unconstrained_problem
from .._model.problem import OptimalControlProblem
from .boundary_arcs import boundary_hamiltonian, BoundaryControls


# The marker of a constrained solution's file; its arcs and seed are each held as a
# `Solution`'s file (`Solution.save`) under the prefixes `arcs.<a>/` and `seed/`.
FORMAT = "tdstar.ConstrainedSolution 1"
# Each field but the arcs', the seed's and `entry_multipliers.<b>`: the dtype kinds
# and the shape, in the sizes K (touches), B (boundary arcs), J (junctions), A (arcs).
_FIELDS = {
    "converged": ("b", ()), "result": ("iu", ()), "iterations": ("iu", ()),
    "residual": ("f", ()), "cost": ("f", ()), "t0": ("f", ()), "t1": ("f", ()),
    "violation": ("f", ()), "touch_times": ("f", ("K",)),
    "multipliers": ("f", ("K",)), "seed_multipliers": ("f", ("K",)),
    "components": ("iu", ("K",)), "entry_times": ("f", ("B",)),
    "exit_times": ("f", ("B",)), "arc_components": ("iu", ("B",)),
    "orders": ("iu", ("B",)), "junction_times": ("f", ("J",)),
    "arc_hamiltonians": ("i", ("A", 2)),
}
# `arc_hamiltonians`' rows: (component, order) of a boundary arc, or these.
_INTERIOR, _SEED = (-1, 0), (-2, 0)


class ConstrainedSolution(AlongArcs):
    """The result of `tdstar.solve_constrained`: an extremal of a state-constrained
    problem made of arcs between touch points.

    **Fields:**

    - `converged`, `result`, `iterations`, `residual`: as for `tdstar.Solution`, of
        the touch-point shooting.
    - `cost`: the cost along the arcs (no barrier in it).
    - `t0`, `t1`: the ends.
    - `touch_times`: the times where a constraint component is active, increasing.
    - `components`: which component of `g` is active at each touch time.
    - `multipliers`: the jumps `nu >= 0` of the costate there,
        `p(tau+) = p(tau-) - nu dg_i/d(q, y)` (the measure of the constraint's
        multiplier, an atom at each touch point).
    - `violation`: `max(0, -min g)` over a grid of 4001 times on the arcs (`inf`
        where not measured: a boundary arc left unsolved).
    - `arcs`: one `tdstar.Solution` per arc, with the unconstrained Hamiltonian.
    - `seed`: the last `tdstar.direct` solution of the interior-penalty problem.
    - `seed_multipliers`: the seed's multipliers `sum h mu / g_i` over each touch's
        intervals (the barrier's estimate of `multipliers`).
    - `entry_times`, `exit_times`: the ends of each boundary arc, where a component
        is active on an interval (`tdstar._shooting.boundary_arcs`).
    - `arc_components`, `orders`: each boundary arc's component of `g` and its
        order `k` (the first time derivative of `g_i` in which `u` appears).
    - `entry_multipliers`: each boundary arc's `k` costate jumps at the entry,
        `p(t_in+) = p(t_in-) - sum_j pi_j dg_i^(j)/d(q, y)` (the costate is
        continuous at the exit).
    - `junction_times`: the touch, entry and exit times together, increasing (the
        ends of `arcs`).

    **Methods:** `evaluate(t)`, `states(t)`, `controls(t)` along the whole extremal,
    as for `tdstar.Solution` (at a junction time, the arc after it);
    `boundary_multiplier(t)`, the multiplier `eta` on the boundary arcs; `save(path)`
    and `tdstar.ConstrainedSolution.load(path, problem)`, its file. A converged one
    is a `guess` for `tdstar.solve_constrained` at nearby `args` (a warm start, as
    `tdstar.sweep` takes them).
    """

    converged: Bool[Array, ""]
    result: RESULTS
    iterations: Int[Array, ""]
    residual: Float[Array, ""]
    cost: Float[Array, ""]
    t0: Float[Array, ""]
    t1: Float[Array, ""]
    touch_times: Float[Array, " K"]
    multipliers: Float[Array, " K"]
    violation: Float[Array, ""]
    arcs: tuple[Solution, ...]
    seed: Solution
    seed_multipliers: Float[Array, " K"]
    entry_times: Float[Array, " B"]
    exit_times: Float[Array, " B"]
    entry_multipliers: tuple[Float[Array, " k"], ...]
    junction_times: Float[Array, " J"]
    components: tuple[int, ...] = eqx.field(static=True)
    arc_components: tuple[int, ...] = eqx.field(static=True)
    orders: tuple[int, ...] = eqx.field(static=True)

    @property
    def _breaks(self):
        return self.junction_times

    def boundary_multiplier(self, t):
        """`eta(t)` on the boundary arcs, the multiplier of the arc's equation
        `g^(k)(x, u) = 0` (`dP/du + eta dg^(k)/du = 0`, `P` the pre-Hamiltonian;
        `tdstar._shooting.boundary_arcs`), 0 on the other arcs; `t` scalar or 1-D,
        concrete."""
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.zeros(ts.shape)
        k = np.searchsorted(np.asarray(self.junction_times), ts, side="right")
        for j in np.unique(k):
            fn = self.arcs[j].hamiltonian.optimal_controls_fn
            if not hasattr(fn, "multiplier"):
                continue
            z = self.arcs[j].states(jnp.asarray(ts[k == j]))
            ham = self.arcs[j].hamiltonian
            out[k == j] = np.asarray(jax.vmap(
                lambda z: fn.multiplier(*ham.split(z), self.arcs[j].args))(z))
        return out[0] if np.ndim(t) == 0 else out

    def save(self, path) -> None:
        """Save to an `.npz` file (`.npz` is appended if `path` lacks it), as
        `tdstar.Solution.save` does: every array round-trips bit for bit, `args`
        without pickling, every field with a checksum, the write atomic. Each arc
        and the seed are held as a Solution's file is (with the fingerprint of its
        Hamiltonian), beside the junctions, jumps and structure.

        **Arguments:**

        - `path`: the file, a `str` or `os.PathLike`.

        **Raises:** as `tdstar.Solution.save` (`args` that cannot be saved, naming
        where; `OSError` from the file system, any old file intact).
        """
        arrays = {k: np.asarray(getattr(self, k)) for k in _FIELDS
                  if k not in ("result", "arc_hamiltonians")}
        arrays["result"] = np.asarray(result_code(self.result))
        for k in ("components", "arc_components", "orders"):
            arrays[k] = np.asarray(getattr(self, k), dtype=np.int64).reshape(-1)
        arrays["arc_hamiltonians"] = np.array(
            [_arc_kind(arc, self.seed) for arc in self.arcs], np.int64).reshape(-1, 2)
        for b, pi in enumerate(self.entry_multipliers):
            arrays[f"entry_multipliers.{b}"] = np.asarray(pi)
        for prefix, sol in [(f"arcs.{a}/", arc) for a, arc in enumerate(self.arcs)] + [
            ("seed/", self.seed)
        ]:
            arrays.update({prefix + k: v for k, v in solution_arrays(sol).items()})
        arrays["format"] = np.asarray(FORMAT)
        arrays["digest"] = files.digests(arrays)
        files.write_atomically(path, arrays)

    @staticmethod
    def load(path, problem: OptimalControlProblem | None = None, *,
             integrator=None) -> "ConstrainedSolution":
        """Load a `tdstar.ConstrainedSolution` saved with `ConstrainedSolution.save`.

        **Arguments:**

        - `path`: the `.npz` file (`.npz` may be left off).
        - `problem`: the `tdstar.OptimalControlProblem` with `constraints` it was
            solved for, from which the arcs' Hamiltonians (the unconstrained one, a
            boundary arc's `H_b`, the seed's barrier problem's) are rebuilt and
            checked against each one's fingerprint, as `tdstar.load` checks its
            `hamiltonian`. Without it, the arrays load without Hamiltonians (no
            `evaluate`, no warm start).
        - `integrator`: as for `tdstar.load`, for an integrator the file cannot
            rebuild (the arcs and the seed are checked against it).

        **Returns:** the `tdstar.ConstrainedSolution`, every array and `args` equal
        bit for bit to those saved.

        **Raises:** `ValueError`, naming the file and the field (for an arc's or the
        seed's, prefixed `arcs.<a>/` or `seed/`), for a file that is not a
        constrained solution's, a field of the wrong dtype or shape, sizes that do
        not agree (the touches', the boundary arcs', the junctions', the arcs'), a
        field that does not match its checksum (altered after saving), and as
        `tdstar.load` for each arc and the seed; for a `problem` without
        `constraints` or whose Hamiltonians differ from the fingerprints.
        """
        path = os.fspath(path)
        if not os.path.exists(path) and os.path.exists(path + ".npz"):
            path = path + ".npz"
        return _load(path, files.read_arrays(path), problem, integrator)


def check_constrained_guess(guess, bvp: BVP, segments: int) -> None:
    """Refuse a `guess` for `solve_constrained` that cannot start its shooting: not a
    converged `tdstar.ConstrainedSolution` with one arc more than junctions, each on
    `segments` segments, of `bvp`'s state size and interval.

    **Raises:** `ValueError` naming `guess` and what does not match.
    """
    check_instance("guess", guess, ConstrainedSolution, "tdstar.ConstrainedSolution")
    why = None
    if not bool(guess.converged):
        message = (RESULTS[guess.result].splitlines() or ["converged is False"])[0]
        why = (f"it did not converge ({message!r:.80}): its arcs are no extremal to "
               "start from")
    elif len(guess.arcs) != guess.junction_times.shape[0] + 1:
        why = (f"it has {len(guess.arcs)} arcs for {guess.junction_times.shape[0]} "
               "junctions")
    elif any(arc.zs.shape != (segments + 1, 2 * bvp.n) for arc in guess.arcs):
        shapes = sorted({arc.zs.shape for arc in guess.arcs})
        why = (f"its arcs' node states have the shapes {shapes}, not "
               f"({segments + 1}, {2 * bvp.n}) (`segments={segments}` per arc, the "
               "state size of `bvp`): solve with the guess's `segments`")
    elif not (np.array_equal(np.asarray(guess.t0), np.asarray(bvp.t0))
              and np.array_equal(np.asarray(guess.t1), np.asarray(bvp.t1))):
        why = (f"it is on [{float(guess.t0)}, {float(guess.t1)}], the BVP on "
               f"[{float(bvp.t0)}, {float(bvp.t1)}]")
    if why is not None:
        raise ValueError(
            "`guess` must be a converged tdstar.ConstrainedSolution of this BVP: "
            f"{why}."
        )


def constraint_pattern(sol: ConstrainedSolution):
    """A converged solution's structure as `Junctions` takes it: `(events, points,
    jumps)`, the events `(kind, component, order)` in the order of their first
    junction time, the junctions `(what, event)` in the order of their times (the
    order `junction_times` holds them in: `_checked` refuses any other) and the jumps
    in the order of the events."""
    events = [(float(t), ("touch", i, 0), nu[None]) for t, i, nu in zip(
        np.asarray(sol.touch_times), sol.components, sol.multipliers)]
    events += [(float(t), ("arc", i, k), pi) for t, i, k, pi in zip(
        np.asarray(sol.entry_times), sol.arc_components, sol.orders,
        sol.entry_multipliers)]
    events.sort(key=lambda e: e[0])
    firsts = [t for t, _, _ in events]
    points = []
    for e, (t, (kind, _, _), _) in enumerate(events):
        points.append((t, "touch" if kind == "touch" else "entry", e))
    for t_out, t_in in zip(np.asarray(sol.exit_times), np.asarray(sol.entry_times)):
        points.append((float(t_out), "exit", firsts.index(float(t_in))))
    points.sort(key=lambda p: (p[0], p[1] != "entry"))
    return (tuple(event for _, event, _ in events),
            tuple((what, e) for _, what, e in points),
            jnp.concatenate([jnp.zeros(0)] + [jumps for *_, jumps in events]))


def _arc_kind(arc: Solution, seed: Solution) -> tuple[int, int]:
    """An arc's row of `arc_hamiltonians`: the seed's (an unsolved boundary arc's
    answer is the seed, as one arc), a boundary arc's `(component, order)`, or
    interior."""
    fn = getattr(arc.hamiltonian, "optimal_controls_fn", None)
    if isinstance(fn, BoundaryControls):
        return fn.shift.component, fn.shift.order
    if eqx.tree_equal(arc.hamiltonian, seed.hamiltonian) is True:
        return _SEED
    return _INTERIOR


def _load(path: str, data: dict, problem, integrator) -> ConstrainedSolution:
    def fail(field, why):
        raise ValueError(
            f"{path!r} is not a valid tdstar constrained solution file: its field "
            f"`{field}` {why}."
        )

    fmt = data.get("format")
    if fmt is None or fmt.dtype.kind != "U" or fmt.shape != () or str(fmt) != FORMAT:
        raise ValueError(
            f"{path!r} is not a tdstar constrained solution file (one written by "
            "`ConstrainedSolution.save`): "
            + ("it has no `format`" if fmt is None else
               f"its format is {str(fmt)!r:.80}, not {FORMAT!r}")
            + (" (a `Solution.save` file: `tdstar.load` reads it)"
               if fmt is not None and str(fmt) == files.FORMAT else "") + "."
        )
    missing = [k for k in (*_FIELDS, "digest") if k not in data]
    if missing:
        fail(missing[0], "is missing")
    sizes = {}
    for field, (kinds, shape) in _FIELDS.items():
        value = data[field]
        if value.dtype.kind not in kinds or value.ndim != len(shape):
            fail(field, f"must be of kind {kinds!r} with {len(shape)} axes; it is "
                 f"{value.dtype} of shape {value.shape}")
        for name, n in zip(shape, value.shape):
            if isinstance(name, int):
                if n != name:
                    fail(field, f"must have shape {shape}; it has {value.shape}")
            elif sizes.setdefault(name, (n, field))[0] != n:
                fail(field, f"has {n} entries where `{sizes[name][1]}` has "
                     f"{sizes[name][0]}")
    K, B = len(data["components"]), len(data["arc_components"])
    J, A = len(data["junction_times"]), len(data["arc_hamiltonians"])
    kinds = [tuple(int(c) for c in row) for row in data["arc_hamiltonians"]]
    if A != J + 1:
        fail("arc_hamiltonians", f"has {A} arcs for {J} junctions")
    if kinds == [_SEED]:
        if K or B:
            fail("arc_hamiltonians", "holds the seed alone, with junctions")
    elif J != K + 2 * B or any(k == _SEED for k in kinds):
        fail("junction_times", f"holds {J} junctions for {K} touches and {B} "
             "boundary arcs (one each, two each), or an arc is the seed's")
    orders = data["orders"]
    if np.any((orders < 1) | (orders > 3)) or np.any(data["components"] < 0) or (
        np.any(data["arc_components"] < 0)
    ):
        fail("orders", "or a component is out of range (orders 1..3, components >= 0)")
    code = data["result"]
    if not 0 <= int(code) < len(RESULTS):
        fail("result", f"holds the code {int(code)}, not one of `tdstar.RESULTS`")
    if bool(data["converged"]) != (int(code) == int(result_code(RESULTS.successful))):
        fail("converged", f"is {bool(data['converged'])} where `result` is {int(code)}")
    arcs = [f"arcs.{a}/" for a in range(A)]
    expected = set(_FIELDS) | {"format", "digest"} | {
        f"entry_multipliers.{b}" for b in range(B)}
    for key in data:
        prefix = next((p for p in arcs + ["seed/"] if key.startswith(p)), None)
        if key not in expected and prefix is None:
            fail(key, "is not one that `ConstrainedSolution.save` writes")
    for b in range(B):
        pi = data[f"entry_multipliers.{b}"]
        if pi.dtype.kind != "f" or pi.shape != (int(orders[b]),):
            fail(f"entry_multipliers.{b}", f"must be {int(orders[b])} floats (the "
                 f"arc's order); it is {pi.dtype} of shape {pi.shape}")
    try:
        saved = json.loads(str(data["digest"]))
    except json.JSONDecodeError:
        saved = None
    if not isinstance(saved, dict) or set(saved) != set(data) - {"digest"}:
        fail("digest", "does not list the file's other fields")
    for field in sorted(saved):
        if saved[field] != files.digest(data[field]):
            fail(field, "does not match its checksum in `digest`: the file was "
                 "altered or damaged after `ConstrainedSolution.save` wrote it")

    hams = {}
    if problem is not None:
        check_instance("problem", problem, OptimalControlProblem,
                       "tdstar.OptimalControlProblem")
        if problem.constraints is None:
            raise ValueError(
                "`problem` must be the `tdstar.OptimalControlProblem(..., "
                "constraints=g)` the file was solved for; it has no `constraints`."
            )
        interior = unconstrained_problem(problem)
        hams[_INTERIOR] = interior.hamiltonian()
        hams[_SEED] = interior_problem(problem).hamiltonian()
        for kind in set(kinds) - {_INTERIOR, _SEED}:
            hams[kind] = boundary_hamiltonian(interior, problem.constraints,
                                              hams[_INTERIOR], *kind)

    def part(prefix, kind):
        sub = {k[len(prefix):]: v for k, v in data.items() if k.startswith(prefix)}
        return solution_from_arrays(f"{path} ({prefix[:-1]})", sub, hams.get(kind),
                                    integrator)

    arrays = {k: jnp.asarray(data[k]) for k in _FIELDS
              if k not in ("result", "arc_hamiltonians")}
    for k in ("components", "arc_components", "orders"):
        arrays[k] = tuple(int(c) for c in data[k])
    return ConstrainedSolution(
        **arrays, result=result_from_code(code),
        arcs=tuple(part(p, kind) for p, kind in zip(arcs, kinds)),
        seed=part("seed/", _SEED),
        entry_multipliers=tuple(jnp.asarray(data[f"entry_multipliers.{b}"])
                                for b in range(B)))
