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
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._core.misc import block_jacobian, check_int, is_traced, traced_args
from .._core.results import RESULTS
from .._shooting.continuation_newton import ContinuationNewton
from .._shooting.point import Point, tree_select
from .._shooting.shooting import final_pass
from .batching import slice_tree


# The most secant (Illinois) evaluations spent locating one event.
_MAX_LOCATE = 40
# The events located on a step, in this order: the end of the parameter range first
# (it may shorten the step), then folds, then branch points.
_BOUND, _FOLD, _BRANCH_POINT = 0, 1, 2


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


def _as_path(parameter):
    return parameter if isinstance(parameter, tuple) else (parameter,)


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
# The parameter inside `args`.
# ---------------------------------------------------------------------------------


def _get(args, path, *, check=True):
    node = args
    for i, key in enumerate(path):
        try:
            if isinstance(node, (dict, list, tuple)) or not isinstance(key, str):
                node = node[key]
            else:
                node = getattr(node, key)
        except (KeyError, IndexError, TypeError, AttributeError):
            if not check:
                raise
            where = "args" + "".join(f"[{k!r}]" for k in path[:i])
            keys = (f"; its keys are {sorted(map(repr, node))}"
                    if isinstance(node, dict) else "")
            raise ValueError(
                f"`Arclength(parameter={_show(path)})`: `{where}` has no {key!r}"
                f"{keys}. `args` must hold the parameter's starting value there."
            ) from None
    return node


def _show(path):
    return repr(path[0]) if len(path) == 1 else repr(path)


def _with(args, path, value):
    return eqx.tree_at(lambda a: _get(a, path, check=False), args, value)


def parameter_start(args, parameter):
    """The starting value of the parameter in `args`, checked.

    **Raises:** `ValueError` if `args` has no such entry, or it is not a real scalar.
    """
    path = _as_path(parameter)
    if args is None:
        raise ValueError(
            f"`Arclength(parameter={_show(path)})` follows a parameter in `args`, but "
            "`args` is None: give its starting value, e.g. `{'lam': 1.0}`."
        )
    value = _get(args, path)
    name = "args" + "".join(f"[{k!r}]" for k in path)
    if isinstance(value, (bool, np.bool_)) or not eqx.is_array_like(value):
        raise ValueError(f"`{name}`, the followed parameter, must be a real scalar; "
                         f"got {value!r}.")
    x = jnp.asarray(value)
    if x.shape != ():
        raise ValueError(
            f"`{name}`, the followed parameter, must be a scalar (its starting value: "
            f"in arclength mode `args` holds the starting value, not an array of "
            f"values); got shape {x.shape}."
        )
    if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype,
                                                                    jnp.integer)):
        raise ValueError(f"`{name}`, the followed parameter, must be real; got dtype "
                         f"{x.dtype}.")
    return x.astype(float)


# ---------------------------------------------------------------------------------
# One evaluation: a corrector solve and the bordered Jacobian at its solution.
# ---------------------------------------------------------------------------------


class _Context(eqx.Module):
    """What every evaluation along the branch shares."""

    shooting: Any
    method: ContinuationNewton
    args: Any  # with the parameter's starting value (replaced at each evaluation)
    path: tuple = eqx.field(static=True)
    weights: Float[Array, " nu1"]  # the diagonal of W
    max_steps: Int[Array, ""]  # corrections per solve (an array: no recompile)

    def at(self, lam):
        return _with(self.args, self.path, lam)

    def jacobian(self, x):
        """`[R_u, R_lam]` at `x = (u, lam)`, exact: one forward pass per segment with
        `2n + 1` tangents (the flow's block and its derivative in the parameter),
        then the assembly (and `bc`) differentiated as they are."""
        return jax.jacfwd(lambda x_: _residual(x_, self))(x)


def _ends(nodes, lam, ctx: _Context):
    ts = ctx.shooting.node_times(None)  # fixed horizon (refused when free)
    args = ctx.at(lam)
    ends, _ = ctx.shooting.flows(nodes, ts[:-1], ts[1:], args)
    return ends


