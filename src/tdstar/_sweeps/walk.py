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
from .._core.tracing import persistent_jit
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


# The phases of the walk from one branch point to the next.
_FIRST_SOLVE = 0  # the natural-parameter solve at the starting value, cold
_STEPPING = 1  # step attempts along the branch, halving the step on failure
_LOCATING = 2  # secant (Illinois) trials on the bracket of an event the step crossed
_DONE = 3


class _Step(eqx.Module):
    """The step's accepted end, and the event functions at its two ends."""

    end: _Evaluation
    length: Float[Array, ""]  # its arclength (the `sigma` it was solved with)
    values_start: Float[Array, " 3"]  # the event functions at the step's start
    values_end: Float[Array, " 3"]  # and at its end
    bound: Float[Array, ""]  # the end of the parameter range the step heads to


class _Bracket(eqx.Module):
    """The bracket `[a, b]` (in arclength along the step) of the event being
    located, with the event function's values and the states at its ends."""

    kind: Int[Array, ""]  # _BOUND, _FOLD or _BRANCH_POINT; 3 for none
    a: Float[Array, ""]
    value_a: Float[Array, ""]
    x_a: Float[Array, " nu1"]
    b: Float[Array, ""]
    value_b: Float[Array, ""]
    x_b: Float[Array, " nu1"]
    kept: Int[Array, ""]  # Illinois: which end was kept last (-1 a, +1 b, 0 none)
    trials: Int[Array, ""]
    chord_lu: Float[Array, "nu1 nu1"]  # the chord matrix of the next trial
    chord_piv: Int[Array, " nu1"]


class _Events(eqx.Module):
    """Per event kind: found on the step, located to tolerance, and where."""

    found: Bool[Array, " 3"]
    located: Bool[Array, " 3"]
    s: Float[Array, " 3"]  # arclength past the step's start
    x: Float[Array, "3 nu1"]
    points: Point  # batched over the 3 kinds


class _Walk(eqx.Module):
    phase: Int[Array, ""]
    ds: Float[Array, ""]  # the step length to try next
    failures: Int[Array, ""]  # step attempts that failed
    iterations: Int[Array, ""]  # corrections over all evaluations
    last: _Evaluation  # the newest evaluation (a failed step's is reported)
    step: _Step
    bracket: _Bracket
    events: _Events


def _event_values(evaluation: _Evaluation, bound, logdet_start):
    """The three event functions at an evaluation: parameter minus bound, the
    parameter's component of the (unnormalised) tangent, the determinant of the
    bordered Jacobian relative to the step's start."""
    return jnp.stack([evaluation.x[-1] - bound, evaluation.tau[-1],
                      evaluation.sign * jnp.exp(evaluation.logdet - logdet_start)])


def _next_event(walk: _Walk, first_kind, enabled) -> _Walk:
    """The bracket of the first event kind `>= first_kind` whose function changes
    sign over the step; the walk is done when none is left."""
    step = walk.step
    change = (enabled & (step.values_start * step.values_end < 0)
              & (jnp.arange(3) >= first_kind))
    kind = jnp.where(jnp.any(change), jnp.argmax(change), 3)
    k = jnp.minimum(kind, 2)
    # (The bracket's states are kept from before: the first trial starts from its
    # secant point between them, and the corrector moves it onto the branch.)
    bracket = eqx.tree_at(
        lambda br: (br.kind, br.a, br.value_a, br.b, br.value_b, br.kept, br.trials,
                    br.chord_lu, br.chord_piv),
        walk.bracket,
        (kind, jnp.asarray(0.0), step.values_start[k], step.length,
         step.values_end[k], jnp.asarray(0), jnp.asarray(0), step.end.lu,
         step.end.piv),
    )
    found = (walk.events.found & (jnp.arange(3) < first_kind)) | change
    return eqx.tree_at(
        lambda w: (w.phase, w.bracket, w.events.found), walk,
        (jnp.where(kind < 3, _LOCATING, _DONE), bracket, found))


