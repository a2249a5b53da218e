"""One point of a pseudo-arclength branch after another: the step from the newest
point (predictor, corrector, step halving), the location of the events the step
crossed (the end of the parameter range, folds, branch points), and the scan of
such steps that is one compiled program per chunk of the branch.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import jax.tree_util as jtu
from jaxtyping import Array, Bool, Float, Int

from .._core.results import RESULTS
from .._shooting.point import Point, tree_select
from .corrector import _Context, _evaluate, _Evaluation, _lu_det, _unit


# ---------------------------------------------------------------------------------
# One branch point: a while loop of evaluations (first solve, or step attempts, then
# the events' location).
# ---------------------------------------------------------------------------------


# The most secant (Illinois) evaluations spent locating one event.
_MAX_LOCATE = 40
# The events located on a step, in this order: the end of the parameter range first
# (it may shorten the step), then folds, then branch points.
_BOUND, _FOLD, _BRANCH_POINT = 0, 1, 2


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
