"""Pseudo-arclength continuation: the `tdstar.Arclength` mode of `tdstar.sweep`.

Natural-parameter continuation solves `R(u, lam) = 0` for `u` at given values of the
parameter `lam`; at a fold (turning point) the branch turns back in `lam`, the
shooting Jacobian `R_u` is singular and no value beyond it has a nearby solution.
Pseudo-arclength continuation (Keller 1977; the PALC of BifurcationKit.jl) follows
the branch as a curve in `x = (u, lam)` instead: from a point `x_k` with unit tangent
`t_k` (the null vector of `[R_u, R_lam]`), the predictor `x_k + ds t_k` is corrected
by Newton's method on the bordered system

    R(u, lam) = 0,    <t_k, x - x_k> = ds,

whose Jacobian `[[R_u, R_lam], [t_k^T W]]` stays regular at folds. The inner product
is BifurcationKit's `DotTheta`: `<a, b> = theta/nu a_u . b_u + (1 - theta) a_lam b_lam`
(`W` its diagonal weights, `nu` the number of shooting unknowns).

Every evaluation along the branch (the first solve, the corrector of each step, the
events' location) is one call of `_evaluate` inside one `lax.while_loop` per branch
point, all in one `lax.scan`: one compiled program for the whole branch.
"""

import math
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._core.checks import check_int, is_traced, traced_args
from .._core.results import RESULTS
from .._core.tracing import persistent_jit
from .._shooting.continuation_newton import ContinuationNewton
from .args import to_solution
from .batching import (
    chunk_ready,
    interrupted,
    slice_tree,
    SweepInterrupted,
    wait_until_ready,
)
from .corrector import _Context
from .parameter import _as_path, _with, parameter_start
from .walk import _arclength_chunk, _BRANCH_POINT, _Carry, _Config, _FOLD, _Record


def _check_number(name, value, *, positive=False, finite=True):
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        if is_traced(value):
            return value
        if eqx.is_array(value) and jnp.ndim(value) == 0:
            value = float(value)
        else:
            raise ValueError(f"`{name}` must be a real number; got {value!r}.")
    value = float(value)
    if math.isnan(value) or (finite and math.isinf(value)):
        raise ValueError(f"`{name}` must be {'finite' if finite else 'a number'}; "
                         f"got {value!r}.")
    if positive and not value > 0:
        raise ValueError(f"`{name}` must be > 0; got {value!r}.")
    return value