def _secant_point(bracket: _Bracket):
    """The bracket's next trial: the secant root, the midpoint if it falls outside;
    its arclength and the state interpolated there."""
    br = bracket
    s = br.b - br.value_b * (br.b - br.a) / (br.value_b - br.value_a)
    inside = jnp.isfinite(s) & (s > jnp.minimum(br.a, br.b)) & (
        s < jnp.maximum(br.a, br.b))
    s = jnp.where(inside, s, (br.a + br.b) / 2)
    x = br.x_a + (s - br.a) / (br.b - br.a) * (br.x_b - br.x_a)
    return s, x


def _after_step(walk: _Walk, carry: _Carry, cfg: _Config, evaluation: _Evaluation,
                sigma, enabled) -> _Walk:
    """A solve or step attempt done: accept it and look for the events it crossed
    (the first solve has none), or halve the step, or give up."""
    start = walk.phase == _FIRST_SOLVE
    ds_half = walk.ds / 2
    gave_up = ~evaluation.ok & ((ds_half < cfg.ds_min) | start)
    lam = evaluation.x[-1]
    out = (lam > cfg.p_max) | (lam < cfg.p_min)
    bound = jnp.where(lam > cfg.p_max, cfg.p_max, cfg.p_min)
    values_start = jnp.stack([carry.x[-1] - bound, carry.t[-1], carry.sign])
    values_end = _event_values(evaluation, bound, carry.logdet)
    # The range's end counts as crossed only where the step went past it.
    values_end = values_end.at[_BOUND].set(jnp.where(out, values_end[_BOUND], 0.0))
    step = _Step(end=evaluation, length=sigma, values_start=values_start,
                 values_end=values_end, bound=bound)
    accepted = eqx.tree_at(lambda w: w.step, walk, step)
    accepted = jax.lax.cond(
        start, lambda w: eqx.tree_at(lambda w_: w_.phase, w, jnp.asarray(_DONE)),
        lambda w: _next_event(w, 0, enabled), accepted)
    failed = eqx.tree_at(
        lambda w: (w.ds, w.failures, w.phase), walk,
        (jnp.where(gave_up, walk.ds, ds_half), walk.failures + 1,
         jnp.where(gave_up, _DONE, walk.phase)))
    return tree_select(evaluation.ok, accepted, failed)


def _after_trial(walk: _Walk, evaluation: _Evaluation, values, s, enabled) -> _Walk:
    """A trial at arclength `s` on the bracket done: one Illinois update, and when
    the event is located (or cannot be), its record and the next event."""
    br = walk.bracket
    k = br.kind
    value = values[k]
    trials = br.trials + 1
    # Keep the end whose sign differs from the trial's: [a, s] when the root is
    # between a and s, else [s, b]; Illinois halves the kept end's value when it is
    # kept twice in a row.
    keep_a = jnp.sign(value) == jnp.sign(br.value_b)
    kept = jnp.where(keep_a, -1, 1)
    a = jnp.where(keep_a, br.a, s)
    value_a = jnp.where(keep_a, jnp.where(br.kept == -1, br.value_a / 2, br.value_a),
                        value)
    x_a = jnp.where(keep_a, br.x_a, evaluation.x)
    b = jnp.where(keep_a, s, br.b)
    value_b = jnp.where(keep_a, value,
                        jnp.where(br.kept == 1, br.value_b / 2, br.value_b))
    x_b = jnp.where(keep_a, evaluation.x, br.x_b)
    converged = (value == 0) | (jnp.abs(b - a) <= 1e-12 * walk.step.length + 1e-300)
    finished = converged | ~evaluation.ok | (trials >= _MAX_LOCATE)
    # (A failed trial leaves the bracket as it was.)
    ends = tree_select(evaluation.ok, (a, value_a, x_a, b, value_b, x_b, kept),
                       (br.a, br.value_a, br.x_a, br.b, br.value_b, br.x_b, br.kept))
    bracket = eqx.tree_at(
        lambda b_: (b_.a, b_.value_a, b_.x_a, b_.b, b_.value_b, b_.x_b, b_.kept,
                    b_.trials, b_.chord_lu, b_.chord_piv),
        br,
        ends + (trials, jnp.where(evaluation.ok, evaluation.lu, br.chord_lu),
                jnp.where(evaluation.ok, evaluation.piv, br.chord_piv)),
    )
    walk = eqx.tree_at(lambda w: w.bracket, walk, bracket)
    return jax.lax.cond(
        finished,
        lambda w: _record_event(w, evaluation, values, s, converged, enabled),
        lambda w: w, walk)