# The segments' end states with their exact Jacobian in (state, parameter) as JVP,
# as `shooting_residual` has it in the state alone: under `jax.jacfwd` each
# segment's `2n x (2n + 1)` block is computed once, not once per tangent.
_ends = eqx.filter_custom_jvp(_ends)


@_ends.def_jvp
def _ends_jvp(primals, tangents):
    nodes, lam, ctx = primals
    t_nodes, t_lam, _ = tangents
    ts = ctx.shooting.node_times(None)  # fixed horizon (refused when free)

    ends, blocks = block_jacobian(
        lambda x, p: ctx.shooting.flows(x, ts[:-1], ts[1:], ctx.at(p[0]))[0],
        nodes, lam[None])
    t_nodes = jnp.zeros_like(nodes) if t_nodes is None else t_nodes
    t_lam = jnp.zeros_like(lam) if t_lam is None else t_lam
    t_ends = (jnp.einsum("kij,kj->ki", blocks[..., :-1], t_nodes)
              + blocks[..., -1] * t_lam)
    return ends, t_ends


def _residual(x, ctx: _Context):
    nodes = ctx.shooting.nodes(x[:-1])
    return ctx.shooting.assemble(nodes, _ends(nodes, x[-1], ctx), ctx.at(x[-1]))


class _Evaluation(eqx.Module):
    """A corrector solve and, where it converged, the bordered Jacobian there."""

    x: Float[Array, " nu1"]
    point: Point
    ok: Bool[Array, ""]
    refreshes: Int[Array, ""]  # Jacobians computed before convergence
    J: Float[Array, "nu nu1"]  # [R_u, R_lam] at x
    lu: Float[Array, "nu1 nu1"]  # LU of [[R_u, R_lam], [row]] at x
    piv: Int[Array, " nu1"]
    tau: Float[Array, " nu1"]  # its solution for the last unit vector
    sign: Float[Array, ""]  # the sign and log |.| of its determinant
    logdet: Float[Array, ""]


def _lu_det(lu, piv):
    d = jnp.diag(lu)
    swaps = jnp.sum(piv != jnp.arange(piv.shape[0], dtype=piv.dtype))
    sign = jnp.prod(jnp.sign(d)) * jnp.where(swaps % 2 == 0, 1.0, -1.0)
    return sign, jnp.sum(jnp.log(jnp.abs(d)))


def _unit(n):
    return jnp.zeros(n).at[-1].set(1.0)


class _Newton(eqx.Module):
    x: Array
    k: Array  # corrections applied
    lu: Array
    piv: Array
    have: Array  # whether `lu` is a Jacobian's
    age: Array  # corrections since it was computed
    prev: Array  # the scaled norm of the last correction
    G: Array  # the residual at x (kept for a Jacobian refreshed at x)
    jac_next: Array  # the next iteration computes the Jacobian at x
    final: Array  # converged: the Jacobian at x is the last thing to compute
    stop: Array
    cause: RESULTS
    aux: tuple
    refreshes: Array
    J: Array


