"""State-constrained problems: a direct interior-penalty seed, then the exact extremal
with touch points and boundary arcs by multi-point shooting.

A problem with `constraints=g` (`tdstar._model.constraints`) asks for `g(q, y) >= 0`
along the path. `solve_constrained` takes two steps.

1. **Interior-penalty seed.** `tdstar.direct` on the problem whose cost has the
   barrier `mu b_delta(g)` (`interior_problem`), from the straight line (which may
   cross the forbidden set: the relaxed barrier `b_delta` is finite there and pushes
   the path out), down a schedule of `(mu, delta)`: first `delta` shrinks at a fixed
   `mu` until the path is strictly feasible, then `mu` shrinks. Each solve is warm
   started from the previous one. Along the last seed `h mu / g_i` at the midpoints
   is the discrete multiplier of `g_i >= 0`: where it is concentrated on one or two
   intervals, the constraint is active at a **touch point** (the paper's sleigh about
   a disc: its constraint is of order two, and the extremal grazes the disc).
2. **Touch-point shooting.** The necessary conditions of the constrained problem
   (Bryson, Denham and Dreyfus 1963; Hartl, Sethi and Vickson 1995, section 4): on the
   arcs between touch points, Hamilton's equations of the unconstrained Hamiltonian;
   at a touch time `tau` of component `i`, `g_i = 0` and `dg_i/dt = 0` (the path
   grazes the boundary) and the costate jumps, `p(tau+) = p(tau-) - nu dg_i/d(q, y)`
   with `nu >= 0`; the state is continuous and so is `H` (the constraint does not
   depend on time). The unknowns are the start's unknowns, the states at the
   shooting nodes (`segments` per arc), the touch times and the jumps `nu`; each arc
   is smooth, so the integrator keeps its order and the cost comes out to the
   integrator's accuracy, with no barrier left in it.

The shooting solution is then checked on a fine grid: every `g_i >= -tol` on every
arc (else a touch point is missing) and every `nu >= 0` (a negative jump is no
multiplier); either failure is `RESULTS.state_constraint_unsolved`.

A boundary arc (the constraint active on an interval: a run of more than two
intervals carrying the seed's multiplier, or two runs of one component between which
its seed stays within `2e-2` of its scale, the entry and exit atoms of an arc of order
two) is solved by `tdstar._shooting.boundary_arcs`: the arc's Hamiltonian
`H_b = min_s H(x, p - s dg^(k-1)/dx)`, the entry and exit times and the entry's `k`
costate jumps as unknowns. Not solved (the result `state_constraint_unsolved` with the
seed): two components active on overlapping intervals, an order above 3, control
bounds together with a boundary arc.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._bvp.bvp import BVP, end_residual
from .._bvp.solution import Solution
from .._core.checks import (
    check_instance,
    check_int,
    check_x64,
    traced_args,
)
from .._core.results import first_failure_among, RESULTS, ShootingError
from .._core.round_off import stop_at_round_off
from .._core.tracing import persistent_jit
from .._direct.direct import direct
from .._direct.interior import check_constrained_bvp, interior_direct
from .._integrators.integrate import AbstractFixedStep, GaussLegendre
from .._model.constraints import (
    check_eager,
    constraint_values,
    unconstrained_problem,
)
from .boundary_arcs import (
    boundary_hamiltonian,
    constraint_order,
    jump_guess,
    Junctions,
    JunctionUnknowns,
    seed_structure,
)
from .constrained_solution import (
    check_constrained_guess,
    ConstrainedSolution,
    constraint_pattern,
)


# A midpoint carries the multiplier if its `h mu / g` is above this fraction of the
# largest; a run of more than `_TOUCH_RUN` such midpoints is a boundary arc.
_SIGNIFICANT = 1e-2
_TOUCH_RUN = 2
# A component whose seed stays above this fraction of its scale (its largest |g_i| at
# the ends) is inactive. (At a touch on the sleigh about a disc the
# seed's smallest g is 2.5e-7 of the scale, its neighbours' 1e-3 and more.)
_INACTIVE = 1e-4
_CHECK_GRID = 4001
# A component whose seed comes within this fraction of its scale, and whose smallest
# `g` shrinks by more than `_SHRINK` from the last subproblem but one (`mu` down by
# 10), is active too (`_active`).
_NEAR, _SHRINK = 1e-2, 3.0


class _Touches(JunctionUnknowns):
    """The touch-point shooting residual for a given number of touches (a pytree: new
    `args` or boundary values reuse the compiled solve)."""

    bvp: BVP  # of the unconstrained problem
    constraints: object
    components: tuple[int, ...] = eqx.field(static=True)
    segments: int = eqx.field(static=True)
    integrator: AbstractFixedStep = eqx.field(static=True)
    steps: int = eqx.field(static=True)

    @property
    def K(self) -> int:
        return len(self.components)

    @property
    def junction_count(self) -> int:
        return self.K

    def hamiltonian_of(self, arc: int):
        return self.bvp.hamiltonian  # (no boundary arcs here)

    def g(self, z, args, i):
        ham = self.bvp.hamiltonian
        q, y, _, _ = ham.split(z)
        return constraint_values(self.constraints, q, y, args)[i]

    def flows(self, x, args, integrand=False):
        """Every segment flowed: `(nodes, taus, nus, ends, result, cost)`, `result`
        the first failing segment's code (as `Junctions.flows`)."""
        nodes, taus, nus = self.unpack(x)
        ham = self.bvp.hamiltonian
        T = self.times(taus)
        t0s, t1s = T[:, :-1].reshape(-1), T[:, 1:].reshape(-1)
        cost = (lambda t, z: ham.lagrangian(z, args)) if integrand else None
        ends, results, costs = self.integrator.segments(
            ham, nodes, t0s, t1s, args, self.steps, cost)
        return nodes, taus, nus, ends, first_failure_among(results), jnp.sum(costs)

    def jump(self, z, nu, args, i):
        """`p -> p - nu dg_i/d(q, y)` at the state `z` (the state unchanged)."""
        n = self.bvp.n
        grad = jax.grad(lambda s: self.g(jnp.concatenate([s, z[n:]]), args, i))(z[:n])
        return z.at[n:].add(-nu * grad)

    def residual_of_flows(self, nodes, taus, nus, ends, args):
        S, n = self.segments, self.bvp.n
        ham = self.bvp.hamiltonian
        parts = []
        for k in range(self.K + 1):
            a = k * S
            # Continuity inside the arc.
            parts.append((ends[a:a + S - 1] - nodes[a + 1:a + S]).reshape(-1))
            if k == self.K:
                parts.append(end_residual(self.bvp, ends[a + S - 1]))
                continue
            i = self.components[k]
            before = ends[a + S - 1]
            after = self.jump(before, nus[k], args, i)
            parts.append(nodes[a + S] - after)
            # The path grazes the boundary: g_i = 0 and dg_i/dt = 0 (along
            # Hamilton's vector field, before the jump).
            value, rate = jax.jvp(lambda z: self.g(z, args, i), (before,),
                                  (ham.vector_field(0.0, before, args),))
            parts.append(jnp.stack([value, rate]))
        del n
        return jnp.concatenate(parts)

    def residual(self, x, args):
        nodes, taus, nus, ends, _, _ = self.flows(x, args)
        return self.residual_of_flows(nodes, taus, nus, ends, args)


