"""State constraints `OptimalControlProblem(..., constraints=g)` and
`tdstar.solve_constrained` (issue 35, goal 3).

The problem: the paper's sleigh (m = J = 1, b = 0.1) from rest at (0, 0, 0) to rest at
(1, 1, 0) in unit time, cost (u1^2 + u2^2) / 2, outside the disc of radius 0.1 about
(0.56, 0.44). The unconstrained optimum passes 0.068 from the centre (CasADi, cost
14.548607921973554), through the disc, and so does the straight line of the default
guess.

References (tests/constraint_reference.py, CasADi + IPOPT, not tdstar): Legendre
collocation of degree 3 with `g >= 0` as a hard inequality at every node and
collocation point,

    single mesh, N = 400:          14.5724286908057
    single mesh, N = 800:          14.572428690808957
    two phases cut at the touch, Richardson from N = 100, 200 per phase (order 2
    measured: differences 1.6e-5, 4.0e-6):   14.57242886711

The single mesh may graze the disc between its points (cutting the corner by up to
~1e-8 of cost), the two-phase one converges from below: tdstar's cost lies between,
1.2e-8 (relative) above the N = 800 mesh.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tdstar


CENTRE, RADIUS = (0.56, 0.44), 0.1
REFERENCE_COST = 14.572428690808957  # CasADi single mesh, N = 800 (module docstring)
REFERENCE_TWO_PHASE = 14.57242886711  # CasADi two phases, extrapolated
REFERENCE_TOUCH = 0.48856  # CasADi two phases, N = 200 per phase: 0.488557


def disc(q, y, args):
    return (q[0] - CENTRE[0]) ** 2 + (q[1] - CENTRE[1]) ** 2 - RADIUS**2


def disc_and_speed(q, y, args):
    """The disc, and the speed limit `v = y2 / m <= vmax` (m = 1): with
    `args["vmax"] = 10` inactive (the optimum's largest speed is about 2.3), with 2 a
    boundary arc; through `args`, so that both reuse one compiled seed."""
    return jnp.stack([disc(q, y, args), args["vmax"] - y[1]])


ARGS = {"vmax": 10.0}


START = tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0])
END = tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0])


def problem(constraints=disc_and_speed):
    sleigh = tdstar.chaplygin_sleigh_problem(m=1.0, J=1.0, b=0.1)
    return tdstar.OptimalControlProblem(sleigh.system, sleigh.cost, quadratic=True,
                                        constraints=constraints)


@pytest.fixture(scope="module")
def solved():
    bvp = tdstar.BVP(problem(), 0.0, 1.0, START, END)
    return bvp, tdstar.solve_constrained(bvp, ARGS)


def test_cost_against_independent_reference(solved):
    _, sol = solved
    assert bool(sol.converged)
    assert float(sol.residual) < 1e-10
    cost = float(sol.cost)
    # Goal: within 1e-6 (relative) of the fine direct reference; measured 1.2e-8.
    assert abs(cost - REFERENCE_COST) / REFERENCE_COST < 1e-6
    assert abs(cost - REFERENCE_TWO_PHASE) / REFERENCE_TWO_PHASE < 1e-6


def test_path_never_inside_the_disc(solved):
    _, sol = solved
    ts = jnp.linspace(0.0, 1.0, 4001)
    q = sol.evaluate(ts)[0]
    g = jax.vmap(lambda q: disc(q, None, None))(q)
    # Goal: never inside the forbidden set by more than 1e-8 (measured ~1e-16).
    assert float(jnp.min(g)) >= -1e-8
    assert float(sol.violation) <= 1e-8
    # ... and it does use the constraint: it touches the disc.
    assert float(jnp.min(g)) < 1e-6


def test_touch_point_conditions(solved):
    bvp, sol = solved
    assert sol.components == (0,)  # the speed limit (component 1) is inactive
    tau = float(sol.touch_times[0])
    assert abs(tau - REFERENCE_TOUCH) < 1e-3
    ham = sol.arcs[0].hamiltonian
    before = sol.arcs[0].zs[-1]
    after = sol.arcs[1].zs[0]
    q, y, pq, py = ham.split(before)
    # g = 0 and tangent (dg/dt = 2 (x - c) . (cos th, sin th) v = 0) at the touch.
    assert abs(float(disc(q, y, None))) < 1e-12
    heading = jnp.array([jnp.cos(q[2]), jnp.sin(q[2])]) * y[1]
    assert abs(float(2 * jnp.dot(q[:2] - jnp.array(CENTRE), heading))) < 1e-10
    # The jump: p(tau+) = p(tau-) - nu dg/dq, nu > 0, state continuous.
    nu = float(sol.multipliers[0])
    assert nu > 0
    grad = np.r_[2 * (np.asarray(q[:2]) - CENTRE), 0.0]
    np.testing.assert_allclose(after[:5], before[:5], rtol=0, atol=1e-12)
    np.testing.assert_allclose(after[5:8], np.asarray(pq) - nu * grad, atol=1e-10)
    np.testing.assert_allclose(after[8:], before[8:], atol=1e-12)
    # H is constant along the extremal and across the jump (g does not depend on
    # time): a property of the exact conditions, not imposed by the shooting.
    H = [float(ham(z, None)) for z in (sol.arcs[0].zs[0], before, after,
                                        sol.arcs[1].zs[-1])]
    np.testing.assert_allclose(H, H[0], rtol=1e-8)
    # The seed's barrier multiplier sum h mu / g estimates nu (64 intervals, mu 1e-4).
    assert abs(float(sol.seed_multipliers[0]) - nu) < 0.05 * nu


def test_seed_is_interior_penalty(solved):
    _, sol = solved
    seed = sol.seed
    assert bool(seed.converged)
    # The barrier problem's cost lies above the constrained optimum.
    assert float(seed.cost) > float(sol.cost)


def test_end_violating_a_constraint_is_refused():
    inside = tdstar.Fixed(q=[0.56, 0.44, 0.0], y=[0.0, 0.0])
    bvp = tdstar.BVP(problem(), 0.0, 1.0, START, inside)
    with pytest.raises(ValueError, match="`end` violates the state constraint"):
        tdstar.solve_constrained(bvp, ARGS)
    bvp = tdstar.BVP(problem(), 0.0, 1.0, inside, END)
    with pytest.raises(ValueError, match="`start` violates the state constraint"):
        tdstar.solve_constrained(bvp, ARGS)
    # The speed limit's component, at an end moving too fast.
    fast = tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 11.0])
    bvp = tdstar.BVP(problem(), 0.0, 1.0, START, fast)
    with pytest.raises(ValueError, match="`end` violates .* component 1"):
        tdstar.solve_constrained(bvp, ARGS)


@pytest.mark.parametrize("bad", [
    lambda q, y, args: jnp.ones((2, 2)),
    lambda q, y, args: jnp.zeros(0),
    lambda q, y, args: "far",
    lambda q, y, args: jnp.array([1 + 1j]),
])
def test_constraint_of_wrong_shape_or_type(bad):
    bvp = tdstar.BVP(problem(bad), 0.0, 1.0, START, END)
    with pytest.raises(ValueError, match="constraints"):
        tdstar.solve_constrained(bvp)


def test_constraint_not_callable():
    with pytest.raises(ValueError, match="`constraints` must be a function"):
        problem(constraints=3.0)


def test_bvp_without_constraints_or_with_bad_args():
    sleigh = tdstar.chaplygin_sleigh_problem()
    with pytest.raises(ValueError, match="constraints=g"):
        tdstar.solve_constrained(tdstar.BVP(sleigh, 0.0, 1.0, START, END))
    bvp = tdstar.BVP(problem(), 0.0, 1.0, START, END)
    with pytest.raises(ValueError, match="`args` must be a dict"):
        tdstar.solve_constrained(bvp, args=(1.0,))


def test_direct_takes_the_constraints(solved):
    # `tdstar.direct` on a constrained problem: the interior-point subproblems down to
    # mu = 1e-4 (the same program as the seed's, compiled by the fixture).
    bvp, sol = solved
    res = tdstar.direct(bvp, ARGS)
    assert bool(res.converged)
    np.testing.assert_allclose(res.zs, sol.seed.zs, rtol=0, atol=1e-12)
    assert res.args["mu"] == 1e-4
    zs = np.asarray(res.zs)
    mid = 0.5 * (zs[1:] + zs[:-1])
    g_mid = jax.vmap(lambda z: disc(z[:3], z[3:5], None))(jnp.asarray(mid))
    # Strictly feasible where the transcription samples the cost (the midpoints).
    assert float(jnp.min(g_mid)) > 0
    # The barrier problem's cost on 64 intervals: above the constrained optimum,
    # within 1e-3 of it (measured 4.0e-4: the barrier's O(mu) and the grid's O(h^2)).
    assert 0 < float(res.cost) - REFERENCE_COST < 1e-3 * REFERENCE_COST


def test_solve_dispatches_to_solve_constrained(solved):
    # Before, tdstar.solve shot the unconstrained Hamiltonian from direct's seed and
    # returned the optimum through the disc (cost 14.5486, CasADi unconstrained).
    bvp, sol = solved
    res = tdstar.solve(bvp, ARGS)
    assert isinstance(res, tdstar.ConstrainedSolution)
    assert abs(float(res.cost) - float(sol.cost)) < 1e-12
    with pytest.raises(ValueError, match="`guess` is not used"):
        tdstar.solve(bvp, ARGS, guess=sol.seed)
    with pytest.raises(ValueError, match="check_second_order"):
        tdstar.solve(bvp, ARGS, check_second_order=True)


# The disc and v <= 2 together (tests/boundary_arc_reference.py, CasADi + IPOPT,
# degree-3 collocation): one mesh of 400 intervals with both hard, 15.316880834855;
# four phases cut at the entry, the disc's touch and the exit, v = 2 on the middle
# two, 50 and 100 intervals each: 15.316880708341, 15.316881837445 (junctions 0.38175,
# 0.48700, 0.62299 at 100).
BOTH_SINGLE, BOTH_PHASES = 15.316880834855164, 15.316881837445347


@pytest.mark.slow  # about 2 min: the boundary arc's shooting compiles for the sleigh
def test_boundary_arc_with_a_touch_point_inside(solved):
    # v <= 2: the speed limit is active on an interval (order one: g' = -u2), and the
    # disc touched inside that interval. Before, solve_constrained reported
    # state_constraint_unsolved with the seed (cost 15.32647, 6e-4 above); now the
    # extremal with the boundary arc and the touch point.
    bvp, _ = solved
    # On 8 GL3 steps per segment rather than the default 16: the seed is the
    # fixture's compiled program either way, and the four arcs' shooting (compiled
    # for this test alone) runs about half the integration per Newton iteration. Its
    # discretisation error is far below the references' spread: the cost, the
    # junction times and their errors below moved by 5e-12 (relative) from 16 steps.
    res = tdstar.solve_constrained(bvp, {"vmax": 2.0}, steps=8)
    assert bool(res.converged) and float(res.residual) < 1e-10
    assert res.arc_components == (1,) and res.orders == (1,)
    assert res.components == (0,)
    # Measured 9.0e-8 and 2.4e-8 (the phased reference converges from below at
    # order 2 at this mesh: 1.1e-6 between 50 and 100 intervals).
    cost = float(res.cost)
    assert abs(cost - BOTH_SINGLE) / BOTH_SINGLE < 1e-6
    assert abs(cost - BOTH_PHASES) / BOTH_PHASES < 1e-6
    entry, touch, exit_ = (float(res.entry_times[0]), float(res.touch_times[0]),
                           float(res.exit_times[0]))
    assert entry < touch < exit_
    assert np.max(np.abs(np.array([entry, touch, exit_])
                         - [0.38175, 0.48700, 0.62299])) < 2e-4
    ts = jnp.linspace(0.0, 1.0, 4001)
    q, y, _, _ = res.evaluate(ts)
    g = jax.vmap(lambda q, y: disc_and_speed(q, y, {"vmax": 2.0}))(q, y)
    assert float(jnp.min(g)) > -1e-8
    assert float(res.multipliers[0]) > 0
    assert np.all(np.asarray(res.boundary_multiplier(
        np.linspace(entry + 0.01, exit_ - 0.01, 21))) > 0)


# The sleigh (no disc) with the torque bound |u1| <= 3 (the unbounded optimum's
# largest |u1| is 4.54, CasADi): CasADi + IPOPT, degree-3 collocation with the bound
# at every collocation point, 100, 200 and 400 intervals: 14.620228144135,
# 14.620228144134, 14.620228144148 (tests/constraint_reference.py, solve_bounded).
BOUNDED_REFERENCE = 14.620228144134


def test_direct_takes_control_bounds():
    # Before, tdstar.direct refused bounds (ValueError).
    sleigh = tdstar.chaplygin_sleigh_problem(m=1.0, J=1.0, b=0.1)
    bounded = tdstar.OptimalControlProblem(
        sleigh.system, sleigh.cost, quadratic=True,
        bounds=(jnp.array([-3.0, -jnp.inf]), jnp.array([3.0, jnp.inf])))
    res = tdstar.direct(tdstar.BVP(bounded, 0.0, 1.0, START, END))
    assert bool(res.converged)
    zs, ts = np.asarray(res.zs), np.asarray(res.ts)
    # The midpoint rule's control on each interval: u1 = (b / J) (y1' ), y1' the
    # interval's slope (force controls, G^D = diag(b / J, 1 / m)).
    u1 = 0.1 * np.diff(zs[:, 3]) / np.diff(ts)
    assert np.abs(u1).max() < 3.0
    assert np.abs(u1).max() > 3.0 - 1e-3  # the bound is active
    # The barrier problem on 64 intervals: above the bounded optimum, within 1e-3 of
    # it (measured 3.9e-4; 4.4e-5 on 256 intervals). tdstar.solve from it reaches
    # 14.620228152 (5.7e-10 relative, measured, not run here).
    gap = (float(res.cost) - BOUNDED_REFERENCE) / BOUNDED_REFERENCE
    assert 0 < gap < 1e-3


def test_terminal_cost_with_constraints_is_refused():
    # The subproblems rebuild the BVP; a terminal cost would be dropped silently.
    bvp = tdstar.BVP(problem(), 0.0, 1.0, START, tdstar.Fixed(q=[1.0, 1.0, 0.0],
                                                             y=[0.0, 0.0], free_y=[1]),
                     terminal_cost=lambda q, y, args: y[1] ** 2)
    with pytest.raises(ValueError, match="terminal_cost"):
        tdstar.solve_constrained(bvp, ARGS)
    with pytest.raises(ValueError, match="terminal_cost"):
        tdstar.direct(bvp, ARGS)