def _evaluate(ctx: _Context, x_pred, x_base, row, sigma, lu, piv, have_lu, guarded):
    """Newton's method on `R(u, lam) = 0, row . (x - x_base) = sigma` from `x_pred`.

    A chord iteration with the factorisation `(lu, piv)` (when `have_lu`),
    refreshed at the iterate when it contracts by less than `method.refresh`, and
    (when `guarded`) rejected when it contracts by less than
    `method.max_contraction` with a Jacobian fresh from the previous iterate:
    `ContinuationNewton`'s rules on the bordered system. Where it converged, the
    exact bordered Jacobian at the solution, factorised: the tangent, the
    determinant and the chord matrix of the next evaluation come from it. Each
    iteration either evaluates the residual or computes the Jacobian, so that each
    is traced once.
    """
    method, shooting = ctx.method, ctx.shooting
    nu1 = x_pred.shape[0]

    def scaled(dx, x):
        return method.norm(dx / (method.atol + method.rtol * jnp.abs(x)))

    def residual_step(st: _Newton) -> _Newton:
        x = st.x
        R, cost, ends, result = final_pass(shooting, x[:-1],
                                           ctx.at(x[-1]))
        flows_ok = result == RESULTS.successful
        G = jnp.concatenate([jnp.where(flows_ok, R, jnp.nan),
                             (row @ (x - x_base) - sigma)[None]])
        aux = (cost, ends[-1], result, jnp.max(jnp.abs(R)))
        healthy = jnp.all(jnp.isfinite(G))
        dx = jsl.lu_solve((st.lu, st.piv), G)
        norm = scaled(dx, x)
        rate = norm / st.prev
        # The correction estimates the error of x itself: x is accepted when it is
        # within tolerance (and the Jacobian at x is then computed, for the tangent).
        small = healthy & st.have & (norm <= 1)
        reject = (guarded & healthy & ~small & (st.k >= 1) & (st.age == 1)
                  & ~(rate <= method.max_contraction))
        refresh = (healthy & ~small & ~reject
                   & (~st.have | ((st.k >= 1) & ~(rate <= method.refresh))))
        out_of_steps = ~small & ~refresh & (st.k >= ctx.max_steps)
        stop = ~healthy | reject | out_of_steps
        move = ~small & ~refresh & ~stop
        cause = RESULTS.where(
            reject, RESULTS.continuation_step_rejected,
            RESULTS.where(~healthy, RESULTS.nonfinite_state,
                          RESULTS.where(out_of_steps, RESULTS.shooting_max_steps,
                                        RESULTS.successful)))
        # A failing flow's own code is the first cause.
        cause = RESULTS.where(flows_ok, cause, result)
        return eqx.tree_at(
            lambda s: (s.x, s.k, s.age, s.prev, s.G, s.jac_next, s.final, s.stop,
                       s.cause, s.aux),
            st,
            (jnp.where(move, x - dx, x), st.k + jnp.where(move, 1, 0),
             st.age + jnp.where(move, 1, 0), jnp.where(move, norm, st.prev), G,
             small | refresh, small, stop, cause, aux),
        )

    def jacobian_step(st: _Newton) -> _Newton:
        x = st.x
        J = ctx.jacobian(x)
        lu_, piv_ = jsl.lu_factor(jnp.concatenate([J, row[None]]))
        dx = jsl.lu_solve((lu_, piv_), st.G)
        norm = scaled(dx, x)
        converged = st.final | (norm <= 1)
        out_of_steps = ~converged & (st.k >= ctx.max_steps)
        stop = converged | out_of_steps
        move = ~stop
        return eqx.tree_at(
            lambda s: (s.x, s.k, s.lu, s.piv, s.have, s.age, s.prev, s.jac_next,
                       s.stop, s.cause, s.refreshes, s.J),
            st,
            (jnp.where(move, x - dx, x), st.k + jnp.where(move, 1, 0), lu_, piv_,
             jnp.asarray(True), jnp.where(move, 1, 0), norm, jnp.asarray(False),
             stop, RESULTS.where(out_of_steps, RESULTS.shooting_max_steps,
                                 RESULTS.successful),
             st.refreshes + jnp.where(st.final, 0, 1), J),
        )

    nu = nu1 - 1
    init = _Newton(
        x=x_pred, k=jnp.asarray(0), lu=lu, piv=piv, have=jnp.asarray(have_lu),
        age=jnp.asarray(2), prev=jnp.asarray(jnp.inf), G=jnp.zeros(nu1),
        jac_next=jnp.asarray(False), final=jnp.asarray(False),
        stop=jnp.asarray(False), cause=RESULTS.successful,
        aux=(jnp.asarray(jnp.nan), jnp.zeros(2 * shooting.bvp.n), RESULTS.successful,
             jnp.asarray(jnp.inf)),
        refreshes=jnp.asarray(0), J=jnp.zeros((nu, nu1)),
    )
    st = jax.lax.while_loop(
        lambda s: ~s.stop,
        lambda s: jax.lax.cond(s.jac_next, jacobian_step, residual_step, s), init)
    ok = st.cause == RESULTS.successful
    cost, end, _, residual = st.aux
    point = Point(u=st.x[:-1], result=st.cause, iterations=st.k, residual=residual,
                  cost=cost, end=end)
    tau = jsl.lu_solve((st.lu, st.piv), _unit(nu1))
    sign, logdet = _lu_det(st.lu, st.piv)
    return _Evaluation(x=st.x, point=point, ok=ok, refreshes=st.refreshes, J=st.J,
                       lu=st.lu, piv=st.piv, tau=tau, sign=sign, logdet=logdet)