def _result(segment, residual, cost, root_result) -> RESULTS:
    """The codes as `tdstar.solve` gives them (`first_cause` there, which this module
    cannot import: `tdstar.solve` dispatches here): a failing segment's own code,
    then a singular Jacobian, non-finite numbers, the root finder's verdict."""
    root = RESULTS.promote(root_result)
    finite = jnp.all(jnp.isfinite(residual)) & jnp.isfinite(cost)
    result = RESULTS.where(root == RESULTS.nonlinear_max_steps_reached,
                           RESULTS.shooting_max_steps, root)
    result = RESULTS.where(result == RESULTS.nonlinear_divergence,
                           RESULTS.shooting_diverged, result)
    nonfinite = (~finite | (root == RESULTS.nonfinite_input)
                 | (root == RESULTS.nonfinite))
    result = RESULTS.where(nonfinite, RESULTS.nonfinite_state, result)
    result = RESULTS.where(root == RESULTS.singular, RESULTS.singular_jacobian, result)
    return RESULTS.where(segment != RESULTS.successful, segment, result)


@persistent_jit
def _compiled(shooting: _Touches, x0, args, root_finder, max_steps):
    root = optx.root_find(shooting.residual, stop_at_round_off(root_finder), x0,
                          args, max_steps=max_steps, throw=False)
    nodes, taus, nus, ends, results, cost = shooting.flows(root.value, args,
                                                          integrand=True)
    R = shooting.residual_of_flows(nodes, taus, nus, ends, args)
    result = _result(results, R, cost, root.result)
    return nodes, taus, nus, ends, cost, jnp.max(jnp.abs(R)), result, \
        root.stats["num_steps"]