def _record_event(walk: _Walk, evaluation: _Evaluation, values, s, converged,
                  enabled) -> _Walk:
    """The event of the bracket's kind located at the last trial (a failed trial
    leaves the bracket's end nearer the root, by its function value, as the
    estimate); the end of the range becomes the step's end, so that folds and branch
    points are looked for on the shortened step."""
    br, ev = walk.bracket, evaluation
    k = br.kind
    nearer_a = jnp.abs(br.value_a) < jnp.abs(br.value_b)
    best_s = jnp.where(ev.ok, s, jnp.where(nearer_a, br.a, br.b))
    best_x = jnp.where(ev.ok, ev.x, jnp.where(nearer_a, br.x_a, br.x_b))
    events = walk.events
    events = eqx.tree_at(
        lambda e: (e.located, e.s, e.x, e.points), events,
        (events.located.at[k].set(ev.ok & converged), events.s.at[k].set(best_s),
         events.x.at[k].set(best_x),
         jtu.tree_map(lambda arr, p: arr.at[k].set(p), events.points, ev.point)))
    walk = eqx.tree_at(lambda w: w.events, walk, events)
    on_bound = (k == _BOUND) & ev.ok
    shortened = eqx.tree_at(
        lambda w: (w.step.end, w.step.length, w.step.values_end), walk,
        (ev, s, values.at[_BOUND].set(0.0)))
    return _next_event(tree_select(on_bound, shortened, walk), k + 1, enabled)


def _initial_walk(carry: _Carry, empty: _Evaluation, first) -> _Walk:
    nan3 = jnp.full(3, jnp.nan)
    nu1 = carry.x.shape[0]
    return _Walk(
        phase=jnp.where(first, _FIRST_SOLVE, _STEPPING), ds=carry.ds,
        failures=jnp.asarray(0), iterations=jnp.asarray(0), last=empty,
        step=_Step(end=empty, length=jnp.asarray(0.0), values_start=nan3,
                   values_end=nan3, bound=jnp.asarray(jnp.nan)),
        bracket=_Bracket(
            kind=jnp.asarray(3), a=jnp.asarray(0.0), value_a=jnp.asarray(0.0),
            x_a=carry.x, b=jnp.asarray(0.0), value_b=jnp.asarray(0.0), x_b=carry.x,
            kept=jnp.asarray(0), trials=jnp.asarray(0), chord_lu=carry.lu,
            chord_piv=carry.piv),
        events=_Events(
            found=jnp.zeros(3, bool), located=jnp.zeros(3, bool), s=nan3,
            x=jnp.zeros((3, nu1)),
            points=jtu.tree_map(lambda p: jnp.stack([p] * 3), empty.point)),
    )


def _walk(ctx: _Context, cfg: _Config, carry: _Carry, enabled, empty: _Evaluation):
    """From the newest point (or the guess) to the next point of the branch."""
    nu1 = carry.x.shape[0]
    first = carry.count == 0
    row_along = ctx.weights * carry.t

    def body(walk: _Walk) -> _Walk:
        start, locating = walk.phase == _FIRST_SOLVE, walk.phase == _LOCATING
        s_trial, x_trial = _secant_point(walk.bracket)
        sigma = jnp.where(start, 0.0, jnp.where(locating, s_trial, walk.ds))
        # Along the tangent, or (a first attempt with two points behind) on the
        # Hermite cubic through them.
        along = jnp.where((carry.count >= 2) & (walk.failures == 0),
                          _hermite(carry, walk.ds), carry.x + walk.ds * carry.t)
        x_pred = jnp.where(start, carry.x, jnp.where(locating, x_trial, along))
        # The first solve is the natural-parameter one (row e_lam, sigma 0), cold.
        row = jnp.where(start, _unit(nu1), row_along)
        lu = jnp.where(locating, walk.bracket.chord_lu, carry.lu)
        piv = jnp.where(locating, walk.bracket.chord_piv, carry.piv)
        evaluation = _evaluate(ctx, x_pred, carry.x, row, sigma, lu, piv, ~start,
                               ~start)
        values = _event_values(evaluation, walk.step.bound, carry.logdet)
        walk = eqx.tree_at(lambda w: (w.last, w.iterations), walk,
                           (evaluation, walk.iterations + evaluation.point.iterations))
        return jax.lax.cond(
            locating,
            lambda w: _after_trial(w, evaluation, values, s_trial, enabled),
            lambda w: _after_step(w, carry, cfg, evaluation, sigma, enabled), walk)

    walk = jax.lax.while_loop(lambda w: w.phase != _DONE, body,
                              _initial_walk(carry, empty, first))
    return _next_point(ctx, cfg, carry, walk, first)


