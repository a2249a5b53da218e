"""The default root finder: Newton's method, globalised.

`GlobalNewton` takes Newton's full steps as `optimistix.Newton` does, with the same
test to stop, so that on a regular problem it is Newton: one Jacobian and one LU
solve per iteration, the same iterations and the same answer (the warm obstacle:
4 iterations each, the same residual and cost to the bit). It leaves Newton's mode
for good, for Levenberg-Marquardt's (optimistix's damped steps in its classical
trust region, as `optimistix.LevenbergMarquardt`), where Newton's step is not
finite (a singular Jacobian: a free final time from a guess at rest, a family of
extremals that is not isolated, a nonholonomic system at rest), where the residual
at its step is not finite, or where it grows the squared residual more than
`growth` (1e4) times the least so far. (Newton's mode is non-monotone on purpose:
Newton often passes through larger residuals on its way to quadratic convergence,
as on the sleigh from a path, and a monotone test turned such solves into stalled
damped ones.)

The damped mode converges more slowly (linearly where the solutions are not
isolated), so a small step ends it only with the residual below a floor: `1e-4 atol`,
or the residual's round-off, `100 eps (1 + |u|)`, where that is larger; and so
does a rejected step at a residual below the floor (at round-off the trust
region's test is noise: `stop_at_round_off`'s reasoning, with this floor), and a
next step within the unknowns' round-off at a residual below `atol` (a
least-squares minimum: where the discretisation leaves no exact root).
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import optimistix as optx


# In the damped mode, the residual below which a small accepted step ends the solve,
# relative to `atol` (module docstring of `GlobalNewton.terminate`).
DAMPED_FLOOR = 1e-4
# ...or, where that is below it, this many roundings of the unknowns: the residual's
# round-off floor (an iterate's flows carry errors of a few eps |u| per step, and
# the Jacobian amplifies them).
ROUND_OFF = 100.0


class _State(eqx.Module):
    f_info: optx.FunctionInfo.ResidualJac
    newton: jax.Array
    newton_ok: jax.Array
    lin_state: Any  # the linear solver's state (an LU) for f_info's Jacobian


class NewtonOrDamped(optx.AbstractDescent):
    """Newton's step where the search asks for it (step size `inf`) and it is
    finite; else a Levenberg-Marquardt step damped by `1 / step_size` (the trust
    region's), or, where Newton's is not finite at Newton's turn, by `|r|^2`
    (module docstring). For residuals and unknowns that are single arrays (the
    shooting's)."""

    linear_solver: lx.AbstractLinearSolver = lx.AutoLinearSolver(well_posed=None)

    def init(self, y, f_info_struct):
        # Zeros of the structure's shapes (its static parts kept), as optimistix's
        # own descents start.
        f_info = jtu.tree_map(
            lambda x: jnp.zeros(x.shape, x.dtype)
            if isinstance(x, jax.ShapeDtypeStruct) else x, f_info_struct)
        return _State(f_info=f_info, newton=jnp.zeros_like(y),
                      newton_ok=jnp.array(False),
                      lin_state=self.linear_solver.init(f_info.jac, {}))

    def query(self, y, f_info, state, kept=None):
        """Newton's step at `f_info`; with `kept` true (a chord step: `f_info`'s
        Jacobian the one `state` was for), from `state`'s factorisation."""
        del y
        if kept is None:
            lin_state = self.linear_solver.init(f_info.jac, {})
        else:
            lin_state = jax.lax.cond(
                kept, lambda _: state.lin_state,
                lambda _: self.linear_solver.init(f_info.jac, {}), None)
        sol = lx.linear_solve(f_info.jac, f_info.residual, self.linear_solver,
                              state=lin_state, throw=False)
        ok = (sol.result == lx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
        return _State(f_info=f_info, newton=sol.value, newton_ok=ok,
                      lin_state=lin_state)

    def step(self, step_size, state):
        r = state.f_info.residual
        newton = state.newton_ok & jnp.isinf(step_size)
        safe = jnp.where(jnp.isinf(step_size), 1.0, step_size)
        tiny = jnp.finfo(r.dtype).tiny
        damping = jnp.where(jnp.isinf(step_size), jnp.sum(r**2), 1 / safe)
        damping = jnp.maximum(damping, tiny)
        zeros = jnp.zeros_like(state.newton)
        matrix = state.f_info.jac.as_matrix()  # (a matrix already)

        def damped(_):
            # The stacked least-squares system [J; sqrt(lambda) I] dx = [r; 0], by
            # QR (not the normal equations, which square J's condition number).
            n = zeros.shape[0]
            stacked = jnp.concatenate(
                [matrix, jnp.sqrt(damping) * jnp.eye(n, dtype=r.dtype)])
            q, upper = jnp.linalg.qr(stacked)
            dx = jax.scipy.linalg.solve_triangular(
                upper, q.T @ jnp.concatenate([r, zeros]))
            # Singular only where J and r are finite: a non-finite residual (a
            # node on a singularity of H) is the non-finite machinery's to
            # report (`nonfinite_state`), as lineax's solve left it.
            finite_in = (jnp.all(jnp.isfinite(matrix))
                         & jnp.all(jnp.isfinite(r)))
            ok = jnp.all(jnp.isfinite(dx))
            failure = optx.RESULTS.where(
                finite_in, optx.RESULTS.singular,
                optx.RESULTS.promote(lx.RESULTS.nonfinite_input))
            return dx, optx.RESULTS.where(ok, optx.RESULTS.successful, failure)

        def full(_):
            return state.newton, optx.RESULTS.successful

        dx, result = jax.lax.cond(newton, full, damped, None)
        return -dx, result


class _SearchState(eqx.Module):
    damped: jax.Array  # Levenberg-Marquardt from here on
    best: jax.Array
    region: Any  # the trust region's state
    nonfinite_seen: jax.Array
    nonfinite_point: jax.Array


class NewtonFirst(optx.AbstractSearch):
    """The search of `GlobalNewton`, in two modes.

    Newton's: the full step (step size `inf`, which `NewtonOrDamped` reads as
    Newton's) is accepted where the residual there is finite and `|r|^2` at most
    `growth` times the least accepted so far. (Non-monotone: plain Newton often
    passes through larger residuals on its way to quadratic convergence, as on the
    sleigh from a path; a monotone test turned such solves into stalled damped
    ones.) A singular Jacobian (no finite Newton step), a non-finite residual or a
    larger growth switches to Levenberg-Marquardt's, for the rest of the solve:
    optimistix's `ClassicalTrustRegion` on the damped steps, as
    `optimistix.LevenbergMarquardt`, from the last accepted point.

    Also records the last point tried whose residual was not finite (a segment's
    flow failed there: a stage solve short of round-off, a state blown up), where
    a failed solve's cause is (`GlobalNewton.postprocess`).
    """

    growth: float = 1e4
    region: optx.ClassicalTrustRegion = optx.ClassicalTrustRegion()

    def init(self, y, f_info_struct):
        return _SearchState(jnp.array(False), jnp.array(jnp.inf),
                            self.region.init(y, f_info_struct), jnp.array(False),
                            jnp.zeros_like(y))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        loss = jnp.sum(f_info.residual**2)
        loss_eval = jnp.sum(f_eval_info.residual**2)
        finite = jnp.isfinite(loss_eval)
        newton_ok = first_step | (
            finite & (loss_eval <= self.growth * jnp.minimum(state.best, loss)))
        size, region_accept, _, region = self.region.step(
            first_step, y, y_eval, f_info, f_eval_info, state.region)
        # The step that fails Newton's test starts the damped mode: rejected, and
        # the trust region from its initial size.
        switch = ~state.damped & ~newton_ok
        damped = state.damped | switch
        accept = jnp.where(state.damped, region_accept & finite, newton_ok)
        region = jtu.tree_map(lambda a, b: jnp.where(switch, a, b),
                              self.region.init(y, None), region)
        size = jnp.where(damped, jnp.where(switch, region.step_size, size), jnp.inf)
        best = jnp.where(accept, jnp.minimum(state.best, loss_eval), state.best)
        return size, accept, optx.RESULTS.successful, _SearchState(
            damped, best, region, state.nonfinite_seen | ~finite,
            jnp.where(finite, state.nonfinite_point, y_eval))


class _CoreState(eqx.Module):
    """The iteration's state: optimistix's Gauss-Newton state, the Jacobian a
    matrix (`_residual_and_jacobian`)."""

    first_step: jax.Array
    y_eval: jax.Array
    search_state: _SearchState
    f_info: optx.FunctionInfo.ResidualJac
    aux: Any
    descent_state: _State
    terminate: jax.Array
    result: optx.RESULTS
    num_steps: jax.Array
    num_accepted_steps: jax.Array
    num_steps_since_acceptance: jax.Array
    stale: jax.Array  # f_info's Jacobian is an earlier point's (a chord step)


def _residual_and_jacobian(fn, y, args, tags):
    """The residual at `y`, with its Jacobian materialised by forward mode (the
    primal once, a tangent per unknown), and the auxiliary output.

    Not optimistix's `jax.linearize` into a `FunctionLinearOperator` (issue 31):
    that operator carries the linearised program as a static part of the loop's
    state, so that its `init` traced the flows and their linearisation a second
    time only to learn that structure (0.8 s of the default solve's 1.8 s of
    tracing on the obstacle problem), and every `jac.mv` (the trust region's
    predicted reduction, at every step) was another pass of the tangent flows in
    the program. A matrix has a structure known from the shapes alone, and its
    products are products. (Both descents materialise it anyway.)
    """

    def value(y_):
        residual, aux = fn(y_, args)
        return residual, (residual, aux)

    matrix, (residual, aux) = jax.jacfwd(value, has_aux=True)(y)
    jac = lx.MatrixLinearOperator(matrix, tags)
    return optx.FunctionInfo.ResidualJac(residual, jac), aux


def _cauchy(rtol, atol, norm, y, y_diff, f, f_diff):
    """optimistix's Cauchy test (`cauchy_termination`) for single arrays: small
    differences in both the unknowns and the residual."""
    y_ok = norm(jnp.abs(y_diff) / (atol + rtol * jnp.abs(y))) < 1
    f_ok = norm(jnp.abs(f_diff) / (atol + rtol * jnp.abs(f))) < 1
    return y_ok & f_ok


class _Core(eqx.Module):
    """The iterations of `GlobalNewton` (its arguments): optimistix's Gauss-Newton
    iteration (`optimistix.AbstractGaussNewton`'s `init` and `step`, its search
    and descent here), on a Jacobian materialised as a matrix
    (`_residual_and_jacobian`), for unknowns and residuals that are single
    arrays."""

    rtol: float
    atol: float
    norm: Callable = optx.max_norm
    descent: NewtonOrDamped
    search: NewtonFirst
    chord: float | None

    def __init__(self, rtol: float, atol: float, norm: Callable = optx.max_norm,
                 linear_solver: lx.AbstractLinearSolver = lx.AutoLinearSolver(
                     well_posed=None), growth: float = 1e4,
                 chord: float | None = None):
        if chord is not None and not chord > 1:
            raise ValueError(f"`chord` must be None or above 1; got {chord!r}.")
        self.chord = chord
        self.rtol = rtol
        self.atol = atol
        self.norm = norm
        self.descent = NewtonOrDamped(linear_solver=linear_solver)
        self.search = NewtonFirst(growth, optx.ClassicalTrustRegion())

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        del fn, args, options
        if not (isinstance(y, jax.Array) and y.ndim == 1
                and isinstance(f_struct, jax.ShapeDtypeStruct)
                and len(f_struct.shape) == 1):
            raise ValueError(
                "`GlobalNewton` solves for unknowns and residuals that are single "
                f"1-d arrays (tdstar's shooting); got unknowns {jax.typeof(y)} and "
                f"a residual {f_struct}.")
        # Zeros of the shapes: nothing is traced to learn the state's structure.
        matrix = jnp.zeros(f_struct.shape + y.shape, y.dtype)
        f_info = optx.FunctionInfo.ResidualJac(
            jnp.zeros(f_struct.shape, f_struct.dtype),
            lx.MatrixLinearOperator(matrix, tags))
        return _CoreState(
            first_step=jnp.array(True),
            y_eval=y,
            search_state=self.search.init(y, f_info),
            f_info=f_info,
            aux=jtu.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), aux_struct),
            descent_state=self.descent.init(y, f_info),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
            num_steps=jnp.array(0),
            num_accepted_steps=jnp.array(0),
            num_steps_since_acceptance=jnp.array(0),
            stale=jnp.array(False),
        )

    def step(self, fn, y, args, options, state, tags):
        # optimistix's `AbstractGaussNewton.step`, but for two things: the
        # Jacobian (`_residual_and_jacobian`), and the auxiliary output returned,
        # that of the point accepted at this step (optimistix's gives the one
        # before it): `optimistix.root_find` tests `|f| < atol` on it, which would
        # otherwise lag one step behind.
        del options
        if self.chord is None:
            f_eval_info, aux_eval = _residual_and_jacobian(fn, state.y_eval, args,
                                                           tags)
            kept = None
        else:
            f_eval_info, aux_eval, kept = self._chord_or_fresh(fn, args, state, tags)
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step, y, state.y_eval, state.f_info, f_eval_info,
            state.search_state)
        num_steps_since_acceptance = jnp.where(
            accept, 0, state.num_steps_since_acceptance + 1)

        def accepted(descent_state):
            descent_state = self.descent.query(state.y_eval, f_eval_info,
                                               descent_state, kept)
            terminate = _cauchy(self.rtol, self.atol, self.norm, state.y_eval,
                                state.y_eval - y, f_eval_info.residual,
                                f_eval_info.residual - state.f_info.residual)
            stale = jnp.array(False) if kept is None else kept
            return (state.y_eval, f_eval_info, aux_eval, descent_state, terminate,
                    stale)

        def rejected(descent_state):
            return (y, state.f_info, state.aux, descent_state, jnp.array(False),
                    state.stale)

        y, f_info, aux, descent_state, terminate, stale = jax.lax.cond(
            accept, accepted, rejected, state.descent_state)
        y_descent, descent_result = self.descent.step(step_size, descent_state)
        result = optx.RESULTS.where(search_result == optx.RESULTS.successful,
                                    descent_result, search_result)
        state = _CoreState(
            first_step=jnp.array(False),
            y_eval=y + y_descent,
            search_state=search_state,
            f_info=f_info,
            aux=aux,
            descent_state=descent_state,
            terminate=terminate,
            result=result,
            num_steps=state.num_steps + 1,
            num_accepted_steps=state.num_accepted_steps + jnp.where(accept, 1, 0),
            num_steps_since_acceptance=num_steps_since_acceptance,
            stale=stale,
        )
        return y, state, aux

    def _chord_or_fresh(self, fn, args, state, tags):
        """The residual at the point to try, and the Jacobian to step from there:
        the last one kept (a chord step) where Newton's mode has reduced the
        residual `chord` times or more from the last accepted point, or reached
        its round-off; else a fresh one. Returns `(f_info, aux, kept)`.

        The residual first, and the Jacobian (forward mode, the primal again: one
        residual more) only where it is needed. (Not `jax.linearize`, whose
        primal pass keeps what the tangents need: measured 2.3x slower warm.)"""
        y_eval = state.y_eval
        residual, aux = fn(y_eval, args)
        loss = jnp.sum(residual**2)
        round_off = ROUND_OFF * jnp.finfo(loss.dtype).eps * (1 + self.norm(y_eval))
        kept = (~state.first_step & ~state.search_state.damped & jnp.isfinite(loss)
                & ((self.chord**2 * loss <= jnp.sum(state.f_info.residual**2))
                   | (self.norm(residual) < round_off)))
        matrix = jax.lax.cond(
            kept, lambda _: state.f_info.jac.as_matrix(),
            lambda _: jax.jacfwd(lambda u: fn(u, args)[0])(y_eval), None)
        jac = lx.MatrixLinearOperator(matrix, tags)
        return optx.FunctionInfo.ResidualJac(residual, jac), aux, kept

    # Newton's own test (optimistix's `Newton`): a full Newton step below
    # `atol + rtol |y|` from a point whose residual is below `atol` ends the solve at
    # the point it steps to, without linearising there first. The Gauss-Newton
    # family's test would (an accepted step, then the residual at the new point):
    # one more Jacobian than Newton on every solve (obstacle, warm: 5 iterations
    # against 4, 22% more time).
    def _newton_done(self, y, state):
        d = state.descent_state
        return (d.newton_ok & ~state.search_state.damped & ~state.stale
                & (state.num_steps_since_acceptance == 0)
                & ~state.first_step
                & (self.norm(d.newton) < self.atol + self.rtol * self.norm(y))
                & (self.norm(state.f_info.residual) < self.atol))

    def terminate(self, fn, y, args, options, state, tags):
        del fn, args, options, tags
        done, result = state.terminate, state.result
        # Damped steps converge more slowly than Newton's (linearly where the
        # solutions are not isolated): a small step there does not mean the next
        # residual is at round-off, so it ends the solve only with the residual
        # below `DAMPED_FLOOR atol`; else the solve goes on until a rejected step
        # at a residual below `atol` (`stop_at_round_off`: the round-off floor).
        damped = state.search_state.damped
        residual = self.norm(state.f_info.residual)
        # After a chord step (`chord`) the floor is the round-off's: a small chord
        # step does not bring the quadratic accuracy of a small Newton step.
        round_off = ROUND_OFF * jnp.finfo(residual.dtype).eps * (1 + self.norm(y))
        floor = jnp.where(damped, jnp.maximum(DAMPED_FLOOR * self.atol, round_off),
                          jnp.where(state.stale, round_off, self.atol))
        # In Newton's mode too: optimistix's own test (a small step and a small
        # change of the residual) accepts a point where the iteration stalls with
        # a large residual (an unreachable end: residual 0.087 reported as
        # converged); a root has its residual below `atol`.
        # (A stop that optimistix ends with a failure, or at a non-finite
        # residual, still ends here: the final pass then names the cause.)
        done = done & ((residual < floor) | ~jnp.isfinite(residual)
                       | (result != optx.RESULTS.successful))
        # A rejected step at a residual below the floor: at round-off, where the
        # trust region's test of actual against predicted reduction is noise (as
        # `stop_at_round_off` for optimistix's trust-region solvers, whose floor is
        # their `atol`; that wrapper is not applied to this solver).
        rejected = state.num_steps_since_acceptance > 0
        done = done | (rejected & (residual < floor))
        # A damped step to try next within the unknowns' round-off, with the
        # residual below `atol`: nothing can change any more, at a least-squares
        # minimum above the floor (a family of extremals broken by the
        # discretisation, which leaves it no exact root: the Heisenberg circles on
        # 8 x 16 Tsit5 steps stall at 1.0e-11, on 8 x 8 GL3 steps reach 5e-13).
        still = self.norm(state.y_eval - y) <= round_off
        done = done | (damped & still & (residual < self.atol))
        return done | self._newton_done(y, state), result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        # A failed solve that tried a point whose residual was not finite ends
        # there, as Newton's would: the final pass finds the first cause at it (a
        # stage solve failure, non-finite states), not at the last accepted point,
        # whose flows succeeded.
        search = state.search_state
        failed = (result != optx.RESULTS.successful) & search.nonfinite_seen
        y = jnp.where(self._newton_done(y, state), state.y_eval, y)
        y = jnp.where(failed, search.nonfinite_point, y)
        return y, aux, {}