def _midpoint_multipliers(seed: Solution, constraints, mu, args):
    """`h mu / g_i` at the seed's midpoints, shape `(N, m)`, the midpoint times and
    the values `g_i` there."""
    ham = seed.hamiltonian
    zs, ts = np.asarray(seed.zs), np.asarray(seed.ts)
    zm, tm = 0.5 * (zs[1:] + zs[:-1]), 0.5 * (ts[1:] + ts[:-1])
    g = np.asarray(jax.vmap(lambda z: constraint_values(
        constraints, *ham.split(z)[:2], args))(jnp.asarray(zm)))
    h = np.diff(ts)[:, None]
    return h * mu / np.where(g > 0, g, np.nan), tm, g


def _active(history, constraints, g_mid, g_scale):
    """Which components are active along the seed: its smallest `g_i` below
    `_INACTIVE` of the scale (a touch point), or below `_NEAR` of it and shrinking
    with `mu` between the last two subproblems by more than `_SHRINK` (on a boundary
    arc `g ~ mu / eta`, which for a small multiplier density `eta` is far above a
    touch point's `g`: a path over a hill, `g` 8e-4 of its scale at mu = 1e-4, 8e-3 at
    1e-3; an inactive component's `g` does not follow `mu`)."""
    last = np.min(g_mid, axis=0)
    active = last <= _INACTIVE * g_scale
    if len(history) >= 2:
        before = history[-2]
        ham = before.hamiltonian
        zs = np.asarray(before.zs)
        zm = jnp.asarray(0.5 * (zs[1:] + zs[:-1]))
        g = np.asarray(jax.vmap(lambda z: constraint_values(
            constraints, *ham.split(z)[:2], before.args))(zm))
        shrinks = np.min(g, axis=0) > _SHRINK * np.maximum(last, 1e-300)
        active |= (last <= _NEAR * g_scale) & shrinks
    return active


def _node_guess(seed: Solution, times):
    """The seed's nodes interpolated at the shooting nodes of each arc, each arc from
    the seed's nodes on its own side of the touches (the seed's costate jumps across
    a touch within one interval)."""
    ts, zs = np.asarray(seed.ts), np.asarray(seed.zs)
    out = []
    for k in range(times.shape[0]):
        a, b = times[k, 0], times[k, -1]
        inside = (ts >= a) & (ts <= b)
        tk, zk = ts[inside], zs[inside]
        if tk.size < 2:
            tk, zk = ts, zs
        nodes = np.stack([np.interp(times[k, :-1], tk, zk[:, c])
                          for c in range(zs.shape[1])], axis=1)
        out.append(nodes)
    return np.concatenate(out)


def _min_constraint(sol: ConstrainedSolution, constraints, args):
    ts = np.linspace(float(sol.t0), float(sol.t1), _CHECK_GRID)
    # Each arc on its own closed interval (at a touch time both sides).
    values = []
    for k, arc in enumerate(sol.arcs):
        a, b = float(arc.ts[0]), float(arc.ts[-1])
        tk = np.clip(ts[(ts >= a) & (ts <= b)], a, b)
        # Padded with the arc's end to one length: one compiled dense output per
        # Hamiltonian, whatever the junction times (1.5 s a solve otherwise).
        tk = np.r_[a, tk, np.full(_CHECK_GRID + 1 - tk.size, b)]
        values.append(float(_arc_min_constraint(arc, jnp.asarray(tk), constraints,
                                                args)))
    return min(values)


@persistent_jit
def _arc_min_constraint(arc: Solution, ts, constraints, args):
    """The smallest `g_i` on the arc at the times `ts`, in one program (the dense
    output at the top level dispatches a program per 64 times: 0.35 s of a 0.38 s
    warm solve of the double integrator)."""
    z = arc.states(ts)
    ham = arc.hamiltonian
    return jnp.min(jax.vmap(lambda z: constraint_values(
        constraints, *ham.split(z)[:2], args))(z))