# ---------------------------------------------------------------------------------
# One branch point: a while loop of evaluations (first solve, or step attempts, then
# the events' location).
# ---------------------------------------------------------------------------------


class _Config(eqx.Module):
    """The numbers of `Arclength` as arrays (a new value does not recompile)."""

    ds_min: Array
    ds_max: Array
    direction: Array
    p_min: Array
    p_max: Array
    grow: Array
    points: Array  # the number of points wanted


class _Carry(eqx.Module):
    """The branch between two points: the newest point and how to step from it."""

    x: Float[Array, " nu1"]
    t: Float[Array, " nu1"]
    lu: Float[Array, "nu1 nu1"]  # [[R_u, R_lam], [(W t)^T]] at x, factorised
    piv: Int[Array, " nu1"]
    sign: Float[Array, ""]  # its determinant's sign and log |.|
    logdet: Float[Array, ""]
    s: Float[Array, ""]
    ds: Float[Array, ""]
    count: Int[Array, ""]  # points made so far
    ended: Bool[Array, ""]
    x_prev: Float[Array, " nu1"]  # the point before, its tangent, and the step
    t_prev: Float[Array, " nu1"]  # between them (for the Hermite predictor)
    h: Float[Array, ""]


def _hermite(c: _Carry, ds):
    """The cubic through the last two points with their tangents, at arclength `ds`
    past the newest (error O(ds^3), against O(ds^2) along the tangent)."""
    u = 1 + ds / c.h
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * c.x_prev + h10 * c.h * c.t_prev + h01 * c.x + h11 * c.h * c.t


class _Record(eqx.Module):
    point: Point
    lam: Float[Array, ""]
    s: Float[Array, ""]
    step: Float[Array, ""]
    t: Float[Array, " nu1"]
    sign: Float[Array, ""]
    on_branch: Bool[Array, ""]
    found: Bool[Array, " 3"]  # per event kind: found on the step to this point
    located: Bool[Array, " 3"]
    event_s: Float[Array, " 3"]
    event_lam: Float[Array, " 3"]
    event_points: Point  # batched over the 3 kinds


class _Walk(eqx.Module):
    phase: Int[Array, ""]  # 0 first solve, 1 stepping, 2 locating, 3 done
    ds: Float[Array, ""]
    failures: Int[Array, ""]
    iterations: Int[Array, ""]
    last: _Evaluation  # the newest evaluation (a failed step's is reported)
    end: _Evaluation  # the step's accepted end
    sigma_end: Float[Array, ""]
    g_end: Float[Array, " 3"]
    g0: Float[Array, " 3"]
    bound: Float[Array, ""]
    chord_lu: Float[Array, "nu1 nu1"]
    chord_piv: Int[Array, " nu1"]
    kind: Int[Array, ""]
    a: Float[Array, ""]
    ga: Float[Array, ""]
    xa: Float[Array, " nu1"]
    b: Float[Array, ""]
    gb: Float[Array, ""]
    xb: Float[Array, " nu1"]
    side: Int[Array, ""]  # Illinois: which end was kept last (-1 a, +1 b, 0 none)
    tries: Int[Array, ""]
    found: Bool[Array, " 3"]
    located: Bool[Array, " 3"]
    event_s: Float[Array, " 3"]
    event_x: Float[Array, "3 nu1"]
    event_points: Point