class Arclength(eqx.Module):
    """Pseudo-arclength continuation in one scalar parameter of `args`, through folds.

    The mode of `tdstar.sweep` for following a branch of solutions where it turns
    back in the parameter (a fold, where natural-parameter continuation stops) and
    for finding its folds and branch points. In this mode `args` holds the starting
    value of the parameter (a scalar, e.g. `{"lam": 1.0}`), not an array of values;
    the branch is parametrised by the arclength in (shooting unknowns, parameter).

    Each step predicts along the unit tangent (the null vector of the exact shooting
    Jacobian `[R_u, R_lam]`, from the bordered system `[[R_u, R_lam], [t^T W]]`;
    from the third point on, along the cubic Hermite extrapolation through the last
    two points and their tangents) and corrects by Newton's method on the shooting
    equations plus the pseudo-arclength condition `<t, x - x_k> = ds` (a chord
    iteration with the last point's exact bordered Jacobian, refreshed when it
    contracts slowly, as `tdstar.ContinuationNewton`). A step that fails is halved;
    one whose chord iteration converged without a refreshed Jacobian (it contracted
    by at least `ContinuationNewton.refresh` at every correction: the step is well
    inside the corrector's reach) lets the next grow by `grow`. Between two points,
    a fold is detected where the parameter's component of the tangent changes sign
    and a branch point where the sign of the determinant of the bordered Jacobian
    changes; each is located by the Illinois (secant) method on that quantity along
    the branch, with a corrector solve at every trial, to round-off.

    **Arguments:**

    - `parameter`: where the followed parameter is in `args`: a key (`"lam"` for
        `args = {"lam": 1.0}`), or a tuple of keys (or attribute names) for a
        nested one (`("p", "lam")` for `args = {"p": {"lam": 1.0}}`). Its value in
        `args` is the starting value, a real scalar; the other leaves of `args` are
        held fixed.
    - `ds`: the first step (`> 0`), in the norm below.
    - `max_steps`: the number of points of the branch, the first solve included
        (the sweep's own `max_steps` remains the corrector's iteration limit).
    - `ds_min`: the smallest step: a step halved below it ends the branch (the last
        point is reported failed, with its cause). Default `ds / 1024` (10 halvings).
    - `ds_max`: the largest step. Default `16 ds`.
    - `direction`: `+1` (default) or `-1`: whether the parameter first increases or
        decreases.
    - `p_min`, `p_max`: the range of the parameter. The branch ends where it leaves
        the range; its last point is then placed on the bound (located like an
        event). Default: unbounded.
    - `theta`: the weight of the unknowns in the inner product `<a, b> = theta/nu
        a_u . b_u + (1 - theta) a_lam b_lam` (BifurcationKit's `DotTheta`, `nu` the
        number of shooting unknowns), in `(0, 1)`; default `0.5`.
    - `grow`: the factor (`>= 1`) by which a fast step grows; default `1.5`.
    - `detect_folds`, `detect_branch_points`: whether to detect and locate them
        (default `True`).

    **Raises:** `ValueError` for a `parameter` that is not a key or tuple of keys,
    `ds <= 0` (or not finite), `max_steps` not a positive int, `ds_min` not in
    `(0, ds]`, `ds_max < ds`, `direction` not `+1` or `-1`, `p_min >= p_max`,
    `theta` outside `(0, 1)`, or `grow < 1`.
    """

    parameter: Any = eqx.field(static=True)
    ds: float
    max_steps: int = eqx.field(static=True)
    ds_min: float | None = None
    ds_max: float | None = None
    direction: int = 1
    p_min: float = -math.inf
    p_max: float = math.inf
    theta: float = 0.5
    grow: float = 1.5
    detect_folds: bool = eqx.field(static=True, default=True)
    detect_branch_points: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        path = _as_path(self.parameter)
        if not path or not all(
            isinstance(k, (str, int)) and not isinstance(k, bool) for k in path
        ):
            raise ValueError(
                "`parameter` must be a key of `args` (e.g. 'lam') or a non-empty tuple "
                f"of keys for a nested one; got {self.parameter!r}."
            )
        ds = _check_number("ds", self.ds, positive=True)
        check_int("max_steps", self.max_steps)
        if self.ds_min is not None:
            ds_min = _check_number("ds_min", self.ds_min, positive=True)
            if not is_traced((ds, ds_min)) and ds_min > ds:
                raise ValueError(f"Need `ds_min` <= `ds`; got ds_min={ds_min!r}, "
                                 f"ds={ds!r}.")
        if self.ds_max is not None:
            ds_max = _check_number("ds_max", self.ds_max, positive=True)
            if not is_traced((ds, ds_max)) and ds_max < ds:
                raise ValueError(f"Need `ds_max` >= `ds`; got ds_max={ds_max!r}, "
                                 f"ds={ds!r}.")
        if self.direction not in (1, -1) or isinstance(self.direction, bool):
            raise ValueError(f"`direction` must be +1 or -1; got {self.direction!r}.")
        p_min = _check_number("p_min", self.p_min, finite=False)
        p_max = _check_number("p_max", self.p_max, finite=False)
        if not is_traced((p_min, p_max)) and not p_min < p_max:
            raise ValueError(f"Need `p_min` < `p_max`; got p_min={p_min!r}, "
                             f"p_max={p_max!r}.")
        theta = _check_number("theta", self.theta)
        if not is_traced(theta) and not 0 < theta < 1:
            raise ValueError(f"`theta` must be in (0, 1); got {theta!r}.")
        grow = _check_number("grow", self.grow)
        if not is_traced(grow) and not grow >= 1:
            raise ValueError(f"`grow` must be >= 1; got {grow!r}.")
        for name in ("detect_folds", "detect_branch_points"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"`{name}` must be a bool; got "
                                 f"{getattr(self, name)!r}.")