def solve_constrained(
    bvp: BVP,
    args=None,
    *,
    nodes: int = 64,
    segments: int = 4,
    integrator: AbstractFixedStep = GaussLegendre(3),
    steps: int = 16,
    root_finder=None,
    max_steps: int = 64,
    tol: float = 1e-10,
    throw: bool = True,
    guess: ConstrainedSolution | None = None,
) -> ConstrainedSolution:
    """Solve a problem with state constraints `g(q, y, args) >= 0`, from no guess or
    from the solution of a neighbouring problem.

    An interior-penalty `tdstar.direct` seed (the cost plus `mu` times the relaxed
    logarithmic barrier of `g`, from the straight line, down `mu` and `delta`), whose
    multipliers `h mu / g` locate the touch points and boundary arcs; then the exact
    extremal with its touch points and boundary arcs by multi-point shooting (module
    docstring).

    **Arguments:**

    - `bvp`: a `tdstar.BVP` built from a `tdstar.OptimalControlProblem` with
        `constraints`, both ends `tdstar.Fixed`, a fixed final time, no `bc`.
    - `args`: a dict (or `None`) passed to the problem's callables; the keys `"mu"`
        and `"delta"` are the seed's and are set here.
    - `nodes`: the seed's intervals (`tdstar.direct`).
    - `segments`: the shooting segments per arc.
    - `integrator`, `steps`: the fixed-step integrator on each segment and its steps.
    - `root_finder`: default `optimistix.Newton(rtol=1e-10, atol=1e-10)`.
    - `max_steps`: the most root-finder iterations.
    - `tol`: the largest violation `-min g` on the check grid that is accepted.
    - `throw`: raise `tdstar.ShootingError` if the solve fails.
    - `guess`: optional, a `tdstar.ConstrainedSolution` of the same BVP (typically at
        nearby `args`, the previous point of a sweep) on the same `segments`. The
        interior-penalty seed is skipped: the shooting starts from the guess's
        junction times, jumps and node states, with its structure (which components
        touch, which have boundary arcs, in which order). Where the structure has
        changed the solve fails (not converged, or the check below: the path
        crossing the boundary, a negative multiplier, junctions out of order); solve
        again without `guess` (`tdstar.sweep` does). The result's `seed` and
        `seed_multipliers` are the guess's.

    **Returns:** a `tdstar.ConstrainedSolution`.

    **Raises:**

    - `ValueError` for a BVP not built from a problem with `constraints`, a free final
        time or `bc`, `args` that are not a dict, `constraints` whose output is not a
        real array of shape `(m,)` or a scalar, or an end (`start`, `end`) that
        violates a constraint.
    - `ValueError` under `jax.jit` (or another transformation), or with `bvp` or
        `args` traced: the solve runs eagerly.
    - `ValueError` for a `guess` that is not a converged `tdstar.ConstrainedSolution`
        of this problem's state size and time interval on `segments` segments per arc.
    - `tdstar.ShootingError` with `throw=True` if the seed or the shooting fails, the
        seed shows a boundary arc that is not solved (module docstring), the path
        crosses the boundary between junctions or a touch multiplier is negative.
    """
    check_x64("tdstar.solve_constrained")
    check_instance("bvp", bvp, BVP, "tdstar.BVP")
    check_eager("tdstar.solve_constrained", bvp, args)
    problem = bvp.problem
    if problem is None or problem.constraints is None:
        raise ValueError(
            "tdstar.solve_constrained needs a BVP built from a "
            "`tdstar.OptimalControlProblem(..., constraints=g)`."
        )
    if bvp.free_time or bvp.bc is not None or bvp.start is None or bvp.end is None:
        raise ValueError(
            "tdstar.solve_constrained needs both ends as `tdstar.Fixed`, a fixed "
            "final time and no `bc`."
        )
    if args is not None and not isinstance(args, dict):
        raise ValueError(
            "`args` must be a dict (or None) for a constrained problem: the seed adds "
            f"its barrier weights `mu` and `delta` to it; got {type(args).__name__}."
        )
    segments = check_int("segments", segments)
    max_steps = check_int("max_steps", max_steps)
    if not isinstance(integrator, AbstractFixedStep):
        raise ValueError("`integrator` must be a fixed-step tdstar integrator.")
    args = traced_args({} if args is None else dict(args))
    constraints = problem.constraints
    unconstrained = BVP(unconstrained_problem(problem), bvp.t0, bvp.t1, bvp.start,
                        bvp.end)
    if guess is not None:
        check_constrained_guess(guess, unconstrained, segments)
        return _solve_from_guess(unconstrained, constraints, guess, args, segments,
                                 integrator, steps, root_finder, max_steps, tol,
                                 throw)
    history = []
    seed, weights = interior_direct(direct, bvp, args, nodes=nodes, throw=False,
                                    previous=history)
    if weights is None:
        if throw:
            raise ShootingError(
                "tdstar.solve_constrained: the interior-penalty seed (tdstar.direct "
                "with the barrier) did not converge at the first weight: "
                f"{RESULTS[seed.result]}; try more `nodes`."
            )
        # (`throw=False`: the failed seed as the answer, its own result code; a
        # sweep goes on past the point.)
        return _seed_only(seed, seed.result)
    mu, delta = weights
    w, tm, g_mid = _midpoint_multipliers(seed, constraints, mu,
                                         dict(args, mu=mu, delta=delta))
    g_scale = check_constrained_bvp(bvp, args)
    events = seed_structure(w, tm, g_mid, g_scale, _active(history, constraints,
                                                           g_mid, g_scale),
                            _SIGNIFICANT, _TOUCH_RUN)
    if any(kind == "arc" for kind, *_ in events):
        return _solve_junctions(unconstrained, constraints, events, seed, mu, args,
                                segments, integrator, steps, root_finder, max_steps,
                                tol, throw)
    components = tuple(i for _, i, _, _ in events)
    taus = np.array([times[0] for _, _, times, _ in events])
    masses = np.array([mass for *_, mass in events])
    shooting = _Touches(unconstrained, constraints, components, segments,
                        integrator, steps)
    times = np.asarray(shooting.times(jnp.asarray(taus, float)))
    z_nodes = _node_guess(seed, times)
    x0 = shooting.pack(jnp.asarray(z_nodes), jnp.asarray(taus, float),
                       jnp.asarray(masses, float))
    out = _touch_solution(shooting, x0, args, seed, jnp.asarray(masses, float),
                          root_finder, max_steps)
    return _checked(out, constraints, args, tol, throw, mu, "touch-point")


