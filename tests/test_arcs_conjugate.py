"""Issue 33, items 6, 7 and 11 (part): multi-arc junctions from an interior arc to a
bound, the conjugate-point test where it does not apply, and infeasible bounds.

Multi-arc problems: the double integrator `x' = v`, `v' = u` with `|u| <= 1` over
`[0, 1]`, cost `int u^2 / 2 dt` (as tests/test_bounds.py, with other end states).

Closed form (derived here). Pontryagin: `u = clip(-p_v, -1, 1)` with `p_v` affine in
`t`, so `u` is a clipped affine function. From rest at 0, look for `u = 1` on
`[0, tau]`, then `u = 1 + c (t - tau)` (interior, continuous at the junction) on
`[tau, 1]`. With `s = 1 - tau`: `v(1) = 1 + c s^2 / 2` and
`x(1) = int_0^1 (1 - t) u dt = 1/2 + c s^3 / 6`. Take `tau = 2/5` (`s = 3/5`) and
`c = -20/9`: `v(1) = 3/5`, `x(1) = 1/2 - 2/25 = 21/50`, and `u(1) = 1 + c s = -1/3`,
inside the box, so the bound is active on `[0, 2/5]` only. The cost is
`tau / 2 + ((1 + c s)^3 - 1) / (6 c) = 1/5 + (28/27) (3/40) = 5/18`. The problem is
convex (linear dynamics, a convex cost, a convex box), so this extremal is its
minimiser.

The time-reversed problem (`x(t) -> x(1 - t)`, `v(t) -> -v(1 - t)`,
`u(t) -> u(1 - t)`), from `(21/50, -3/5)` to rest at 0, has the interior arc first
and the bound `u = 1` on `[3/5, 1]`: the junction from interior to bound, at
`t = 3/5`, with the same cost.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import double_integrator_system as _double_integrator, effort as _effort

import tdstar
from tdstar._core.results import RESULTS
from tdstar._shooting.multi_arc import arcs_result


X1, V1 = 21 / 50, 3 / 5
COST = 5 / 18


@pytest.fixture(scope="module")
def unit_box():
    return tdstar.OptimalControlProblem(_double_integrator(), _effort, quadratic=True,
                                        bounds=(-1.0, 1.0))


def _u_closed(t, reverse):
    t = np.asarray(t)
    s = 1 - t if reverse else t
    return np.minimum(1.0, 1 - 20 / 9 * (s - 0.4))


@pytest.mark.parametrize("reverse", [False, True],
                         ids=["bound-to-interior", "interior-to-bound"])
def test_multi_arc_junction_both_orders(unit_box, reverse):
    # Before the fix the interior-to-bound junction took its switching condition on
    # the interior arc, where sigma = 0 identically: a zero row in the Jacobian, a
    # NaN Newton step, and `arc_order_lost` reported for NaN durations (measured:
    # result arc_order_lost, switching time nan, 1 iteration). Now both converge in 3
    # iterations to the closed form's junction and cost (errors ~1e-16 measured).
    if reverse:
        ends = (tdstar.Fixed([X1], [-V1]), tdstar.Fixed([0.0], [0.0]))
        structure, junction = ((0,), (1,)), 1 - 0.4
    else:
        ends = (tdstar.Fixed([0.0], [0.0]), tdstar.Fixed([X1], [V1]))
        structure, junction = ((1,), (0,)), 0.4
    bvp = tdstar.BVP(unit_box, 0.0, 1.0, *ends)
    clipped = tdstar.solve(bvp, guess="linear", steps=64)
    # The clipped solve's own accuracy: the kink inside a step (measured 1.0e-11).
    assert abs(float(clipped.cost) - COST) < 1e-10
    assert tdstar.structure_of(unit_box, clipped)[0] == structure
    arcs = tdstar.multi_arc(bvp, clipped, throw=False)
    assert arcs.result == RESULTS.successful, RESULTS[arcs.result]
    assert arcs.structure == structure
    assert abs(float(arcs.switching_times[0]) - junction) < 1e-12
    assert abs(float(arcs.cost) - COST) < 1e-12
    ts = np.linspace(0.0, 1.0, 11)
    u = np.asarray(arcs.controls(jnp.asarray(ts)))[:, 0]
    assert np.max(np.abs(u - _u_closed(ts, reverse))) < 1e-12


def test_failed_arcs_keep_their_own_result():
    # A solve that failed (NaN durations from a NaN Newton step) is no evidence about
    # the order of the junctions: its own code stands. Only a successful solve with
    # a duration <= 0 is `arc_order_lost`.
    nan, ok = jnp.array([0.5, jnp.nan]), jnp.array([0.4, 0.6])
    for result in (RESULTS.singular_jacobian, RESULTS.nonfinite_state):
        assert arcs_result(result, nan) == result
    assert arcs_result(RESULTS.successful, ok) == RESULTS.successful
    assert (arcs_result(RESULTS.successful, jnp.array([1.2, -0.2]))
            == RESULTS.arc_order_lost)
    assert (arcs_result(RESULTS.shooting_max_steps, jnp.array([1.2, -0.2]))
            == RESULTS.shooting_max_steps)


# ---------------------------------------------------------------------------------
# Item 7: the conjugate-point test where its hypotheses fail.
# ---------------------------------------------------------------------------------


def _dummy_velocity_H(q, y, pq, py, args):
    # The kinematic problem q' = qdot, L = qdot^2 / 2, carried with a velocity y that
    # H does not depend on: y' = dH/dpy = 0, so d^2H/dpy^2 = 0 (a degenerate
    # Legendre condition) and the fields never move y.
    return 0.5 * jnp.sum(pq**2)


def _double_integrator_H(q, y, pq, py, args):
    # q0' = y, y' = py (u = py), L = u^2 / 2 (with s = 1); q1 is a state the dynamics
    # never change (dH/dpq1 = 0). d^2H/dpy^2 = s.
    return pq[0] * y[0] + args["s"] * jnp.sum(py**2) / 2


@pytest.fixture(scope="module")
def dummy_velocity():
    # From q = 0 to q = 1 in unit time, the dummy's end left free (its costate zero
    # at t1, so that the shooting Jacobian is regular): the minimiser is q = t, of
    # cost 1/2 (the straight line minimises int qdot^2 / 2, by Cauchy-Schwarz).
    H = tdstar.Hamiltonian(_dummy_velocity_H, nq=1, ny=1)
    bvp = tdstar.BVP(H, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0]),
                     tdstar.Fixed(q=[1.0], y=[0.0], free_y=[0]))
    return bvp, tdstar.solve(bvp, None, check_second_order=True)


def test_conjugate_test_does_not_apply_to_a_dummy_velocity(dummy_velocity):
    # Before: `locally_optimal` False with 64 "conjugate times", one per step point
    # (the fields' (q, y) block is singular everywhere: det = 0 exactly). Now: no
    # verdict, with the reason.
    bvp, sol = dummy_velocity
    assert abs(float(sol.cost) - 0.5) < 1e-14
    cp = tdstar.conjugate_points(bvp, sol)
    assert not bool(cp.applies)
    assert cp.locally_optimal is None
    assert cp.conjugate_times.shape == (0,)
    assert not bool(cp.legendre) and float(cp.legendre_min_eigenvalue) == 0.0
    assert cp.verdict.startswith("The test does not apply")
    assert "Legendre condition is degenerate" in cp.verdict
    assert "d^2H/dpy^2" in cp.verdict and "dummy velocity" in cp.verdict
    # The same analysis in `solve`'s final pass, the same (absence of) verdict: no
    # conjugate times, `locally_optimal` None (as if unchecked, but with the times
    # an empty array: the check ran).
    assert sol.conjugate_times.shape == (0,)
    assert sol.locally_optimal is None


@pytest.fixture(scope="module")
def fixed_component():
    # The double integrator q0'' = u, rest at 0 to rest at 1 in unit time (cost 6,
    # u = 6 - 12 t: the closed form of tests/test_bounds.py's unbounded problem), with
    # a second position q1 that nothing moves, its end free (pq1 = 0 at t1).
    H = tdstar.Hamiltonian(_double_integrator_H, nq=2, ny=1)
    bvp = tdstar.BVP(H, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0], y=[0.0]),
                     tdstar.Fixed(q=[1.0, 0.0], y=[0.0], free_q=[1]))
    sols = {s: tdstar.solve(bvp, {"s": s}) for s in (1.0, -1.0)}
    return bvp, sols


def test_conjugate_test_does_not_apply_to_degenerate_fields(fixed_component):
    # d^2H/dpy^2 = 1 (the Legendre condition holds) but no field moves q1: the
    # (q, y) block's row for q1 is zero at every time, sigma_min = 0 on (0, 1].
    # Before: 64 "conjugate times" and not locally optimal.
    bvp, sols = fixed_component
    sol = sols[1.0]
    assert abs(float(sol.cost) - 6.0) < 1e-12
    cp = tdstar.conjugate_points(bvp, sol)
    assert bool(cp.legendre) and float(cp.legendre_min_eigenvalue) == 1.0
    assert np.all(np.asarray(cp.jacobi)[:, 1, :] == 0.0)  # q1's row, exactly
    # (sigma_min: round-off of an SVD with a zero row, at most 6e-33 measured.)
    assert np.max(np.asarray(cp.sigma_min)) < 1e-15
    assert not bool(cp.applies) and cp.locally_optimal is None
    assert cp.conjugate_times.shape == (0,)
    assert "Jacobi fields are degenerate" in cp.verdict


def test_a_violated_legendre_condition_is_still_a_verdict(fixed_component):
    # A negative eigenvalue is not a degenerate one: with s = -1 the extremal
    # maximises (cost -6), and the Legendre condition, a necessary condition for a
    # minimum, rules it out: the test applies and says no. (Checked before the
    # fields' degeneracy: the verdict does not depend on it.)
    bvp, sols = fixed_component
    sol = sols[-1.0]
    assert abs(float(sol.cost) + 6.0) < 1e-12
    cp = tdstar.conjugate_points(bvp, sol)
    assert bool(cp.applies) and cp.locally_optimal is not None
    assert not bool(cp.locally_optimal) and not bool(cp.legendre)
    assert float(cp.legendre_min_eigenvalue) == -1.0
    assert cp.verdict.startswith("Not locally optimal: the Legendre condition fails")


# ---------------------------------------------------------------------------------
# Item 11 (part): infeasible bounds. Before, each of these failed with
# `singular_jacobian`, whose advice is about a guess at rest (measured).
# ---------------------------------------------------------------------------------

REST_TO_ONE = (tdstar.Fixed([0.0], [0.0]), tdstar.Fixed([1.0], [0.0]))


@pytest.fixture(scope="module")
def scaled_box():
    # |u| <= args["s"], from rest at 0 to rest at 1 in unit time.
    problem = tdstar.OptimalControlProblem(
        _double_integrator(), _effort, quadratic=True,
        bounds=lambda args: (-args["s"], args["s"]))
    return tdstar.BVP(problem, 0.0, 1.0, *REST_TO_ONE)


def test_empty_bounds_refused_before_tracing(scaled_box):
    # `bounds(args)` at concrete args: checked by `solve` before anything is traced,
    # for the clip route's u_min = u_max too.
    for s in (-1.0, 0.0):
        with pytest.raises(ValueError,
                           match=r"`bounds\(args\)` must have u_min < u_max"):
            tdstar.solve(scaled_box, {"s": s}, guess="linear")


def test_traced_empty_bounds(scaled_box):
    # Traced bounds (inside the user's jit) are only seen when the solve runs: the
    # empty box is the result, whatever the root finder did with it.
    solve = jax.jit(lambda a: tdstar.solve(scaled_box, a, guess="linear",
                                           throw=False).result)
    assert solve({"s": jnp.asarray(-1.0)}) == RESULTS.infeasible_bounds
    assert solve({"s": jnp.asarray(5.0)}) == RESULTS.successful


def test_unreachable_end_reports_saturated_controls(scaled_box):
    # With |u| <= 1 the shortest time from rest at 0 to rest at 1 is 2 (bang-bang,
    # each half covering 1/2 = (T/2)^2 / 2: tests/test_bounds.py's minimum-time
    # closed form), so in time 1 the end cannot be reached: no solution exists. The
    # solve ends at a point with the controls at their bounds at 8 of its 9 nodes.
    # Its code says so, and names the unreachable end as the usual cause.
    sol = tdstar.solve(scaled_box, {"s": 1.0}, guess="linear", throw=False)
    assert sol.result == RESULTS.controls_saturated
    message = RESULTS[sol.result]
    assert "cannot reach" in message and "guess at rest" not in message
    with pytest.raises(tdstar.ShootingError, match="at their bounds"):
        tdstar.solve(scaled_box, {"s": 1.0}, guess="linear")
    # Reachable (the shortest time 2 / sqrt(5) < 1 with |u| <= 5): the same program
    # converges, to tests/test_bounds.py's closed form cost.
    sol = tdstar.solve(scaled_box, {"s": 5.0}, guess="linear", steps=128)
    tau = np.sqrt(3 * (5.0 / 4 - 1) / 5.0)
    assert abs(float(sol.cost) - 25.0 * (0.5 - 2 * tau / 3)) < 1e-9


def test_affine_barrier_maximiser_does_not_overflow():
    # The barrier's closed-form maximiser for a cost affine in u (minimum time,
    # C = 1) on [-1, 1]: s = w / (eps + sqrt(eps^2 + w^2)) tends to sign(w). Before,
    # w^2 overflowed beyond |w| ~ 1e154 and the control read 0, the box's centre,
    # when pressed against a bound: what an unreachable end drives the costates to.
    problem = tdstar.OptimalControlProblem(
        _double_integrator(), lambda q, y, u, args: jnp.ones(()), quadratic=True,
        bounds=(-1.0, 1.0), saturation="barrier")
    h = problem.hamiltonian()
    for w in (1e160, -1e300):
        u = h.optimal_controls(jnp.array([0.1, 0.2, 0.3, w]), {"epsilon": 1.0})
        assert float(u[0]) == np.sign(w)
