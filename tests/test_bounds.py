"""Bounded controls (issue 13, item 2): exact saturation and the barrier homotopy.

The test problem is the double integrator `x' = v`, `v' = u` (a `NonholonomicSystem`
with `nq = ny = 1`, unit metric and frame, so that the force control is `u = v'`),
from rest at 0 to rest at 1 in time 1, cost `int u^2 / 2 dt`, with `|u| <= 5`. The
unconstrained optimum `u = 6 - 12 t` exceeds the bound, so the bound is active at both
ends.

Closed form (derived here): by Pontryagin, `u` is the unconstrained maximiser `-p_v`
clipped, and `p_v` is affine in `t`; by the symmetry `t -> 1 - t, u -> -u` of the
problem, `u = clip(b (1/2 - t), -U, U)` with `U = 5`, linear on
`|t - 1/2| <= tau = U / b`. Then `v(1) = 0` for every `b`, and with `s = t - 1/2`,
`x(1) = int (1 - t) u dt = -int s u ds = 2 b tau^3 / 3 + U (1/4 - tau^2)
= U / 4 - U tau^2 / 3`, so `x(1) = 1` gives `tau^2 = 3 (U / 4 - 1) / U` (0.15), and the
cost is `int u^2 / 2 dt = b^2 tau^3 / 3 + (1/2 - tau) U^2 = U^2 (1/2 - 2 tau / 3)`
(6.0450277563...).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tdstar


U_MAX = 5.0


def _u_closed(b, t):
    return np.clip(b * (0.5 - np.asarray(t)), -U_MAX, U_MAX)


@pytest.fixture(scope="module")
def closed_form():
    tau = np.sqrt(3 * (U_MAX / 4 - 1) / U_MAX)
    return U_MAX / tau, U_MAX**2 * (0.5 - 2 * tau / 3)


def _system():
    return tdstar.NonholonomicSystem(
        lambda q, args: jnp.eye(1), lambda q, args: jnp.eye(1), nq=1, ny=1
    )


def _effort(q, y, u, args):
    return 0.5 * jnp.sum(u**2)


ENDS = (tdstar.Fixed([0.0], [0.0]), tdstar.Fixed([1.0], [0.0]))


@pytest.fixture(scope="module")
def clipped():
    problem = tdstar.OptimalControlProblem(
        _system(), _effort, quadratic=True, bounds=(-U_MAX, U_MAX)
    )
    bvp = tdstar.BVP(problem, 0.0, 1.0, *ENDS)
    # GL3, named: the errors below were measured with it (the default Tsit5 on 128
    # steps has its control error at the kinks 7.5e-7).
    return problem, tdstar.solve(bvp, guess="linear", steps=128,
                                 integrator=tdstar.GaussLegendre(3))


def test_saturation_closed_form(clipped, closed_form):
    # The kinks of u (where the bound becomes active) fall inside steps, where the
    # integrator's order drops: measured with 8 segments of 32, 64, 128 steps, cost
    # errors 7.3e-9, 8.7e-10, 2.5e-10 and control errors 1.6e-6, 2.7e-6, 9.4e-8
    # (not monotone: it depends on where in a step the kink falls). The exact
    # junctions are `tdstar.multi_arc`'s.
    _, sol = clipped
    b, cost = closed_form
    assert abs(float(sol.cost) - cost) < 1e-9
    ts = np.linspace(0.0, 1.0, 101)
    u = np.asarray(sol.controls(ts))[:, 0]
    assert np.max(np.abs(u - _u_closed(b, ts))) < 3e-7
    # The bound is active on [0, t_a] and [1 - t_a, 1], t_a = 1/2 - 5/b ~ 0.113.
    assert np.all(np.abs(u) <= U_MAX)
    assert np.sum(np.abs(u) == U_MAX) >= 2 * int(100 * (0.5 - U_MAX / b))


def test_saturation_from_nothing(clipped, closed_form):
    # With no guess, `solve` seeds itself with `tdstar.direct` on the unbounded
    # problem (whose optimum u = 6 - 12 t violates the bound), then solves the
    # bounded one: the same closed form. (This path once raised from `eqx.tree_at`,
    # which cannot replace the static `saturation` field.)
    problem, _ = clipped
    sol = tdstar.solve(tdstar.BVP(problem, 0.0, 1.0, *ENDS), steps=128)
    assert bool(sol.converged)
    assert abs(float(sol.cost) - closed_form[1]) < 1e-9


def test_saturation_maximum_principle(clipped):
    # At 100 points of the path, the control maximises the pre-Hamiltonian
    # h(u) = pq.qdot + py.ydot(u) - C(u) = px v + pv u - u^2 / 2 over the box,
    # checked against 2001 samples of the box; and the switching function has the
    # sign of the active bound (zero inside).
    problem, sol = clipped
    ts = np.linspace(0.0, 1.0, 100)
    q, y, pq, py = (np.asarray(a)[:, 0] for a in sol.evaluate(ts))
    u = np.asarray(sol.controls(ts))[:, 0]
    samples = np.linspace(-U_MAX, U_MAX, 2001)

    def h(u_):
        return pq[:, None] * y[:, None] + py[:, None] * u_ - 0.5 * u_**2

    best = np.max(h(samples[None, :]), axis=1)
    assert np.all(h(u[:, None])[:, 0] >= best - 1e-12)
    sigma = np.asarray(sol.switching(ts))[:, 0]
    at_max, at_min = u == U_MAX, u == -U_MAX
    assert np.all(sigma[at_max] > 0) and np.all(sigma[at_min] < 0)
    assert np.all(sigma[~(at_max | at_min)] == 0)


@pytest.mark.parametrize("quadratic", [False, True])
def test_barrier_maximiser_by_newton(quadratic):
    # The barrier route for a cost with a quadratic part: the maximiser of
    # w u - u^2 / 2 - eps b(u), b(u) = -log(1 - u^2) on [-1, 1], by the library's
    # damped Newton with implicit derivatives (also when the cost is declared
    # quadratic). Checked against scipy's brentq on the optimality condition
    # w - u - 2 eps u / (1 - u^2) = 0; H is the maximised function at that root, and
    # no larger than it at 20001 samples of the box; H's gradient (the vector field)
    # against central differences.
    from scipy.optimize import brentq

    problem = tdstar.OptimalControlProblem(_system(), _effort, bounds=(-1.0, 1.0),
                                           quadratic=quadratic, saturation="barrier")
    h = problem.hamiltonian()
    eps = 0.01
    args = {"epsilon": eps}
    value = eqx.filter_jit(h)
    grad = eqx.filter_jit(lambda z, a: jax.grad(h)(z, a))
    controls = eqx.filter_jit(h.optimal_controls)  # (op by op: 6 compiles of its loop)
    samples = np.linspace(-1, 1, 20003)[1:-1]
    for w in (-30.0, -0.7, 0.0, 0.4, 3.0, 200.0):
        z = jnp.array([0.3, 0.2, 0.5, w])  # (x, v, px, pv): here w = pv
        u = float(controls(z, args)[0])
        root = brentq(lambda u_: w - u_ - 2 * eps * u_ / (1 - u_**2),
                      -1 + 1e-15, 1 - 1e-15, xtol=1e-15)
        assert abs(u - root) < 1e-12
        def pre(u_):  # px v + pv u - C(u) - eps b(u)
            return 0.5 * 0.2 + w * u_ - 0.5 * u_**2 + eps * np.log(1 - u_**2)

        H = float(value(z, args))
        assert abs(H - pre(root)) < 1e-12 * (1 + abs(H))
        assert H >= np.max(pre(samples)) - 1e-12
        fd = [(float(value(z + d, args)) - float(value(z - d, args))) / 2e-6
              for d in 1e-6 * np.eye(4)]
        assert np.max(np.abs(np.asarray(grad(z, args)) - fd)) < 1e-7 * (1 + abs(w))


@pytest.mark.parametrize("route", ["newton", "closed form", "clip"])
def test_field_and_its_jacobian_at_the_maximiser(route):
    # The maximised Hamiltonian's derivative holds u at the maximiser (the envelope
    # theorem, `_nonholonomic._maximum`); its second derivatives must still see the
    # maximiser move (d ydot / d pv = du/dpv, not 0). Both against central
    # differences (steps 1e-6: errors ~1e-9 here), with costs that depend on q and y
    # so that the held-u derivative in them is exercised too: the barrier by Newton
    # (C = (1 + q^2) u^2 / 2 + y u), its closed form for an affine cost
    # (C = 1 + q u / 2), clipping (C = (1 + q^2) u^2 / 2 + y u, bound active at the
    # largest pv).
    costs = {
        "newton": lambda q, y, u, a: 0.5 * (1 + q[0]**2) * u[0]**2 + y[0] * u[0],
        "closed form": lambda q, y, u, a: 1.0 + 0.5 * q[0] * u[0],
        "clip": lambda q, y, u, a: 0.5 * (1 + q[0]**2) * u[0]**2 + y[0] * u[0],
    }
    problem = tdstar.OptimalControlProblem(
        _system(), costs[route], quadratic=route != "newton", bounds=(-1.0, 1.0),
        saturation="clip" if route == "clip" else "barrier")
    h = problem.hamiltonian()
    args = {"epsilon": 0.1}
    value = eqx.filter_jit(h)
    field = eqx.filter_jit(lambda z, a: h.vector_field(0.0, z, a))
    jac = eqx.filter_jit(lambda z, a: jax.jacfwd(h.vector_field, argnums=1)(0.0, z, a))
    d = 1e-6 * np.eye(4)
    for pv in (-3.0, -0.4, 0.2, 0.9, 5.0):
        z = jnp.array([0.7, -0.3, 0.5, pv])
        dH = np.array([float(value(z + e, args)) - float(value(z - e, args))
                       for e in d]) / 2e-6
        expected = np.concatenate([dH[2:], -dH[:2]])  # (dH/dp, -dH/dq)
        assert np.max(np.abs(np.asarray(field(z, args)) - expected)) < 1e-7
        fd = np.stack([np.asarray(field(z + e, args)) - np.asarray(field(z - e, args))
                       for e in d], axis=1) / 2e-6
        J = np.asarray(jac(z, args))
        assert np.max(np.abs(J - fd)) < 1e-6, (pv, J, fd)
        assert abs(J[1, 3]) > 1e-3 or route == "clip" and abs(pv) > 1


def test_affine_cost_closed_forms():
    # A cost without u (minimum time, C = 1): clipping gives bang-bang u = U sign(w);
    # the barrier its closed form, which solves w - 2 eps u / (1 - u^2) = 0 (U = 1).
    one = lambda q, y, u, args: jnp.ones(())  # noqa: E731
    ws = jnp.array([-2.0, -1e-3, 1e-3, 0.5, 40.0])
    zs = jnp.stack([jnp.array([0.1, 0.2, 0.3, w]) for w in ws])
    bang = tdstar.OptimalControlProblem(_system(), one, quadratic=True,
                                        bounds=(-1.0, 1.0)).hamiltonian()
    u = jax.vmap(lambda z: bang.optimal_controls(z, None))(zs)[:, 0]
    assert np.array_equal(np.asarray(u), np.sign(np.asarray(ws)))
    barrier = tdstar.OptimalControlProblem(_system(), one, quadratic=True,
                                           bounds=(-1.0, 1.0),
                                           saturation="barrier").hamiltonian()
    for eps in (1.0, 1e-3, 1e-8):
        u = np.asarray(jax.vmap(
            lambda z: barrier.optimal_controls(z, {"epsilon": eps}))(zs))[:, 0]
        w = np.asarray(ws)
        assert np.all(np.abs(u) < 1)
        gap = np.abs(w * (1 - u**2) - 2 * eps * u)
        assert np.max(gap) < 1e-15 * (1 + np.abs(w)).max()
    with pytest.raises(ValueError, match="finite `bounds`"):
        tdstar.OptimalControlProblem(_system(), one, quadratic=True,
                                     bounds=(-1.0, np.inf)).hamiltonian()(zs[0], None)


def test_bad_bounds():
    system = _system()
    with pytest.raises(ValueError, match="`bounds` must have u_min < u_max.*control 0"):
        tdstar.OptimalControlProblem(system, _effort, quadratic=True,
                                     bounds=(1.0, -1.0))
    with pytest.raises(ValueError, match="u_min < u_max"):
        tdstar.OptimalControlProblem(system, _effort, bounds=(1.0, 1.0))
    # Equal bounds for the clip route too (issue 33, item 11: accepted before, and
    # the solve failed with a singular Jacobian and advice about a guess at rest).
    with pytest.raises(ValueError, match="u_min = u_max is fixed.*u_min = 0.5"):
        tdstar.OptimalControlProblem(system, _effort, quadratic=True,
                                     bounds=(0.5, 0.5))
    with pytest.raises(ValueError, match=r"shape \(1,\)"):
        tdstar.OptimalControlProblem(system, _effort, quadratic=True,
                                     bounds=(jnp.zeros(2), jnp.ones(2)))
    with pytest.raises(ValueError, match="pair"):
        tdstar.OptimalControlProblem(system, _effort, bounds=1.0)
    with pytest.raises(ValueError, match="NaN"):
        tdstar.OptimalControlProblem(system, _effort, bounds=(np.nan, 1.0))
    with pytest.raises(ValueError, match="quadratic=True"):
        tdstar.OptimalControlProblem(system, _effort, bounds=(-1.0, 1.0),
                                     saturation="clip")
    with pytest.raises(ValueError, match="'clip' or 'barrier'"):
        tdstar.OptimalControlProblem(system, _effort, bounds=(-1.0, 1.0),
                                     saturation="smooth")
    with pytest.raises(ValueError, match="without `bounds`"):
        tdstar.OptimalControlProblem(system, _effort, saturation="barrier")
    # (tdstar.direct takes bounds as interior-point subproblems now: tested in
    # tests/test_constraints.py against CasADi.)


def test_trace_time_errors():
    # The barrier needs its weight in args; clipping needs a separable cost.
    barrier = tdstar.OptimalControlProblem(_system(), _effort, bounds=(-1.0, 1.0))
    h = barrier.hamiltonian()
    z = jnp.array([0.0, 0.0, 0.1, 0.2])
    with pytest.raises(ValueError, match="epsilon"):
        h(z, None)
    # A weight <= 0 is no barrier: refused where it is concrete (it converged to a
    # meaningless cost), NaN where it is traced (a sweep in epsilon).
    for bad in (0.0, -0.1, np.nan):
        with pytest.raises(ValueError, match="must be positive"):
            h(z, {"epsilon": bad})
    assert np.isnan(float(eqx.filter_jit(h)(z, {"epsilon": -0.1})))
    bvp = tdstar.BVP(barrier, 0.0, 1.0, *ENDS)
    with pytest.raises(ValueError, match="must be positive"):
        tdstar.solve(bvp, {"epsilon": 0.0}, guess="linear")
    # With it, H at (x, v, p_x, p_v) = (0, 0, 0.1, 0.2) is max over |u| < 1 of
    # 0.2 u - u^2 / 2 + 0.1 log(1 - u^2) (p_x v = 0; the box's barrier is
    # -log(1 - u^2)): stationary where (0.2 - u)(1 - u^2) = 0.2 u, the cubic
    # u^3 - 0.2 u^2 - 1.2 u + 0.2 = 0, whose one root inside the box is the maximiser.
    roots = np.roots([1.0, -0.2, -1.2, 0.2]).real
    u = roots[np.abs(roots) < 1].item()
    np.testing.assert_allclose(float(h(z, {"epsilon": 0.1})),
                               0.2 * u - u**2 / 2 + 0.1 * np.log(1 - u**2),
                               rtol=0, atol=1e-15)

    plane = tdstar.NonholonomicSystem(
        lambda q, args: jnp.eye(2), lambda q, args: jnp.eye(2), nq=2, ny=2
    )
    coupled = tdstar.OptimalControlProblem(
        plane, lambda q, y, u, args: 0.5 * (u[0] ** 2 + u[0] * u[1] + u[1] ** 2),
        quadratic=True, bounds=(-1.0, 1.0),
    )
    with pytest.raises(ValueError, match="diagonal"):
        coupled.hamiltonian()(jnp.zeros(8) + 0.3, None)


def test_minimum_time_homotopy_and_multi_arc():
    # Minimum time for the double integrator from rest at 0 to rest at d with
    # |u| <= 1: T = 2 sqrt(d), bang-bang with one switch at T/2 (u = 1 then -1;
    # closed form: each half covers d/2 = (T/2)^2 / 2). Cost C = 1 (declared
    # quadratic: no u at all), the barrier weight epsilon through args, free T.
    d = 2.0
    T = 2 * np.sqrt(d)
    one = lambda q, y, u, args: jnp.ones(())  # noqa: E731
    problem = tdstar.OptimalControlProblem(_system(), one, quadratic=True,
                                           bounds=(-1.0, 1.0), saturation="barrier")
    bvp = tdstar.BVP(problem, 0.0, tdstar.FreeTime(3.5),
                     tdstar.Fixed([0.0], [0.0]), tdstar.Fixed([d], [0.0]))

    def path(t):  # a smooth rest-to-rest path over the guessed horizon, no costates
        s = t / 3.5
        return jnp.array([d * (3 * s**2 - 2 * s**3)]), jnp.array(
            [d * (6 * s - 6 * s**2) / 3.5])

    # The homotopy from the path itself: at epsilon = 100 the barrier outweighs the
    # cost of time, the controls stay well inside the box, and the sweep's first
    # Newton solve converges from the path without costates (at epsilon = 1 it does
    # not); then down in half-decades to 1e-6.
    # GL3 (order 6), named: on 16 steps its error in T stays below the O(epsilon)
    # gap down to 1e-6; the default Tsit5 (order 5) on 16 steps does not (the
    # rate below measured 24 at epsilon = 1e-6).
    eps = jnp.geomspace(100.0, 1e-6, 17)
    sweep = tdstar.sweep(bvp, {"epsilon": eps}, guess=path, steps=16,
                         integrator=tdstar.GaussLegendre(3))
    assert bool(jnp.all(sweep.converged))
    gap = np.asarray(sweep.t1) - T
    # T(epsilon) decreases to T at rate O(epsilon) (measured with d = 1:
    # (T(eps) - T) / eps = 1.98 at eps = 1e-3, 2.00 at 1e-7).
    assert np.all(np.diff(gap) < 0) and np.all(gap > 0)
    rate = gap[8:] / np.asarray(eps[8:])  # epsilon <= 1e-2
    assert np.all((rate > 1) & (rate < 4)), rate

    last = sweep[-1]
    structure, _ = tdstar.structure_of(problem, last)
    assert structure == ((1,), (-1,))
    # Structures multi_arc cannot take, refused before anything is compiled.
    with pytest.raises(ValueError, match="singular arc"):
        tdstar.multi_arc(bvp, last, structure=((1,), (0,)))
    with pytest.raises(ValueError, match="3 arcs but the guess shows 2"):
        tdstar.multi_arc(bvp, last, structure=((1,), (-1,), (1,)))
    with pytest.raises(ValueError, match="must have 1 entries"):
        tdstar.multi_arc(bvp, last, structure=((1, 1), (-1, 1)))
    with pytest.raises(ValueError, match="with `bounds`"):
        tdstar.multi_arc(tdstar.BVP(tdstar.OptimalControlProblem(
            _system(), _effort, quadratic=True), 0.0, 1.0, *ENDS), last)
    arcs = tdstar.multi_arc(bvp, last)
    assert abs(float(arcs.t1) - T) < 1e-10
    assert abs(float(arcs.switching_times[0]) - T / 2) < 1e-10
    assert abs(float(arcs.cost) - T) < 1e-10
    u = np.asarray(arcs.controls(jnp.array([0.1, T / 2 - 1e-6, T / 2 + 1e-6, T])))
    assert np.array_equal(u[:, 0], [1.0, 1.0, -1.0, -1.0])