def _next_point(ctx: _Context, cfg: _Config, carry: _Carry, walk: _Walk, first):
    """The carry and the record of the point the walk reached (or of its failure)."""
    c = carry
    # Only an accepted solve (first or step) sets the step's end.
    ok = walk.step.end.ok
    end = tree_select(ok, walk.step.end, walk.last)
    tau = end.tau
    norm = jnp.sqrt(jnp.sum(ctx.weights * tau**2))
    # The first tangent is oriented by `direction`; the next ones by the bordered
    # solve itself (`<t_k, tau> = 1 > 0`).
    t = tau / norm * jnp.where(first, cfg.direction, 1.0)
    lu, piv = jsl.lu_factor(jnp.concatenate([end.J, (ctx.weights * t)[None]]))
    sign, logdet = _lu_det(lu, piv)
    length = walk.step.length
    s = c.s + jnp.where(first, 0.0, length)
    lam = end.x[-1]
    # The range's end reached (on the bound, or beyond it if the step started on it).
    out = ~first & ((lam > cfg.p_max) | (lam < cfg.p_min) | walk.events.found[_BOUND])
    fast = (walk.failures == 0) & (end.refreshes == 0)
    ds_next = jnp.where(fast & ~first, jnp.minimum(walk.ds * cfg.grow, cfg.ds_max),
                        walk.ds)
    # The failed attempt reported: the step could not be made down to ds_min.
    point = end.point
    point = eqx.tree_at(
        lambda p: (p.iterations, p.result), point,
        (walk.iterations,
         RESULTS.where(ok, point.result,
                       RESULTS.where(point.result == RESULTS.continuation_step_rejected,
                                     RESULTS.arclength_step_failed, point.result))),
    )
    new_carry = _Carry(
        x=jnp.where(ok, end.x, c.x), t=jnp.where(ok, t, c.t),
        lu=jnp.where(ok, lu, c.lu), piv=jnp.where(ok, piv, c.piv),
        sign=jnp.where(ok, sign, c.sign), logdet=jnp.where(ok, logdet, c.logdet),
        s=jnp.where(ok, s, c.s), ds=ds_next, count=c.count + 1,
        ended=~ok | out | (c.count + 1 >= cfg.points),
        x_prev=c.x, t_prev=c.t, h=length,
    )
    events = walk.events
    found = events.found & ok & ~first
    record = _Record(
        point=point, lam=lam, s=jnp.where(ok, s, jnp.nan),
        step=jnp.where(first, 0.0, length), t=jnp.where(ok, t, jnp.nan),
        sign=jnp.where(ok, sign, jnp.nan), on_branch=jnp.asarray(True), found=found,
        located=events.located & found, event_s=c.s + events.s,
        event_lam=events.x[:, -1], event_points=events.points,
    )
    return new_carry, record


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


@persistent_jit
def _arclength_chunk(ctx: _Context, cfg: _Config, carry: _Carry, *, length, enabled):
    empty = _empty_evaluation(ctx.shooting, carry.x.shape[0])
    enabled = jnp.asarray(enabled)

    def one(c, _):
        return jax.lax.cond(c.ended, lambda c_: _skip(c_, empty),
                            lambda c_: _walk(ctx, cfg, c_, enabled, empty), c)

    return jax.lax.scan(one, carry, None, length=length)