class Branch(eqx.Module):
    """A branch of solutions, as `sweep(..., mode=tdstar.Arclength(...))` returns it.

    **Attributes:**

    - `solution`: a `tdstar.Solution` batched over the branch's points, as other
        sweeps return: per-point `converged`, `result`, `iterations` (all corrector
        iterations spent on the point, failed attempts included), `residual`,
        `cost`, `zs`, and `args` (with that point's parameter value).
    - `parameter`: the parameter at each point, shape `(N,)`.
    - `arclength`: the pseudo-arclength `s` of each point along the branch (`0` at
        the first), in the norm of `Arclength.theta`.
    - `step`: the step `ds` that reached each point (`0` for the first).
    - `tangent`: the unit tangent at each point, shape `(N, nu + 1)`: the
        derivatives of the shooting unknowns and (last entry) of the parameter
        with respect to `s`.
    - `determinant_sign`: the sign of the determinant of the bordered Jacobian
        `[[R_u, R_lam], [t^T W]]` at each point (it changes across a branch point).
    - `size`: the number of points on the branch. `sweep` returns only those
        outside `jax.jit`; inside, the arrays keep `Arclength.max_steps` entries and
        the ones past `size` have the result `RESULTS.branch_ended`.
    - `fold_parameter`, `fold_arclength`, `fold_index`, `fold_located`, `folds`:
        the folds found: the parameter value and arclength of each, the index of
        the branch point after which it lies, whether its location converged
        (`False`: the value is the best bracket's), and the solutions at them (a
        batched `tdstar.Solution`). Outside `jax.jit` one entry per fold (possibly
        none); inside, one per branch point with `fold_index = -1` where none.
    - `branch_point_parameter`, `branch_point_arclength`, `branch_point_index`,
        `branch_point_located`, `branch_points`: the same for branch points.
    """

    solution: Any
    parameter: Float[Array, " N"]
    arclength: Float[Array, " N"]
    step: Float[Array, " N"]
    tangent: Float[Array, "N nu1"]
    determinant_sign: Int[Array, " N"]
    size: Int[Array, ""]
    fold_parameter: Float[Array, " F"]
    fold_arclength: Float[Array, " F"]
    fold_index: Int[Array, " F"]
    fold_located: Bool[Array, " F"]
    folds: Any
    branch_point_parameter: Float[Array, " B"]
    branch_point_arclength: Float[Array, " B"]
    branch_point_index: Int[Array, " B"]
    branch_point_located: Bool[Array, " B"]
    branch_points: Any


# ---------------------------------------------------------------------------------
# The entry point from `tdstar.sweep`.
# ---------------------------------------------------------------------------------


