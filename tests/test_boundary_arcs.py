"""Boundary arcs of state constraints in `tdstar.solve_constrained` (issue 35, goal 3):
closed forms on the double integrator, and the sleigh against CasADi.

The double integrator `x' = v`, `v' = u`, cost `int u^2 / 2 dt` on [0, 1] (tdstar's
`H = p_x v + p_v u - u^2 / 2`, so `u = p_v`, `p_v' = -p_x`, `p_x` constant off the
arcs), two constraints of the classical kind, derived here:

**Order two, `x <= l`** (Bryson, Denham and Dreyfus 1963; Bryson and Ho 1975,
section 3.11), from `x = 0, v = 1` to `x = 0, v = -1`. The unconstrained optimum is
`x = t - t^2` (cost 2, top 1/4 at 1/2). For `l <= 1/6` a boundary arc `x = l` on
`[3l, 1 - 3l]` (`u = 0` there): on the first arc the cubic with `x(0) = 0`,
`v(0) = 1`, `x(3l) = l`, `v(3l) = 0`, `u(3l) = 0` is `x = l (1 - (1 - t/(3l))^3)`,
`u = -(2/(3l)) (1 - t/(3l))`, cost `(1/2)(4/(9l^2))(3l/3) = 2/(9l)`; twice that,
`4/(9l)`. Its costates: `p_x = -u' = -2/(9l^2)` on the first arc, `+2/(9l^2)` on the
last and on the boundary arc (continuous at the exit), `p_v = u`, so that on the arc
`p_v = (2/(9l^2)) (1 - 3l - t)` (zero at the exit). The entry's jump
`p(t_in+) = p(t_in-) - pi_0 dg/dx - pi_1 dg'/dx` with `g = l - x`, `g' = -v`:
`pi_0 = 4/(9l^2)`, `pi_1 = p_v(3l+) - 0 = 2 (1 - 6l)/(9l^2)`; the multiplier of
`g'' = -u = 0` in Hartl, Sethi and Vickson's sign (`dP/du + eta dg''/du = 0`)
`eta = p_v`. For `1/6 <= l <= 1/4` one touch point at 1/2: the cubic with
`x(1/2) = l`, `v(1/2) = 0` has `u(0) = 24l - 8`, `u(1/2) = 4 - 24l`, cost
`(u0^2 + u0 u1 + u1^2) / 6` (2.24 at l = 0.2; 8/3 = 4/(9l) at l = 1/6, where the two
meet).

**Order one, `v <= w`** (`w < 3/2`), from rest at 0 to rest at 1: a boundary arc
`v = w` on `[t1, 1 - t1]`, on the first arc `v = w (1 - (1 - t/t1)^2)` (`u`
continuous, zero at the entry), `x(t1) = 2 w t1 / 3`, so that
`2 (2 w t1 / 3) + w (1 - 2 t1) = 1`, `t1 = 3 (w - 1) / (2 w)`; `u = (2w/t1)(1 - t/t1)`,
cost `4 w^2 / (3 t1)` (7.68 at `w = 1.2`, `t1 = 1/4`; 6 at `w = 3/2`). `p_x = 2w/t1^2`
everywhere, `p_v = p_x (1 - t1 - t)` on the arc, so that the entry's jump on
`dg/dv = -1` is `pi = p_x (1 - 2 t1)` and `eta = p_v >= 0`, decreasing.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import double_integrator_system as _double_integrator, effort as _effort

import tdstar


def _wall_and_speed(q, y, args):
    """Both constraints of the module docstring, `x <= l` (component 0) and `v <= w`
    (component 1), in one problem, so that the wall's solves and the speed's share
    the seed's compiled programs (the ends are data): each test sets the other's
    bound to FAR, where it is inactive (the optima here keep |x| <= 1, |v| <= 3/2)."""
    return jnp.stack([args["l"] - q[0], args["w"] - y[0]])


FAR = 10.0
TS = np.linspace(0.0, 1.0, 4001)


@pytest.fixture(scope="module")
def problem():
    return tdstar.OptimalControlProblem(_double_integrator(), _effort,
                                        quadratic=True, constraints=_wall_and_speed)


@pytest.fixture(scope="module")
def wall(problem):
    return tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed([0.0], [1.0]),
                      tdstar.Fixed([0.0], [-1.0]))


@pytest.fixture(scope="module")
def speed(problem):
    return tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed([0.0], [0.0]),
                      tdstar.Fixed([1.0], [0.0]))


@pytest.fixture(scope="module")
def speed_solution(speed):
    """`solve_constrained` on the speed limit at `w`, each `w` solved once."""
    solved = {}

    def solve(w):
        if w not in solved:
            solved[w] = tdstar.solve_constrained(speed, {"l": FAR, "w": w})
        return solved[w]

    return solve


def _worst_violation(sol, g):
    z = np.asarray(sol.states(jnp.asarray(TS)))
    return max(0.0, -float(np.min(g(z))))


# The second value of l reuses the first's compiled programs (l is in `args`).
@pytest.mark.parametrize("l", [0.1, 0.125])
def test_order_two_boundary_arc_closed_form(wall, l):
    # Before: RESULTS.state_constraint_unsolved... at l = 0.1 the seed's multiplier
    # sits at the entry and the exit only (g ~ 2e-4 between), and the touch-point
    # solve was tried on two touches.
    sol = tdstar.solve_constrained(wall, {"l": l, "w": FAR})
    assert bool(sol.converged)
    assert sol.orders == (2,) and sol.arc_components == (0,)
    assert sol.touch_times.shape == (0,)
    # The polynomial arcs are integrated exactly by GL3: round-off (measured 0 and
    # 2e-16 relative in cost, 1e-16 in the times).
    assert abs(float(sol.cost) - 4 / (9 * l)) < 1e-12 * 4 / (9 * l)
    assert abs(float(sol.entry_times[0]) - 3 * l) < 1e-11
    assert abs(float(sol.exit_times[0]) - (1 - 3 * l)) < 1e-11
    pi = np.asarray(sol.entry_multipliers[0])
    expected = np.array([4 / (9 * l**2), 2 * (1 - 6 * l) / (9 * l**2)])
    assert np.max(np.abs(pi - expected)) < 1e-9 * expected[0]
    # The path never crosses the wall (goal: 1e-8), on 4001 times.
    assert _worst_violation(sol, lambda z: l - z[:, 0]) < 1e-12
    assert float(sol.violation) < 1e-12
    # The controls: the cubic's on the outer arcs, 0 on the boundary arc.
    s = np.minimum(TS, 1 - TS)
    u_closed = np.where(s < 3 * l, -(2 / (3 * l)) * (1 - s / (3 * l)), 0.0)
    u = np.asarray(sol.controls(jnp.asarray(TS)))[:, 0]
    assert np.max(np.abs(u - u_closed)) < 1e-9
    inside = TS[(TS > 3 * l + 0.01) & (TS < 1 - 3 * l - 0.01)]
    eta = sol.boundary_multiplier(inside)
    assert np.max(np.abs(eta - 2 / (9 * l**2) * (1 - 3 * l - inside))) < 1e-9


def test_order_two_touch_point_above_one_sixth(wall):
    # l = 0.2: one touch at 1/2, cost (u0^2 + u0 u1 + u1^2) / 6 = 2.24.
    sol = tdstar.solve_constrained(wall, {"l": 0.2, "w": FAR})
    assert bool(sol.converged)
    assert sol.orders == () and sol.components == (0,)
    u0, u1 = 24 * 0.2 - 8, 4 - 24 * 0.2
    assert abs(float(sol.cost) - (u0**2 + u0 * u1 + u1**2) / 6) < 1e-12
    assert abs(float(sol.touch_times[0]) - 0.5) < 1e-11


@pytest.mark.parametrize("w", [1.2, 1.3])
def test_order_one_boundary_arc_closed_form(speed_solution, w):
    sol = speed_solution(w)
    assert bool(sol.converged)
    assert sol.orders == (1,) and sol.arc_components == (1,)
    t1 = 3 * (w - 1) / (2 * w)
    cost = 4 * w**2 / (3 * t1)
    # Round-off: measured 2.7e-15 relative.
    assert abs(float(sol.cost) - cost) < 1e-12 * cost
    assert abs(float(sol.entry_times[0]) - t1) < 1e-11
    assert abs(float(sol.exit_times[0]) - (1 - t1)) < 1e-11
    px = 2 * w / t1**2
    assert abs(float(sol.entry_multipliers[0][0]) - px * (1 - 2 * t1)) < 1e-9 * px
    assert _worst_violation(sol, lambda z: w - z[:, 1]) < 1e-12
    inside = TS[(TS > t1 + 0.01) & (TS < 1 - t1 - 0.01)]
    eta = sol.boundary_multiplier(inside)
    assert np.max(np.abs(eta - px * (1 - t1 - inside))) < 1e-9 * px
    assert np.all(eta > 0) and np.all(np.diff(eta) < 0)
    # H is constant along the extremal, across both junctions.
    H = [float(arc.hamiltonian(arc.zs[0], arc.args)) for arc in sol.arcs]
    assert np.ptp(H) < 1e-10 * abs(H[0])


def test_seed_structure_is_reported_in_the_solution(speed_solution):
    # The fields a user reads: the ends of each arc between junctions (the solve of
    # test_order_one_boundary_arc_closed_form[1.2]).
    sol = speed_solution(1.2)
    assert len(sol.arcs) == 3
    assert np.allclose(np.asarray(sol.junction_times),
                       [float(sol.entry_times[0]), float(sol.exit_times[0])])


def test_misread_arc_is_reported(speed, monkeypatch):
    # w = 1.6 is above the unconstrained optimum's top speed 3/2: the constraint is
    # inactive. With an arc forced on [0.4, 0.6] (a structure misread off a seed)
    # the shooting converged (before the check: reported successful, cost 6.068 for
    # the optimum's 6) to an entry at 0.5625 after the exit at 0.4375, an arc
    # flowed backwards with the jump pi = -1.26: reported, not returned as the
    # constrained optimum.
    from tdstar._shooting import constrained

    def forced(*args):
        return (("arc", 1, (0.4, 0.6), 1.0),)

    monkeypatch.setattr(constrained, "seed_structure", forced)
    sol = tdstar.solve_constrained(speed, {"l": FAR, "w": 1.6}, throw=False)
    assert sol.result == tdstar.RESULTS.state_constraint_unsolved
    with pytest.raises(tdstar.ShootingError, match="out of order"):
        tdstar.solve_constrained(speed, {"l": FAR, "w": 1.6})


def _hill(q, y, args):
    return q[1] + 0.1 - args["a"] * q[0] * (1 - q[0])


def test_kinematic_path_over_a_hill():
    # qdot = u in the plane, int |u|^2 / 2, (0, 0) to (1, 0) in unit time, above the
    # hill y >= a x (1 - x) - 0.1 (a = 0.6: the straight line passes 0.05 below its
    # top). The optimum runs at constant speed along the shortest path: the tangent
    # from each end to the parabola (touching at x_t = sqrt(0.1 / a), where the
    # line y = m x with m = a - 2 a x_t meets it), the parabola between, an arc of
    # order one (u appears in g'). Cost L^2 / 2, entry time |tangent| / L; the
    # parabola's length by scipy's quadrature. Before: the seed's g on the arc,
    # 8.2e-4 of its scale at mu = 1e-4 (its multiplier density is small), was read
    # as inactive, and the unconstrained line returned crossing the hill by 0.05.
    from scipy.integrate import quad

    a = 0.6
    system = tdstar.KinematicSystem(lambda q, args: jnp.eye(2), nq=2, nu=2)
    problem = tdstar.OptimalControlProblem(
        system, lambda q, u, args: 0.5 * jnp.sum(u**2), quadratic=True,
        constraints=_hill)
    bvp = tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 0.0]))
    sol = tdstar.solve_constrained(bvp, {"a": a})
    xt = np.sqrt(0.1 / a)
    tangent = np.hypot(xt, (a - 2 * a * xt) * xt)
    top = quad(lambda x: np.sqrt(1 + (a - 2 * a * x) ** 2), xt, 1 - xt,
               epsabs=1e-14, epsrel=1e-14)[0]
    L = 2 * tangent + top
    assert sol.orders == (1,)
    # Measured 5e-15 relative; the times less tightly (the cost is stationary in
    # them).
    assert abs(float(sol.cost) - L**2 / 2) < 1e-12
    assert abs(float(sol.entry_times[0]) - tangent / L) < 1e-7
    assert abs(float(sol.exit_times[0]) - (1 - tangent / L)) < 1e-7
    z = np.asarray(sol.states(jnp.asarray(TS)))
    assert float(np.min(z[:, 1] + 0.1 - a * z[:, 0] * (1 - z[:, 0]))) > -1e-10