def _g(ev: _Evaluation, bound, logdet0):
    """The three event functions at an evaluation: parameter minus bound, the
    parameter's component of the (unnormalised) tangent, the determinant of the
    bordered Jacobian relative to the step's start."""
    return jnp.stack([ev.x[-1] - bound, ev.tau[-1],
                      ev.sign * jnp.exp(ev.logdet - logdet0)])


def _setup(w: _Walk, first_kind, enabled) -> _Walk:
    """The bracket of the first event kind `>= first_kind` whose function changes
    sign over the step; `phase` 3 when none is left."""
    change = enabled & (w.g0 * w.g_end < 0) & (jnp.arange(3) >= first_kind)
    kind = jnp.where(jnp.any(change), jnp.argmax(change), 3)
    k = jnp.minimum(kind, 2)
    return eqx.tree_at(
        lambda v: (v.kind, v.phase, v.a, v.ga, v.b, v.gb, v.side, v.tries,
                   v.found, v.chord_lu, v.chord_piv),
        w,
        (kind, jnp.where(kind < 3, 2, 3), jnp.asarray(0.0), w.g0[k], w.sigma_end,
         w.g_end[k], jnp.asarray(0), jnp.asarray(0),
         (w.found & (jnp.arange(3) < first_kind)) | change,
         w.end.lu, w.end.piv),
    )