class GlobalNewton(optx.AbstractRootFinder):
    """tdstar's default root finder: Newton's method, switching to
    Levenberg-Marquardt's where Newton's step is not finite or grows the residual
    too much (`NewtonFirst`, `NewtonOrDamped`; module docstring).

    A root finder (its iterations are optimistix's Gauss-Newton machinery, `_Core`):
    `optimistix.root_find` differentiates its root by the implicit function
    theorem on `r(u) = 0`, as it does Newton's, not on the least-squares
    optimality `J^T r = 0` (which needs the residual's second derivatives).

    **Arguments:**

    - `rtol`, `atol`: the convergence test's tolerances, in `norm`: a Newton step
        below `atol + rtol |u|` from a residual below `atol` (as optimistix's
        `Newton`); in the damped mode, an accepted step so small or a rejected
        step, either with the residual below its floor (module docstring).
    - `norm`: default `optimistix.max_norm`.
    - `linear_solver`: the Newton step's, on the Jacobian's matrix (default
        lineax's automatic choice: LU for the square shooting system; from 32
        segments `tdstar.solve` uses Newton on the block solver instead).
    - `growth`: how much Newton's mode lets `|r|^2` grow over its least (1e4).
    - `chord`: `None` (default): a fresh Jacobian at every step. A float `c > 1`:
        Newton's mode keeps its Jacobian and its factorisation (chord steps) while
        each step reduces the residual `c` times or more, or once the residual is
        at round-off, and takes a fresh one otherwise; it then stops at the
        round-off floor rather than on a small step (a chord step's is not
        Newton's quadratic accuracy). For integrators whose residual is much
        cheaper than its Jacobian: `tdstar.solve` sets `chord=10` with an explicit
        `tdstar.RungeKutta` (defaults.py). Under `jax.vmap` both branches run.

    **Raises:** `ValueError` for a `chord` that is not above 1.
    """

    core: _Core

    def __init__(self, rtol: float, atol: float, norm: Callable = optx.max_norm,
                 linear_solver: lx.AbstractLinearSolver = lx.AutoLinearSolver(
                     well_posed=None), growth: float = 1e4,
                 chord: float | None = None):
        self.core = _Core(rtol, atol, norm, linear_solver, growth, chord)

    @property
    def rtol(self):
        return self.core.rtol

    @property
    def atol(self):
        return self.core.atol

    @property
    def norm(self):
        return self.core.norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        return self.core.init(fn, y, args, options, f_struct, aux_struct, tags)

    def step(self, fn, y, args, options, state, tags):
        return self.core.step(fn, y, args, options, state, tags)

    def terminate(self, fn, y, args, options, state, tags):
        return self.core.terminate(fn, y, args, options, state, tags)

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.core.postprocess(fn, y, aux, args, options, state, tags, result)