def _touch_solution(shooting: _Touches, x0, args, seed, seed_multipliers,
                    root_finder, max_steps) -> ConstrainedSolution:
    """The touch-point shooting from the unknowns `x0`, unchecked."""
    taus, nus, cost, res, result, iterations, converged, arcs = _shoot(
        shooting, x0, args, root_finder, max_steps)
    bvp = shooting.bvp
    return ConstrainedSolution(
        converged=converged, result=result, iterations=iterations, residual=res,
        cost=cost, t0=bvp.t0, t1=bvp.t1, touch_times=taus, multipliers=nus,
        violation=jnp.zeros(()), arcs=arcs, seed=seed,
        seed_multipliers=seed_multipliers, entry_times=jnp.zeros(0),
        exit_times=jnp.zeros(0), entry_multipliers=(), junction_times=taus,
        components=shooting.components, arc_components=(), orders=())


def _shoot(shooting: JunctionUnknowns, x0, args, root_finder, max_steps):
    """The compiled shooting from the unknowns `x0` (Newton to 1e-10 by default),
    and one `Solution` per arc between junctions (its end the last segment's), each
    with its arc's Hamiltonian: `(junction times, jumps, cost, residual, result,
    iterations, converged, arcs)`."""
    if root_finder is None:
        root_finder = optx.Newton(rtol=1e-10, atol=1e-10)
    nodes, taus, jumps, ends, cost, residual, result, iterations = _compiled(
        shooting, x0, args, root_finder, max_steps)
    T, S = shooting.times(taus), shooting.segments
    converged = result == RESULTS.successful
    arcs = tuple(
        Solution(converged=converged, result=result, iterations=iterations,
                 residual=residual, cost=cost, ts=T[a],
                 zs=jnp.concatenate([nodes[a * S:(a + 1) * S],
                                     ends[(a + 1) * S - 1][None]]),
                 hamiltonian=shooting.hamiltonian_of(a), args=args,
                 integrator=shooting.integrator, steps=shooting.steps)
        for a in range(T.shape[0])
    )
    return taus, jumps, cost, residual, result, iterations, converged, arcs