def run_arclength(mode: Arclength, shooting, root_finder, args, u0, chunk_size,
                  progress_meter, max_steps) -> Branch:
    """The branch from `u0` at the parameter's starting value in `args`."""
    if not isinstance(root_finder, ContinuationNewton):
        raise ValueError(
            "`tdstar.Arclength` corrects with `tdstar.ContinuationNewton`'s rules on "
            "the bordered system (its tolerances, `refresh`, `max_contraction`); got "
            f"`root_finder` {type(root_finder).__name__}: pass "
            "`tdstar.ContinuationNewton(...)` or None."
        )
    if shooting.free_time:
        raise ValueError(
            "`tdstar.Arclength` does not follow a free final time yet "
            "(`tdstar.FreeTime`): the horizon would be one more unknown on the "
            "branch. Use `tdstar.Continuation()` or a fixed `t1`."
        )
    path = _as_path(mode.parameter)
    lam0 = parameter_start(args, mode.parameter)
    args = _with(traced_args(args), path, lam0)
    ds = jnp.asarray(mode.ds, dtype=float)
    p_min = jnp.asarray(mode.p_min, dtype=float)
    p_max = jnp.asarray(mode.p_max, dtype=float)
    if not is_traced((lam0, p_min, p_max)) and not (
        float(p_min) <= float(lam0) <= float(p_max)
    ):
        raise ValueError(
            f"The starting value {float(lam0)!r} of the parameter is outside "
            f"[p_min, p_max] = [{float(p_min)!r}, {float(p_max)!r}]."
        )
    nu = u0.shape[0]
    theta = jnp.asarray(mode.theta, dtype=float)
    weights = jnp.concatenate([jnp.full(nu, theta / nu), (1 - theta)[None]])
    ctx = _Context(shooting=shooting, method=root_finder, args=args, path=path,
                   weights=weights, max_steps=jnp.asarray(max_steps))
    cfg = _Config(
        ds_min=ds / 1024 if mode.ds_min is None else jnp.asarray(mode.ds_min, float),
        ds_max=16 * ds if mode.ds_max is None else jnp.asarray(mode.ds_max, float),
        direction=jnp.asarray(mode.direction, float), p_min=p_min, p_max=p_max,
        grow=jnp.asarray(mode.grow, float), points=jnp.asarray(mode.max_steps),
    )
    nu1 = nu + 1
    carry = _Carry(
        x=jnp.concatenate([u0, lam0[None]]), t=jnp.zeros(nu1), lu=jnp.eye(nu1),
        piv=jnp.arange(nu1, dtype=jnp.int32), sign=jnp.asarray(1.0),
        logdet=jnp.asarray(0.0), s=jnp.asarray(0.0), ds=ds, count=jnp.asarray(0),
        ended=jnp.asarray(False), x_prev=jnp.zeros(nu1), t_prev=jnp.zeros(nu1),
        h=jnp.asarray(1.0),
    )
    # Strongly typed, as the carry each chunk returns: the next chunk is then the
    # same compiled program (a weakly typed scalar would recompile it once).
    carry = jtu.tree_map(lambda x: x if is_traced(x) else jnp.asarray(np.asarray(x)),
                         carry)
    enabled = (True, bool(mode.detect_folds), bool(mode.detect_branch_points))
    batch = mode.max_steps
    records = []
    traced = is_traced((ctx, cfg, carry))
    several = batch > chunk_size
    meter = None if traced else progress_meter.init(batch, "tdstar.sweep")
    running = None  # the running chunk's (carry, records), once its call returned
    start = 0
    try:
        for start in range(0, batch, chunk_size):
            stop = min(start + chunk_size, batch)
            # Every chunk is the same compiled program (the last one runs past
            # `batch` and its extra records are dropped); the branch goes on from
            # the carry.
            running = None
            running = _arclength_chunk(ctx, cfg, carry, length=chunk_size,
                                       enabled=enabled)
            if traced:
                carry, rec = running
                records.append(rec)
                continue
            if several:
                wait_until_ready(running)  # so that Ctrl-C is seen (`in_chunks`)
            carry, rec = running
            records.append(rec)
            running = None
            ended = bool(carry.ended)
            failed = int(np.sum(np.asarray(rec.on_branch & (rec.point.result
                                                            != RESULTS.successful))))
            meter = progress_meter.update(meter, (batch if ended else stop) - start,
                                          failed)
            if ended:
                break  # the rest would be `branch_ended` records
    except KeyboardInterrupt as e:
        if traced:
            raise
        progress_meter.close(meter)
        if not several:
            raise  # nothing finished to keep
        if (running is not None and len(records) == start // chunk_size
                and chunk_ready(running)):
            records.append(running[1])  # the running chunk had finished, not kept
        raise _interrupted_branch(shooting, ctx, cfg, carry, enabled, records, args,
                                  path, batch) from e
    if not traced:
        progress_meter.close(meter)
    rec = records[0] if len(records) == 1 else jtu.tree_map(
        lambda *xs: jnp.concatenate(xs), *records)
    batch = min(batch, rec.lam.shape[0])
    rec = slice_tree(rec, 0, batch)
    return _to_branch(shooting, rec, args, path, batch)