def _walk(ctx: _Context, cfg: _Config, c: _Carry, enabled, empty: _Evaluation):
    """From the newest point (or the guess) to the next point of the branch."""
    nu1 = c.x.shape[0]
    w_row = ctx.weights * c.t
    first = c.count == 0

    def body(w: _Walk) -> _Walk:
        start, locating = w.phase == 0, w.phase == 2
        # The trial on a bracket: the secant root, bisection if it falls outside.
        cs = w.b - w.gb * (w.b - w.a) / (w.gb - w.ga)
        inside = jnp.isfinite(cs) & (cs > jnp.minimum(w.a, w.b)) & (
            cs < jnp.maximum(w.a, w.b))
        cs = jnp.where(inside, cs, (w.a + w.b) / 2)
        frac = (cs - w.a) / (w.b - w.a)
        x_locate = w.xa + frac * (w.xb - w.xa)
        sigma = jnp.where(start, 0.0, jnp.where(locating, cs, w.ds))
        # Along the tangent, or (a first attempt with two points behind) on the
        # Hermite cubic through them.
        along = jnp.where((c.count >= 2) & (w.failures == 0), _hermite(c, w.ds),
                          c.x + w.ds * c.t)
        x_pred = jnp.where(start, c.x, jnp.where(locating, x_locate, along))
        # The first solve is the natural-parameter one (row e_lam, sigma 0), cold.
        row = jnp.where(start, _unit(nu1), w_row)
        lu = jnp.where(locating, w.chord_lu, c.lu)
        piv = jnp.where(locating, w.chord_piv, c.piv)
        ev = _evaluate(ctx, x_pred, c.x, row, sigma, lu, piv, ~start, ~start)
        g = _g(ev, w.bound, c.logdet)
        w = eqx.tree_at(lambda v: (v.last, v.iterations), w,
                        (ev, w.iterations + ev.point.iterations))

        # Stepping: accept, or halve.
        def stepped(w):
            ok = ev.ok
            ds_half = w.ds / 2
            gave_up = ~ok & ((ds_half < cfg.ds_min) | start)
            lam = ev.x[-1]
            out = (lam > cfg.p_max) | (lam < cfg.p_min)
            bound = jnp.where(lam > cfg.p_max, cfg.p_max, cfg.p_min)
            g0 = jnp.stack([c.x[-1] - bound, c.t[-1], c.sign])
            g_end = _g(ev, bound, c.logdet)
            g_end = g_end.at[_BOUND].set(jnp.where(out, g_end[_BOUND], 0.0))
            w_ok = eqx.tree_at(
                lambda v: (v.end, v.sigma_end, v.g0, v.g_end, v.bound), w,
                (ev, sigma, g0, g_end, bound))
            w_ok = jax.lax.cond(start, lambda v: eqx.tree_at(lambda u: u.phase, v,
                                                             jnp.asarray(3)),
                                lambda v: _setup(v, 0, enabled), w_ok)
            w_fail = eqx.tree_at(
                lambda v: (v.ds, v.failures, v.phase), w,
                (jnp.where(gave_up, w.ds, ds_half), w.failures + 1,
                 jnp.where(gave_up, 3, w.phase)))
            return tree_select(ok, w_ok, w_fail)

        # Locating: one Illinois update, then the next event or done.
        def located(w):
            k = w.kind
            gc = g[k]
            tries = w.tries + 1
            # Keep the end whose sign differs from the trial's; Illinois halves the
            # kept end's value when it is kept twice in a row.
            keep_a = jnp.sign(gc) == jnp.sign(w.gb)  # root between a and c
            side = jnp.where(keep_a, -1, 1)
            # Bracket [a, c] when the root is between a and c, else [c, b].
            new_a = jnp.where(keep_a, w.a, cs)
            new_ga = jnp.where(keep_a, jnp.where(w.side == -1, w.ga / 2, w.ga), gc)
            new_xa = jnp.where(keep_a, w.xa, ev.x)
            new_b = jnp.where(keep_a, cs, w.b)
            new_gb = jnp.where(keep_a, gc, jnp.where(w.side == 1, w.gb / 2, w.gb))
            new_xb = jnp.where(keep_a, ev.x, w.xb)
            width = jnp.abs(new_b - new_a)
            converged = (gc == 0) | (width <= 1e-12 * w.sigma_end + 1e-300)
            finished = converged | ~ev.ok | (tries >= _MAX_LOCATE)
            w = eqx.tree_at(
                lambda v: (v.a, v.ga, v.xa, v.b, v.gb, v.xb, v.side, v.tries,
                           v.chord_lu, v.chord_piv),
                w,
                # (A failed trial leaves the bracket as it was.)
                tree_select(ev.ok, (new_a, new_ga, new_xa, new_b, new_gb, new_xb, side),
                            (w.a, w.ga, w.xa, w.b, w.gb, w.xb, w.side)) + (tries,
                 jnp.where(ev.ok, ev.lu, w.chord_lu),
                 jnp.where(ev.ok, ev.piv, w.chord_piv)),
            )

            def record(w):
                # A failed trial leaves the bracket's end nearer the root (by its
                # function value) as the estimate.
                nearer_a = jnp.abs(w.ga) < jnp.abs(w.gb)
                best_s = jnp.where(ev.ok, cs, jnp.where(nearer_a, w.a, w.b))
                best_x = jnp.where(ev.ok, ev.x, jnp.where(nearer_a, w.xa, w.xb))
                w = eqx.tree_at(
                    lambda v: (v.located, v.event_s, v.event_x, v.event_points), w,
                    (w.located.at[k].set(ev.ok & converged),
                     w.event_s.at[k].set(best_s), w.event_x.at[k].set(best_x),
                     jtu.tree_map(lambda arr, p: arr.at[k].set(p), w.event_points,
                                  ev.point)))
                # The end of the range becomes the step's end: the folds and
                # branch points are then looked for on the shortened step.
                on_bound = (k == _BOUND) & ev.ok
                w = tree_select(
                    on_bound,
                    eqx.tree_at(lambda v: (v.end, v.sigma_end, v.g_end), w,
                                (ev, cs, g.at[_BOUND].set(0.0))),
                    w)
                return _setup(w, k + 1, enabled)

            return jax.lax.cond(finished, record, lambda v: v, w)

        return jax.lax.cond(locating, located, stepped, w)

    nan3 = jnp.full(3, jnp.nan)
    init = _Walk(
        phase=jnp.where(first, 0, 1), ds=c.ds, failures=jnp.asarray(0),
        iterations=jnp.asarray(0), last=empty, end=empty, sigma_end=jnp.asarray(0.0),
        g_end=nan3, g0=nan3, bound=jnp.asarray(jnp.nan), chord_lu=c.lu,
        chord_piv=c.piv, kind=jnp.asarray(3), a=jnp.asarray(0.0),
        ga=jnp.asarray(0.0), xa=c.x, b=jnp.asarray(0.0), gb=jnp.asarray(0.0), xb=c.x,
        side=jnp.asarray(0), tries=jnp.asarray(0), found=jnp.zeros(3, bool),
        located=jnp.zeros(3, bool), event_s=nan3, event_x=jnp.zeros((3, nu1)),
        event_points=jtu.tree_map(lambda p: jnp.stack([p] * 3), empty.point),
    )
    w = jax.lax.while_loop(lambda v: v.phase != 3, body, init)

    # Only an accepted solve (first or step) sets `end`.
    ok = w.end.ok
    end = tree_select(ok, w.end, w.last)
    tau = end.tau
    norm = jnp.sqrt(jnp.sum(ctx.weights * tau**2))
    # The first tangent is oriented by `direction`; the next ones by the bordered
    # solve itself (`<t_k, tau> = 1 > 0`).
    t = tau / norm * jnp.where(first, cfg.direction, 1.0)
    lu, piv = jsl.lu_factor(jnp.concatenate([end.J, (ctx.weights * t)[None]]))
    sign, logdet = _lu_det(lu, piv)
    s = c.s + jnp.where(first, 0.0, w.sigma_end)
    lam = end.x[-1]
    # The range's end reached (on the bound, or beyond it if the step started on it).
    out = ~first & ((lam > cfg.p_max) | (lam < cfg.p_min) | w.found[_BOUND])
    fast = (w.failures == 0) & (end.refreshes == 0)
    ds_next = jnp.where(fast & ~first, jnp.minimum(w.ds * cfg.grow, cfg.ds_max), w.ds)
    # The failed attempt reported: the step could not be made down to ds_min.
    point = end.point
    point = eqx.tree_at(
        lambda p: (p.iterations, p.result), point,
        (w.iterations,
         RESULTS.where(ok, point.result,
                       RESULTS.where(point.result == RESULTS.continuation_step_rejected,
                                     RESULTS.arclength_step_failed, point.result))),
    )
    carry = _Carry(
        x=jnp.where(ok, end.x, c.x), t=jnp.where(ok, t, c.t),
        lu=jnp.where(ok, lu, c.lu), piv=jnp.where(ok, piv, c.piv),
        sign=jnp.where(ok, sign, c.sign), logdet=jnp.where(ok, logdet, c.logdet),
        s=jnp.where(ok, s, c.s), ds=ds_next, count=c.count + 1,
        ended=~ok | out | (c.count + 1 >= cfg.points),
        x_prev=c.x, t_prev=c.t, h=w.sigma_end,
    )
    found = w.found & ok & ~first
    record = _Record(
        point=point, lam=lam, s=jnp.where(ok, s, jnp.nan),
        step=jnp.where(first, 0.0, w.sigma_end), t=jnp.where(ok, t, jnp.nan),
        sign=jnp.where(ok, sign, jnp.nan), on_branch=jnp.asarray(True), found=found,
        located=w.located & found, event_s=c.s + w.event_s,
        event_lam=w.event_x[:, -1], event_points=w.event_points,
    )
    return carry, record