def _checked(out: ConstrainedSolution, constraints, args, tol, throw, mu,
             what) -> ConstrainedSolution:
    """The shooting's answer checked: the worst violation of `g >= 0` on the check
    grid (`violation`), the touch multipliers' sign; a failure is
    `state_constraint_unsolved` (raised with `throw`)."""
    converged, result = out.converged, out.result
    nus = np.asarray(out.multipliers)
    problems = []
    if bool(converged):
        g_min = _min_constraint(out, constraints, args)
        violation = max(0.0, -g_min)
        out = eqx.tree_at(lambda s: s.violation, out, jnp.asarray(violation))
        if violation > tol:
            problems.append(f"the path crosses the boundary by {violation:.3e} "
                            "between junctions (a touch point or an arc is missing)")
        if np.any(nus < 0):
            problems.append(f"a multiplier is negative ({nus})")
        ends = np.r_[float(out.t0), np.asarray(out.junction_times), float(out.t1)]
        if np.any(np.diff(ends) < 0):
            # The residual holds for arcs of negative length too (flowed backwards).
            problems.append(f"the junction times are out of order ({ends[1:-1]}): "
                            "an arc of negative length")
        for k, (a, b) in enumerate(zip(np.asarray(out.entry_times),
                                       np.asarray(out.exit_times))):
            # On an arc of order one the multiplier is >= 0 (Hartl, Sethi and
            # Vickson 1995, section 5): an arc forced where the optimum leaves the
            # boundary (two touches read as one arc) has eta < 0 somewhere.
            if out.orders[k] != 1:
                continue
            eta = out.boundary_multiplier(np.linspace(a, b, 33)[1:-1])
            if np.min(eta) < -1e-8 * max(1.0, np.max(np.abs(eta))):
                problems.append(f"the multiplier of boundary arc {k} is negative "
                                f"(down to {np.min(eta):.3e})")
    else:
        problems.append(f"the {what} shooting failed: {RESULTS[result]}")
    if problems:
        failed = RESULTS.where(converged, RESULTS.state_constraint_unsolved, result)
        out = eqx.tree_at(lambda s: (s.converged, s.result), out,
                          (jnp.asarray(False), failed))
        if throw:
            raise ShootingError(
                "tdstar.solve_constrained failed: " + "; ".join(problems) + ".\n"
                f"Residual reached: {float(out.residual):.3e} after "
                f"{int(out.iterations)} iterations; junction times "
                f"{np.asarray(out.junction_times)}, touch multipliers {nus}. The seed "
                "(`throw=False`, `.seed`) is the interior-penalty solution at "
                f"mu = {mu:g}."
            )
    return out


