"""`tdstar.sweep` on a problem with state `constraints`: a loop of
`tdstar.solve_constrained` over the points, each warm-started from the one before.

A constrained extremal is made of arcs between junctions (touch points, the ends of
boundary arcs), and which components touch or ride the boundary, in which order,
fixes the shape of its shooting: along a sweep that structure may change (a touch
point appears as an obstacle grows, a touch widens into a boundary arc), so the
points cannot be one traced program over the batch as the mechanical sweep's are.
Instead each point is its own call, with `args` traced inside the compiled shooting,
so that every point of one structure reuses one compiled program.

`Continuation`: the first point from no guess (the interior-penalty seed), or from
the `guess` given; each next point from the previous converged point's solution
(`solve_constrained(..., guess=...)`: its junction times, jumps and node states, no
seed). Where that fails (the shooting does not converge, or the check finds the path
crossing the boundary, a negative multiplier, junctions out of order: the structure
has changed), the point is solved again from no guess, and marked `fell_back`.
`Independent`: every point from no guess (or from the one `guess` given).
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool

from .._core.results import RESULTS, ShootingError
from .._core.tracing import top_level
from .._shooting.constrained import ConstrainedSolution, solve_constrained
from .._shooting.continuation_newton import ContinuationNewton
from .args import split_args
from .batching import Independent
from .continuation import Continuation
from .progress import AbstractProgressMeter


class ConstrainedSweep(eqx.Module):
    """The result of `tdstar.sweep` on a problem with state `constraints`: one
    `tdstar.ConstrainedSolution` per parameter value.

    It reads as the mechanical sweep's batched `tdstar.Solution` does: `cost`,
    `converged`, `result`, `residual` and `iterations` are arrays with one entry per
    point (`costs` and `results` are the same as `cost` and `result`), `sweep[i]`
    is point `i` (a `tdstar.ConstrainedSolution`) and `len(sweep)` the number of
    points.

    **Fields:**

    - `solutions`: the points' `tdstar.ConstrainedSolution`s, in the order of `args`.
    - `args`: the parameter values, as given to `tdstar.sweep`.
    - `warm`: per point, whether its answer came from the previous point's solution
        (`solve_constrained(..., guess=...)`, no interior-penalty seed).
    - `fell_back`: per point, whether the warm start failed (the structure changed,
        or the shooting did not converge) and the point was solved again from no
        guess.

    **Properties:** the arrays above; each point's structure, `components` (the
    touching components), `arc_components` and `orders` (the boundary arcs'), and
    `structures`, the three together per point; each point's `touch_times`,
    `multipliers`, `entry_times`, `exit_times` and `junction_times` (tuples of
    arrays: their lengths change with the structure).
    """

    solutions: tuple[ConstrainedSolution, ...]
    args: Any
    warm: Bool[Array, " batch"]
    fell_back: Bool[Array, " batch"]

    def __len__(self) -> int:
        return len(self.solutions)

    def __getitem__(self, i) -> ConstrainedSolution:
        return self.solutions[i]

    def _stack(self, field):
        return jnp.stack([getattr(s, field) for s in self.solutions])

    @property
    def converged(self):
        return self._stack("converged")

    @property
    def cost(self):
        return self._stack("cost")

    @property
    def residual(self):
        return self._stack("residual")

    @property
    def iterations(self):
        return self._stack("iterations")

    @property
    def result(self) -> RESULTS:
        """The points' result codes, a batch of `tdstar.RESULTS` as a batched
        Solution's `result`."""
        return jtu.tree_map(lambda *codes: jnp.stack(codes),
                            *[s.result for s in self.solutions])

    costs = cost
    results = result

    def _each(self, field):
        return tuple(getattr(s, field) for s in self.solutions)

    @property
    def components(self) -> tuple:
        return self._each("components")

    @property
    def arc_components(self) -> tuple:
        return self._each("arc_components")

    @property
    def orders(self) -> tuple:
        return self._each("orders")

    @property
    def structures(self) -> tuple:
        """Per point `(components, arc_components, orders)`."""
        return tuple(zip(self.components, self.arc_components, self.orders))

    @property
    def touch_times(self) -> tuple:
        return self._each("touch_times")

    @property
    def multipliers(self) -> tuple:
        return self._each("multipliers")

    @property
    def entry_times(self) -> tuple:
        return self._each("entry_times")

    @property
    def exit_times(self) -> tuple:
        return self._each("exit_times")

    @property
    def junction_times(self) -> tuple:
        return self._each("junction_times")


def sweep_constrained(bvp, args, *, guess, mode, in_axes, segments, integrator,
                      steps, root_finder, max_steps, chunk_size, progress_meter,
                      throw) -> ConstrainedSweep:
    """`tdstar.sweep` for a BVP whose problem has `constraints` (module docstring);
    the arguments are `tdstar.sweep`'s, `bvp` and `args` as `solve_constrained`
    takes them.

    **Raises:** `ValueError` under `jax.jit` or with traced `args`, for
    `tdstar.Arclength`, a `chunk_size`, a `Continuation` predictor other than
    `"quartic"` (the default) or `"none"` or other `max_halvings`, `Independent`
    with `vmap=True` or `devices`, a root finder that is not an optimistix one (as
    `tdstar.ContinuationNewton`), a `guess` that is not a
    `tdstar.ConstrainedSolution`; and as `split_args` and `solve_constrained`.
    `tdstar.ShootingError` with `throw=True` if a point failed.
    """
    if not top_level(bvp, args):
        raise ValueError(
            "`tdstar.sweep` on a problem with `constraints` runs eagerly, not under "
            "jax.jit, jax.vmap or jax.grad: the arcs of a constrained extremal (which "
            "components touch or ride the boundary) may change along the sweep, so the "
            "points cannot be one traced program; it solves them one after another "
            "(each point's `args` traced in its compiled shooting). Call it outside "
            "the transformation."
        )
    if not isinstance(mode, (Continuation, Independent)):
        raise ValueError(
            "`mode` must be `tdstar.Continuation()` or `tdstar.Independent()` for a "
            f"problem with `constraints`; got {type(mode).__name__}: arclength "
            "continuation follows one smooth branch of one shooting, and a "
            "constrained extremal's arcs (its shooting's unknowns) may change along it."
        )
    if chunk_size is not None:
        raise ValueError(
            "`chunk_size` does not apply to a problem with `constraints`: its points "
            f"are solved one call each, not in compiled chunks; got {chunk_size}."
        )
    continuation = isinstance(mode, Continuation)
    if continuation and (mode.predictor not in ("quartic", "none")
                         or mode.max_halvings != Continuation().max_halvings):
        raise ValueError(
            "`Continuation(predictor=..., max_halvings=...)` do not apply to a "
            "problem with `constraints`: each point starts from the previous point's "
            "solution (as predictor 'none'), and a failed start is solved again from "
            f"no guess, not halved; got predictor={mode.predictor!r}, "
            f"max_halvings={mode.max_halvings}."
        )
    if not continuation and (mode.vmap or mode.devices is not None):
        raise ValueError(
            "`Independent(vmap=..., devices=...)` do not apply to a problem with "
            "`constraints`: its points are solved one call each on the default device "
            "(their shootings' shapes differ with their arcs); got "
            f"vmap={mode.vmap}, devices={mode.devices}."
        )
    if isinstance(root_finder, ContinuationNewton) or not (
        root_finder is None or isinstance(root_finder, optx.AbstractRootFinder)
    ):
        raise ValueError(
            "`root_finder` must be an optimistix root finder (e.g. "
            "`optimistix.Newton(rtol=1e-10, atol=1e-10)`, solve_constrained's "
            "default) or None for a problem with `constraints`; "
            f"{type(root_finder).__name__} is not accepted by "
            "tdstar.solve_constrained (`tdstar.ContinuationNewton` carries its "
            "Jacobian across the points of one compiled sweep)."
        )
    if guess is not None and not isinstance(guess, ConstrainedSolution):
        raise ValueError(
            "`guess` must be None or a tdstar.ConstrainedSolution (of this BVP, on "
            "the same `segments`) for a problem with `constraints`; got "
            f"{type(guess).__name__}."
        )
    if not isinstance(progress_meter, AbstractProgressMeter):
        raise ValueError(
            "`progress_meter` must be a `tdstar.AbstractProgressMeter` (e.g. "
            f"`tdstar.TextProgressMeter()`); got {progress_meter!r}."
        )
    dyn, fixed, batch = split_args(args, in_axes, False)
    options = dict(segments=segments, root_finder=root_finder, max_steps=max_steps,
                   throw=False)
    if integrator is not None:
        options["integrator"] = integrator
    if steps is not None:
        options["steps"] = steps

    def point(i):
        return jtu.tree_map(lambda d, f: f if d is None else d[i], dyn, fixed,
                            is_leaf=lambda x: x is None)

    solutions, warm, fell_back = [], [], []
    state = progress_meter.init(batch, "tdstar.sweep")
    start = guess
    try:
        for i in range(batch):
            a = point(i)
            sol, from_guess, failed_start = None, False, False
            if start is not None:
                sol = solve_constrained(bvp, a, guess=start, **options)
                from_guess = bool(sol.converged)
                failed_start = not from_guess
            if not from_guess:
                sol = solve_constrained(bvp, a, **options)
            solutions.append(sol)
            warm.append(from_guess)
            fell_back.append(failed_start)
            if continuation and bool(sol.converged):
                start = sol
            state = progress_meter.update(state, 1, int(not bool(sol.converged)))
    finally:
        progress_meter.close(state)
    # (device_put: jnp.asarray of a list compiles a conversion per length.)
    out = ConstrainedSweep(tuple(solutions), args,
                           jax.device_put(np.asarray(warm, bool)),
                           jax.device_put(np.asarray(fell_back, bool)))
    if throw and not bool(np.all(np.asarray(out.converged))):
        failed = np.flatnonzero(~np.asarray(out.converged))
        first = int(failed[0])
        err = ShootingError(
            f"tdstar.sweep: {failed.size} of {batch} points of the constrained problem "
            f"failed (indices {', '.join(str(i) for i in failed[:10])}"
            f"{', ...' if failed.size > 10 else ''}). The first, point {first}: "
            f"{RESULTS[solutions[first].result]}\nThe partial results are attached "
            "as `error.solution`; pass `throw=False` to get them returned."
        )
        err.solution = out
        raise err
    return out