def _skip(c: _Carry, empty: _Evaluation):
    """A record past the branch's end (inside jit the arrays keep their size)."""
    nan3 = jnp.full(3, jnp.nan)
    point = eqx.tree_at(lambda p: (p.u, p.result), empty.point,
                        (c.x[:-1], RESULTS.branch_ended))
    record = _Record(
        point=point, lam=c.x[-1], s=c.s, step=jnp.asarray(0.0), t=c.t, sign=c.sign,
        on_branch=jnp.asarray(False), found=jnp.zeros(3, bool),
        located=jnp.zeros(3, bool), event_s=nan3, event_lam=nan3,
        event_points=jtu.tree_map(lambda p: jnp.stack([p] * 3), empty.point),
    )
    return c, record


def _empty_evaluation(shooting, nu1) -> _Evaluation:
    nu = nu1 - 1
    point = Point(u=jnp.zeros(nu), result=RESULTS.successful,
                  iterations=jnp.asarray(0), residual=jnp.asarray(jnp.inf),
                  cost=jnp.asarray(jnp.nan), end=jnp.zeros(2 * shooting.bvp.n))
    return _Evaluation(
        x=jnp.zeros(nu1), point=point, ok=jnp.asarray(False),
        refreshes=jnp.asarray(0), J=jnp.zeros((nu, nu1)), lu=jnp.eye(nu1),
        piv=jnp.arange(nu1, dtype=jnp.int32), tau=jnp.zeros(nu1),
        sign=jnp.asarray(1.0), logdet=jnp.asarray(0.0))


