"""Boundary arcs of state constraints: the constraint active on an interval.

`tdstar.solve_constrained` (`tdstar._shooting.constrained`) reads the structure of the
constrained extremal off its interior-penalty seed: touch points, and boundary arcs,
where a component `g_i` of the constraint stays zero on an interval. This module
solves an extremal made of both, by multi-point shooting with the junction times and
the costate jumps as unknowns.

**The boundary arc (indirect adjoining; Bryson, Denham and Dreyfus 1963; Bryson and
Ho 1975, section 3.11; Hartl, Sethi and Vickson 1995, section 5).** Let `k` be the
order of `g_i`: its time derivatives `g^(j)` along `x' = f(x, u)`, `x = (q, y)`, do
not depend on `u` for `j < k`, and `g^(k)(x, u)` does (found at the seed's points by
differentiation, `constraint_order`). On the arc `g^(k)(x, u) = 0` (with
`g = ... = g^(k-1) = 0` at the entry, this keeps `g_i = 0`), and the control
maximises the pre-Hamiltonian `P(x, p, u) = p.f(x, u) - C(x, u)` under it:
`H_b(x, p) = max_u { P : g^(k)(x, u) = 0 }`. In tdstar's models `g^(k)` is affine in
`u`, `g^(k)(x, u) = a.f(x, u)` with `a = dg^(k-1)/dx` (`ydot = (G^D)^{-1}(u - b)`,
`qdot = basis(q) u`), so that `P - s g^(k) = P(x, p - s a, u)`, and by Lagrangian
duality (`P` concave in `u`, the constraint affine)

    H_b(x, p) = min_s H(x, p - s a),

`H` the unconstrained Hamiltonian: a convex function of the scalar `s`, quadratic for
a quadratic cost (one Newton step from 0 is exact: `s = a.dH/dp / (a.H_pp a)`, the
arc's equation at the unconstrained maximiser over the curvature). The arc's control
is the unconstrained maximiser at the shifted costate, `u*(x, p - s a)`, and `s` the
multiplier of `g^(k) = 0` (`dP/du = s dg^(k)/du`; Hartl, Sethi and Vickson's
`eta = -s`). The envelope theorem gives `dH_b/d(x, p) = d(P - s g^(k))/d(x, p)` at
the maximiser: Hamilton's equations of `H_b` are the indirect-adjoining conditions
on the arc, so that the arc is flowed by the same integrators (`H_b` a
`tdstar.Hamiltonian`), built from `H` and its derivatives along one costate
direction only.

**Junction conditions.** At the entry time `t_in`: the tangency conditions
`g^(j)(x) = 0`, `j = 0..k-1`, and the costate jump
`p(t_in+) = p(t_in-) - sum_j pi_j dg^(j)/dx` with `k` unknown multipliers `pi_j`
(the state continuous); at the exit `t_out` the state and costate are continuous.
`H` is continuous at both (the constraint does not depend on time). For a cost
strictly convex in `u`, `H` continuous at a junction is the same as the control
continuous there (`P` has one maximiser; the jump changes `P`'s `u`-dependence by a
multiple of `dg^(k)/du` and the value by `pi.(g^(1..k)) = 0`), and as a residual
`H_interior - H_b`, which is `>= 0` with a double zero, would make the Jacobian
singular at the solution; the residual is instead `g^(k)(x, u*(x, p)) = 0`, the
unconstrained maximiser `u*` on the interior side (before the entry's jump, after the
exit) satisfying the arc's equation, a simple zero. Counting: an entry adds the time
and `k` multipliers and the conditions `k + 1`; an exit its time and one condition.

A touch point is as in `tdstar._shooting.constrained`: `g_i = 0`, `g_i' = 0` and the
jump `p -> p - nu dg_i/dx`.
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._bvp.bvp import BVP, embed_start, end_residual, start_unknowns
from .._core.results import first_failure_among, RESULTS
from .._integrators.integrate import AbstractFixedStep
from .._model.constraints import constraint_values
from .._model.hamiltonian import Hamiltonian


# The highest order of a constraint that is looked for (g^(k) for k <= _MAX_ORDER).
_MAX_ORDER = 3
# d g^(j) / du below this (absolute, at every seed point on the arc) is zero: the
# derivatives come from autodiff, and a control that does not enter is an exact zero.
_ENTERS = 1e-12
# Two runs of one component's seed multiplier are one boundary arc if its `g` stays
# below this fraction of its scale between them: at an arc of order two the barrier's
# multiplier is concentrated at the entry and exit (Bryson, Denham and Dreyfus's
# double integrator with x <= 0.1: g ~ 2e-4 between, 2e-3 of the scale 0.1, measured
# at mu = 1e-4 on 64 intervals), between two separate touches of one obstacle it
# rises to the obstacle's size.
_ARC_GAP = 2e-2


def _velocity(problem, x, u, args):
    """`x' = f(x, u)`, `x = (q, y)`: the gradient of the pre-Hamiltonian in the
    costate (it is linear in it)."""
    nq, ny = problem.nq, problem.ny
    q, y = x[:nq], x[nq:]
    gq, gy = jax.grad(lambda pq, py: problem.pre_hamiltonian(q, y, pq, py, u, args),
                      argnums=(0, 1))(jnp.zeros(nq), jnp.zeros(ny))
    return jnp.concatenate([gq, gy])


def lie_derivative(problem, constraints, i, j, x, args, u=None):
    """`g_i^(j)(x, u)`, the `j`-th time derivative of `g_i` along `x' = f(x, u)`: the
    inner derivatives along `f(x, 0)` (they do not depend on `u` below the order),
    the outer one along `f(x, u)` (`u = 0` where not given)."""
    nq = problem.nq
    if j == 0:
        return constraint_values(constraints, x[:nq], x[nq:], args)[i]
    zero = jnp.zeros(problem.nu)
    u = zero if u is None else u

    def inner(x_):
        return lie_derivative(problem, constraints, i, j - 1, x_, args, zero)

    return jax.jvp(inner, (x,), (_velocity(problem, x, u, args),))[1]


def constraint_order(problem, constraints, i, xs, args) -> int:
    """The order `k` of `g_i` at the concrete states `xs` (shape `(N, nq + ny)`): the
    first `j` whose `g_i^(j)` depends on `u` at one of them; 0 if none up to
    `_MAX_ORDER` (not solved)."""
    zero = jnp.zeros(problem.nu)
    for j in range(1, _MAX_ORDER + 1):
        @jax.jit
        def sensitivity(x, j=j):
            return jax.jacfwd(lambda u: lie_derivative(problem, constraints, i, j, x,
                                                       args, u))(zero)
        if float(np.max(np.abs(np.asarray(jax.vmap(sensitivity)(xs))))) > _ENTERS:
            return j
    return 0


class BoundaryShift(eqx.Module):
    """The costate shift of a boundary arc of `g_i` (order `k`): with
    `a = dg_i^(k-1)/dx`, `H_b(x, p) = min_s H(x, p - s a)`, the minimiser `s` by
    Newton's method on the scalar `s` from 0 (module docstring); `H` the interior
    (unconstrained) Hamiltonian."""

    interior: Hamiltonian
    problem: object
    constraints: object
    component: int = eqx.field(static=True)
    order: int = eqx.field(static=True)
    newton: int = eqx.field(static=True)

    def shifted(self, z, args):
        """`(z with p - s a, s)`."""
        n = self.problem.nq + self.problem.ny
        x, p = z[:n], z[n:]
        a = jax.grad(lambda x_: lie_derivative(self.problem, self.constraints,
                                               self.component, self.order - 1, x_,
                                               args))(x)

        def psi(s):
            return self.interior(jnp.concatenate([x, p - s * a]), args)

        def slope(s):
            return jax.jvp(psi, (s,), (jnp.ones(()),))[1]

        s = jnp.zeros(())
        for _ in range(self.newton):
            d1, d2 = jax.jvp(slope, (s,), (jnp.ones(()),))
            s = s - d1 / d2
        return jnp.concatenate([x, p - s * a]), s


class BoundaryHamiltonianFn(eqx.Module):
    """`H_b(q, y, pq, py) = min_s H(q, y, p - s a)` (module docstring)."""

    shift: BoundaryShift

    def __call__(self, q, y, pq, py, args):
        z, _ = self.shift.shifted(jnp.concatenate([q, y, pq, py]), args)
        return self.shift.interior(z, args)


class BoundaryControls(eqx.Module):
    """The controls on a boundary arc, `u*(x, p - s a)`: the unconstrained maximiser
    at the shifted costate, which satisfies `g^(k)(x, u) = 0`; `multiplier`, `eta`."""

    shift: BoundaryShift

    def __call__(self, q, y, pq, py, args):
        z, _ = self.shift.shifted(jnp.concatenate([q, y, pq, py]), args)
        return self.shift.interior.optimal_controls(z, args)

    def multiplier(self, q, y, pq, py, args):
        """`eta`, the multiplier of `g_i^(k) = 0` on the arc in Hartl, Sethi and
        Vickson's sign (their section 5: `dP/du + eta dg^(k)/du = 0`, `eta >= 0`
        and non-increasing on an arc of order one): `-s`."""
        return -self.shift.shifted(jnp.concatenate([q, y, pq, py]), args)[1]


def boundary_hamiltonian(problem, constraints, interior: Hamiltonian, i: int,
                         k: int) -> Hamiltonian:
    """The Hamiltonian `H_b` of a boundary arc of `g_i`, order `k`, as a
    `tdstar.Hamiltonian` whose `optimal_controls` are the arc's controls. (`H` is
    quadratic in the costate for a quadratic cost: one Newton step is exact.)"""
    shift = BoundaryShift(interior, problem, constraints, i, k,
                          1 if problem.quadratic else 8)
    return Hamiltonian(BoundaryHamiltonianFn(shift), nq=problem.nq, ny=problem.ny,
                       optimal_controls_fn=BoundaryControls(shift))


def seed_structure(weights, tm, g, g_scale, active, significant, touch_run):
    """The events read off the seed's midpoint multipliers `weights = h mu / g`
    (shape `(N, m)`), at the midpoint times `tm`, with `g` there: a tuple of
    `(kind, component, times, mass)`, `kind` `"touch"` (one time) or `"arc"` (entry
    and exit), sorted by time.

    Only the `active` components (a boolean per component) are read. For them, a
    run of midpoints whose multiplier is above `significant` of the component's
    largest is a touch if at most `touch_run` long
    (at their weighted mean time, the mass with one neighbour each side), part of a
    boundary arc otherwise; consecutive runs between which `g_i` stays below
    `_ARC_GAP g_scale_i` are one boundary arc (the entry and exit atoms of an arc of
    order two), from the first run's time to the last's.
    """
    w = np.nan_to_num(weights, nan=0.0)
    events = []
    for i in range(w.shape[1]):
        top = np.max(w[:, i])
        if not top > 0 or not active[i]:
            continue
        big = w[:, i] > significant * top
        edges = np.diff(np.r_[0, big.astype(int), 0])
        runs = list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]))
        groups = []
        for a, b in runs:
            if groups and np.max(g[groups[-1][-1][1]:a, i]) < _ARC_GAP * g_scale[i]:
                groups[-1].append((a, b))
            else:
                groups.append([(a, b)])

        def at(a, b):
            return float(np.sum(w[a:b, i] * tm[a:b]) / np.sum(w[a:b, i]))

        for group in groups:
            (a, b), (c, d) = group[0], group[-1]
            if len(group) == 1 and b - a <= touch_run:
                lo, hi = max(a - 1, 0), min(b + 1, w.shape[0])
                events.append(("touch", i, (at(a, b),), float(w[lo:hi, i].sum())))
                continue
            entry = at(a, b) if b - a <= touch_run else float(tm[a])
            exit_ = at(c, d) if d - c <= touch_run else float(tm[d - 1])
            events.append(("arc", i, (entry, exit_), float(w[a:d, i].sum())))
    events.sort(key=lambda e: e[2][0])
    return tuple(events)


class JunctionUnknowns(eqx.Module):
    """The unknowns of a shooting cut at junction times (touches, entries, exits):
    the start's, the states at the other nodes (each of the `junction_count + 1`
    arcs cut into `segments` equal segments), the junction times, then the jumps.
    Shared by the touch-point shooting (`constrained.py`) and `Junctions`; a
    subclass has the fields `bvp` and `segments`."""

    @property
    @abc.abstractmethod
    def junction_count(self) -> int:
        """How many junction times are unknowns."""

    @property
    def nodes_count(self) -> int:
        return (self.junction_count + 1) * self.segments

    def unpack(self, x):
        """`(nodes, junction times, jumps)` of the unknowns `x`."""
        n, m, M = self.bvp.n, self.nodes_count, self.junction_count
        first = embed_start(self.bvp, x[:n])
        rest = x[n:n + 2 * n * (m - 1)].reshape(m - 1, 2 * n)
        tail = x[n + 2 * n * (m - 1):]
        return jnp.concatenate([first[None], rest]), tail[:M], tail[M:]

    def pack(self, nodes, taus, jumps):
        return jnp.concatenate([start_unknowns(self.bvp, nodes[0]),
                                nodes[1:].reshape(-1), taus, jumps])

    def times(self, taus):
        """The node times, shape `(junction_count + 1, segments + 1)`: each arc
        cut into equal segments."""
        ends = jnp.concatenate([self.bvp.t0[None], taus, self.bvp.t1[None]])
        s = jnp.linspace(0.0, 1.0, self.segments + 1)
        return ends[:-1, None] + s[None, :] * (ends[1:] - ends[:-1])[:, None]


class Junctions(JunctionUnknowns):
    """The multi-point shooting residual of an extremal with touch points and
    boundary arcs (module docstring), for a static pattern `events` of
    `(kind, component, order)` (`order` 0 for a touch) whose junctions come in the
    order `points`, `(what, event)` with `what` `"touch"`, `"entry"` or `"exit"` (a
    touch of one component may fall inside another's boundary arc: the arcs about it
    are then boundary arcs). Each arc is cut into `segments` equal segments; the
    unknowns are the start's, the states at the other nodes, the junction times in
    the order of `points`, then the jumps (one `nu` per touch, `k` multipliers `pi`
    per entry) in the order of `events`."""

    bvp: BVP  # of the unconstrained problem
    problem: object  # the unconstrained problem (its pre-Hamiltonian)
    constraints: object
    boundary: tuple[Hamiltonian, ...]  # one per arc event, in the order of events
    events: tuple = eqx.field(static=True)
    points: tuple = eqx.field(static=True)
    segments: int = eqx.field(static=True)
    integrator: AbstractFixedStep = eqx.field(static=True)
    steps: int = eqx.field(static=True)

    @property
    def breakpoints(self) -> tuple:
        return self.points

    @property
    def arc_hamiltonians(self) -> tuple:
        """The index into `boundary` of each arc's Hamiltonian, or -1 (interior)."""
        index = {}
        for e, (kind, _, _) in enumerate(self.events):
            if kind == "arc":
                index[e] = len(index)
        out, open_ = [-1], -1
        for what, e in self.points:
            if what == "entry":
                open_ = index[e]
            elif what == "exit":
                open_ = -1
            out.append(open_)
        return tuple(out)

    @property
    def jump_sizes(self) -> tuple:
        return tuple(1 if kind == "touch" else order
                     for kind, _, order in self.events)

    @property
    def junction_count(self) -> int:
        return len(self.breakpoints)

    def hamiltonian_of(self, arc: int) -> Hamiltonian:
        b = self.arc_hamiltonians[arc]
        return self.bvp.hamiltonian if b < 0 else self.boundary[b]

    def flows(self, x, args, integrand=False):
        """Every segment flowed by its arc's Hamiltonian: `(nodes, taus, jumps, ends,
        result, cost)`, `result` the first failing segment's code."""
        nodes, taus, jumps = self.unpack(x)
        S, T = self.segments, self.times(taus)
        t0s, t1s = T[:, :-1].reshape(-1), T[:, 1:].reshape(-1)
        ends, result, cost = jnp.zeros_like(nodes), RESULTS.successful, 0.0
        # The interior arcs in one call, each boundary arc in its own.
        groups = {}
        for a, b in enumerate(self.arc_hamiltonians):
            groups.setdefault(b, []).append(a)
        for b, arcs in groups.items():
            ham = self.bvp.hamiltonian if b < 0 else self.boundary[b]
            idx = np.concatenate([np.arange(a * S, (a + 1) * S) for a in arcs])
            lag = (lambda t, z, ham=ham: ham.lagrangian(z, args)) if integrand else None
            z1, res, quad = self.integrator.segments(ham, nodes[idx], t0s[idx],
                                                     t1s[idx], args, self.steps, lag)
            ends = ends.at[idx].set(z1)
            cost = cost + jnp.sum(quad)
            result = RESULTS.where(result == RESULTS.successful,
                                   first_failure_among(res), result)
        return nodes, taus, jumps, ends, result, cost

    def _g(self, i, j, z, args, u=None):
        return lie_derivative(self.problem, self.constraints, i, j, z[:self.bvp.n],
                              args, u)

    def _state_gradient(self, i, j, z, args):
        n = self.bvp.n
        return jax.grad(lambda s: self._g(i, j, jnp.concatenate([s, z[n:]]), args))(
            z[:n])

    def _continuation(self, i, k, z, args):
        """`g_i^(k)(x, u*(z))`: the arc's equation at the unconstrained maximiser."""
        u = self.bvp.hamiltonian.optimal_controls(z, args)
        return self._g(i, k, z, args, u)

    def residual_of_flows(self, nodes, taus, jumps, ends, args):
        S, n = self.segments, self.bvp.n
        offsets = np.cumsum((0,) + self.jump_sizes)
        parts = []
        points = self.breakpoints
        for a in range(len(points) + 1):
            s = a * S
            parts.append((ends[s:s + S - 1] - nodes[s + 1:s + S]).reshape(-1))
            if a == len(points):
                parts.append(end_residual(self.bvp, ends[s + S - 1], args))
                continue
            what, e = points[a]
            _, i, k = self.events[e]
            before, after = ends[s + S - 1], nodes[s + S]
            pi = jumps[offsets[e]:offsets[e + 1]]
            if what == "touch":
                grad = self._state_gradient(i, 0, before, args)
                parts.append(after - before.at[n:].add(-pi[0] * grad))
                ham = self.hamiltonian_of(a)  # the arc it lies on
                value, rate = jax.jvp(lambda z: self._g(i, 0, z, args), (before,),
                                      (ham.vector_field(0.0, before, args),))
                parts.append(jnp.stack([value, rate]))
            elif what == "entry":
                jump = sum(pi[j] * self._state_gradient(i, j, before, args)
                           for j in range(k))
                parts.append(after - before.at[n:].add(-jump))
                parts.append(jnp.stack([self._g(i, j, before, args)
                                        for j in range(k)]
                                       + [self._continuation(i, k, before, args)]))
            else:
                parts.append(after - before)
                parts.append(self._continuation(i, k, after, args)[None])
        return jnp.concatenate(parts)

    def residual(self, x, args):
        nodes, taus, jumps, ends, _, _ = self.flows(x, args)
        return self.residual_of_flows(nodes, taus, jumps, ends, args)


def jump_guess(shooting: Junctions, z_nodes, taus, masses, seed_states, args):
    """The jumps' first guess: a touch's `nu` the seed's multiplier mass; an entry's
    `pi` by least squares from the seed's costate across the entry,
    `p(t_in+) - p(t_in-) = -sum_j pi_j dg^(j)/dx`, the costates on either side the
    node guesses' (each arc's own)."""
    S, n = shooting.segments, shooting.bvp.n
    out = []
    for e, (kind, i, k) in enumerate(shooting.events):
        if kind == "touch":
            out.append(np.array([masses[e]]))
            continue
        arc = shooting.points.index(("entry", e))  # the arc before the entry
        before = seed_states(taus[arc], arc)  # the interior side's state at t_in
        after = np.asarray(z_nodes[(arc + 1) * S])
        A = np.stack([np.asarray(shooting._state_gradient(
            i, j, jnp.asarray(before), args)) for j in range(k)], axis=1)
        dp = after[n:] - before[n:]
        pi, *_ = np.linalg.lstsq(A, -dp, rcond=None)
        out.append(pi)
    return np.concatenate(out) if out else np.zeros(0)