def _interrupted_branch(shooting, ctx, cfg, carry, enabled, records, args, path,
                        batch) -> SweepInterrupted:
    """The `SweepInterrupted` of a branch stopped by an interrupt, with the branch
    of the records kept (none: a branch of no points, from the records' shapes)."""
    if records:
        rec = jtu.tree_map(lambda *xs: jnp.concatenate(xs), *records)
    else:
        shapes = eqx.filter_eval_shape(_arclength_chunk, ctx, cfg, carry, length=1,
                                       enabled=enabled)[1]
        rec = jtu.tree_map(lambda x: jnp.zeros((0,) + x.shape[1:], x.dtype), shapes)
    size = min(batch, rec.lam.shape[0])
    branch = _to_branch(shooting, slice_tree(rec, 0, size), args, path, size)
    err = interrupted(int(branch.size), batch, branch=True)
    err.branch, err.solution = branch, branch.solution
    return err


def _to_branch(shooting, rec: _Record, args, path, batch) -> Branch:
    if is_traced((rec, args)):
        return _whole_branch(shooting, rec, args, path, batch)[0]
    # Outside jit: assembled as one compiled program (op by op, each of its ~50
    # operations would compile on its own), then the points of the branch only and
    # one entry per event, taken on the host.
    branch, fold_found, point_found = _whole_branch_jitted(
        shooting, rec, args, path, batch)

    def take(tree, idx):
        return jtu.tree_map(lambda x: jnp.asarray(np.asarray(x)[idx])
                            if eqx.is_array(x) and jnp.ndim(x) > 0 else x, tree)

    fields = [
        (np.arange(int(branch.size)), ("solution", "parameter", "arclength", "step",
                                       "tangent", "determinant_sign")),
        (np.flatnonzero(np.asarray(fold_found)), (
            "fold_parameter", "fold_arclength", "fold_index", "fold_located",
            "folds")),
        (np.flatnonzero(np.asarray(point_found)), (
            "branch_point_parameter", "branch_point_arclength", "branch_point_index",
            "branch_point_located", "branch_points")),
    ]
    names = [name for _, group in fields for name in group]
    return eqx.tree_at(
        lambda b: [getattr(b, name) for name in names], branch,
        [take(getattr(branch, name), idx) for idx, group in fields
         for name in group],
    )


def _whole_branch(shooting, rec: _Record, args, path, batch) -> Branch:
    """The branch with every record (`batch` of them) and both events' arrays, and
    where each event was found."""
    mask = _with(jtu.tree_map(lambda _: False, args), path, True)
    dyn, fixed = eqx.partition(_with(args, path, rec.lam), mask)
    sol = to_solution(shooting, rec.point, dyn, fixed, batch)
    size = jnp.sum(rec.on_branch)
    index = jnp.arange(batch)

    def events(kind):
        found = rec.found[:, kind]
        pts = jtu.tree_map(lambda x: x[:, kind], rec.event_points)
        lam = rec.event_lam[:, kind]
        dyn_e, _ = eqx.partition(_with(args, path, lam), mask)
        sols = to_solution(shooting, pts, dyn_e, fixed, batch)
        return (jnp.where(found, lam, jnp.nan), jnp.where(found, rec.event_s[:, kind],
                                                          jnp.nan),
                jnp.where(found, index - 1, -1), rec.located[:, kind] & found, sols,
                found)

    fl, fs, fi, fok, fsol, ffound = events(_FOLD)
    bl, bs, bi, bok, bsol, bfound = events(_BRANCH_POINT)
    branch = Branch(
        solution=sol, parameter=rec.lam, arclength=rec.s, step=rec.step,
        tangent=rec.t, determinant_sign=jnp.where(jnp.isnan(rec.sign), 0,
                                                  rec.sign).astype(int),
        size=size, fold_parameter=fl, fold_arclength=fs, fold_index=fi,
        fold_located=fok, folds=fsol, branch_point_parameter=bl,
        branch_point_arclength=bs, branch_point_index=bi, branch_point_located=bok,
        branch_points=bsol,
    )
    return branch, ffound, bfound


_whole_branch_jitted = persistent_jit(_whole_branch)