@eqx.filter_jit
def _arclength_chunk(ctx: _Context, cfg: _Config, carry: _Carry, *, length, enabled):
    empty = _empty_evaluation(ctx.shooting, carry.x.shape[0])
    enabled = jnp.asarray(enabled)

    def one(c, _):
        return jax.lax.cond(c.ended, lambda c_: _skip(c_, empty),
                            lambda c_: _walk(ctx, cfg, c_, enabled, empty), c)

    return jax.lax.scan(one, carry, None, length=length)


# ---------------------------------------------------------------------------------
# The entry point from `tdstar.sweep`.
# ---------------------------------------------------------------------------------


def run_arclength(mode: Arclength, shooting, root_finder, args, u0, chunk_size,
                  progress_meter, max_steps) -> Branch:
    """The branch from `u0` at the parameter's starting value in `args`."""
    from .sweep import to_solution  # sweep builds on this module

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
    meter = None if traced else progress_meter.init(batch, "tdstar.sweep")
    for start in range(0, batch, chunk_size):
        stop = min(start + chunk_size, batch)
        # Every chunk is the same compiled program (the last one runs past `batch`
        # and its extra records are dropped); the branch goes on from the carry.
        carry, rec = _arclength_chunk(ctx, cfg, carry, length=chunk_size,
                                      enabled=enabled)
        records.append(rec)
        if traced:
            continue
        ended = bool(carry.ended)
        failed = int(np.sum(np.asarray(rec.on_branch & (rec.point.result
                                                        != RESULTS.successful))))
        meter = progress_meter.update(meter, (batch if ended else stop) - start,
                                      failed)
        if ended:
            break  # the rest would be `branch_ended` records
    if not traced:
        progress_meter.close(meter)
    rec = records[0] if len(records) == 1 else jtu.tree_map(
        lambda *xs: jnp.concatenate(xs), *records)
    batch = min(batch, rec.lam.shape[0])
    rec = slice_tree(rec, 0, batch)
    return _to_branch(shooting, rec, args, path, batch, to_solution)


def _to_branch(shooting, rec: _Record, args, path, batch, to_solution) -> Branch:
    if is_traced((rec, args)):
        return _whole_branch(shooting, rec, args, path, batch, to_solution)[0]
    # Outside jit: assembled as one compiled program (op by op, each of its ~50
    # operations would compile on its own), then the points of the branch only and
    # one entry per event, taken on the host.
    branch, fold_found, point_found = _whole_branch_jitted(
        shooting, rec, args, path, batch, to_solution)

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


def _whole_branch(shooting, rec: _Record, args, path, batch, to_solution) -> Branch:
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


_whole_branch_jitted = eqx.filter_jit(_whole_branch)