def _solve_junctions(unconstrained: BVP, constraints, events, seed: Solution, mu,
                     args, segments, integrator, steps, root_finder, max_steps, tol,
                     throw) -> ConstrainedSolution:
    """The extremal with boundary arcs (and touch points) of `events`
    (`tdstar._shooting.boundary_arcs`), from the seed."""
    problem = unconstrained.problem
    ham = unconstrained.hamiltonian
    ts, zs = np.asarray(seed.ts), np.asarray(seed.zs)
    n = unconstrained.n
    pattern, boundary, reason = [], [], None
    for kind, i, times, _ in events:
        if kind == "touch":
            pattern.append(("touch", i, 0))
            continue
        inside = (ts >= times[0]) & (ts <= times[1])
        xs = zs[inside, :n] if inside.sum() >= 1 else zs[:, :n]
        k = constraint_order(problem, constraints, i, jnp.asarray(xs), args)
        if k == 0:
            reason = (f"the controls do not appear in the first {3} time derivatives "
                      f"of `constraints` component {i}")
            break
        pattern.append(("arc", i, k))
        boundary.append(boundary_hamiltonian(problem, constraints, ham, i, k))
    # The junctions in the order of the seed's times (a touch of one component may
    # lie inside another's boundary arc).
    junctions = []
    for e, (kind, _, times, _) in enumerate(events):
        names = ("touch",) if kind == "touch" else ("entry", "exit")
        junctions += [(t, name, e) for t, name in zip(times, names)]
    junctions.sort()
    depth = np.cumsum([{"entry": 1, "exit": -1}.get(name, 0)
                       for _, name, _ in junctions])
    if reason is None and np.any(depth > 1):
        reason = "two components active on overlapping intervals are not supported"
    if reason is None and problem.bounds is not None:
        reason = "control `bounds` together with a boundary arc are not supported"
    if reason is not None:
        return _boundary_arc(seed, mu, None, throw, reason)
    points = tuple((name, e) for _, name, e in junctions)
    shooting = Junctions(unconstrained, problem, constraints, tuple(boundary),
                         tuple(pattern), points, segments, integrator, steps)
    taus = np.array([t for t, _, _ in junctions], float)
    times = np.asarray(shooting.times(jnp.asarray(taus)))
    z_nodes = _node_guess(seed, times)

    def seed_state(t, arc):
        # The seed's state at `t` from the nodes of the arc before (its own side).
        inside = (ts >= times[arc, 0]) & (ts <= times[arc, -1])
        tk, zk = (ts[inside], zs[inside]) if inside.sum() >= 2 else (ts, zs)
        return np.array([np.interp(t, tk, zk[:, c]) for c in range(zs.shape[1])])

    masses = [mass for *_, mass in events]
    jumps = jump_guess(shooting, z_nodes, taus, masses, seed_state, args)
    x0 = shooting.pack(jnp.asarray(z_nodes), jnp.asarray(taus),
                       jnp.asarray(jumps, float))
    seed_multipliers = jnp.asarray([masses[e] for e, (kind, _, _) in
                                    enumerate(pattern) if kind == "touch"], float)
    out = _junction_solution(shooting, x0, args, seed, seed_multipliers, root_finder,
                             max_steps)
    return _checked(out, constraints, args, tol, throw, mu, "boundary-arc")


def _junction_solution(shooting: Junctions, x0, args, seed, seed_multipliers,
                       root_finder, max_steps) -> ConstrainedSolution:
    """The shooting with boundary arcs from the unknowns `x0`, unchecked."""
    unconstrained, points, pattern = shooting.bvp, shooting.points, shooting.events
    taus_, jumps_, cost, res, result, iterations, converged, arcs = _shoot(
        shooting, x0, args, root_finder, max_steps)
    offsets = np.cumsum((0,) + shooting.jump_sizes)
    touches = [b for b, (what, _) in enumerate(points) if what == "touch"]
    entries = [b for b, (what, _) in enumerate(points) if what == "entry"]
    exits = [b for b, (what, _) in enumerate(points) if what == "exit"]
    arc_events = [e for e, (kind, _, _) in enumerate(pattern) if kind == "arc"]
    touch_events = [e for e, (kind, _, _) in enumerate(pattern) if kind == "touch"]
    out = ConstrainedSolution(
        converged=converged, result=result, iterations=iterations, residual=res,
        cost=cost, t0=unconstrained.t0, t1=unconstrained.t1,
        touch_times=taus_[np.array(touches, int)],
        multipliers=jnp.stack([jumps_[offsets[e]] for e in touch_events])
        if touch_events else jnp.zeros(0),
        violation=jnp.zeros(()), arcs=arcs, seed=seed,
        seed_multipliers=seed_multipliers,
        entry_times=taus_[np.array(entries, int)],
        exit_times=taus_[np.array(exits, int)],
        entry_multipliers=tuple(jumps_[offsets[e]:offsets[e + 1]]
                                for e in arc_events),
        junction_times=taus_,
        components=tuple(pattern[e][1] for e in touch_events),
        arc_components=tuple(pattern[e][1] for e in arc_events),
        orders=tuple(pattern[e][2] for e in arc_events))
    return out


def _solve_from_guess(unconstrained: BVP, constraints, guess: ConstrainedSolution,
                      args, segments, integrator, steps, root_finder, max_steps, tol,
                      throw) -> ConstrainedSolution:
    """The shooting of `guess`'s structure from its unknowns (its node states,
    junction times and jumps), at `args`: no seed."""
    z_nodes = jnp.concatenate([arc.zs[:-1] for arc in guess.arcs])
    taus = guess.junction_times
    seed_args = guess.seed.args
    mu = float(seed_args["mu"]) if isinstance(seed_args, dict) and (
        "mu" in seed_args) else float("nan")
    if not guess.arc_components:
        shooting = _Touches(unconstrained, constraints, guess.components, segments,
                            integrator, steps)
        x0 = shooting.pack(z_nodes, taus, guess.multipliers)
        out = _touch_solution(shooting, x0, args, guess.seed, guess.seed_multipliers,
                              root_finder, max_steps)
        return _checked(out, constraints, args, tol, throw, mu, "touch-point")
    shooting = _junctions_of(unconstrained, constraints, guess, segments, integrator,
                             steps)
    x0 = shooting.pack(z_nodes, taus, constraint_pattern(guess)[2])
    out = _junction_solution(shooting, x0, args, guess.seed, guess.seed_multipliers,
                             root_finder, max_steps)
    return _checked(out, constraints, args, tol, throw, mu, "boundary-arc")


def _junctions_of(unconstrained: BVP, constraints, sol: ConstrainedSolution,
                  segments, integrator, steps) -> Junctions:
    """The boundary-arc shooting of `sol`'s structure (`_pattern`)."""
    problem, ham = unconstrained.problem, unconstrained.hamiltonian
    events, points, _ = constraint_pattern(sol)
    boundary = tuple(boundary_hamiltonian(problem, constraints, ham, i, k)
                     for kind, i, k in events if kind == "arc")
    return Junctions(unconstrained, problem, constraints, boundary, events, points,
                     segments, integrator, steps)


def _boundary_arc(seed: Solution, mu, masses, throw, reason) -> ConstrainedSolution:
    """The answer where the seed shows a boundary arc that is not solved (no shooting
    is run), the seed its best approximation, as one arc."""
    message = (
        "tdstar.solve_constrained failed: the seed shows a boundary arc (a constraint "
        "active on an interval: its barrier multiplier h mu / g is spread over more "
        f"than {_TOUCH_RUN} intervals), which is not solved here: {reason}. "
        "The seed (`throw=False`, `.seed`) is the interior-penalty solution at mu = "
        f"{mu:g}, feasible at its quadrature points."
    )
    if throw:
        raise ShootingError(message)
    return _seed_only(seed, RESULTS.state_constraint_unsolved)


def _seed_only(seed: Solution, result) -> ConstrainedSolution:
    """A failed answer with no shooting run: the seed as its one arc."""
    inf = jnp.asarray(jnp.inf)
    return ConstrainedSolution(
        converged=jnp.asarray(False), result=result,
        iterations=jnp.asarray(0), residual=inf, cost=seed.cost, t0=seed.ts[0],
        t1=seed.ts[-1], touch_times=jnp.zeros(0), multipliers=jnp.zeros(0),
        violation=inf, arcs=(seed,), seed=seed,
        seed_multipliers=jnp.zeros(0), entry_times=jnp.zeros(0),
        exit_times=jnp.zeros(0), entry_multipliers=(), junction_times=jnp.zeros(0),
        components=(), arc_components=(), orders=())


def solve_from_solve(bvp: BVP, args, *, guess, integrator, steps, root_finder,
                     max_steps, throw, check_second_order) -> ConstrainedSolution:
    """`tdstar.solve` on a problem with `constraints`: `solve_constrained` with the
    options that mean the same there.

    **Raises:** `ValueError` for a `guess` other than a `tdstar.ConstrainedSolution`
    (the seed is the interior-penalty direct solve: no guess is needed; a
    ConstrainedSolution is `solve_constrained`'s `guess`) or `check_second_order=True`
    (not defined across touch points here).
    """
    if guess is not None and not isinstance(guess, ConstrainedSolution):
        raise ValueError(
            "`guess` is not used for a problem with `constraints` unless it is a "
            "tdstar.ConstrainedSolution (a warm start, solve_constrained's `guess`): "
            "tdstar.solve seeds it by tdstar.direct's interior-point subproblems "
            f"(tdstar.solve_constrained); got {type(guess).__name__}: pass "
            "guess=None."
        )
    if check_second_order:
        raise ValueError(
            "`check_second_order=True` is not available for a problem with "
            "`constraints` (the Jacobi fields across touch points are not computed)."
        )
    # A warm start is on the guess's segments (solve_constrained's 4 otherwise).
    segments = 4 if guess is None else guess.arcs[0].zs.shape[0] - 1
    return solve_constrained(bvp, args, integrator=integrator, segments=segments,
                             steps=16 if steps is None else steps,
                             root_finder=root_finder, max_steps=max_steps,
                             throw=throw, guess=guess)
