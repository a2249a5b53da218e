"""`Solution.cost_error` and `solve(..., rtol=...)` (issue 32, goal 3).

The estimate is checked against the true error of the cost, from references that
tdstar does not compute: scipy's `solve_bvp` at tol 1e-8 for the obstacle
(tests/scipy_references.py, within about 1e-12 relative of the exact cost) and a
closed form for the double integrator whose control bound is active most of the
time. Never against tdstar's own estimate or a finer tdstar solve.
"""

import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy_references
from helpers import lower_right_path, obstacle_problem

import tdstar


# The symplectic GL3, named where a test needs an error well above 1e-8 (8 x 8 GL3
# steps, tdstar.solve's default before issue 32).
GL3 = tdstar.GaussLegendre(3)


@pytest.fixture(scope="module")
def obstacle():
    """The README's continuation in kappa down to 0.01 with the defaults (8 segments
    of 16 Tsit5 steps); `(bvp, {kappa: Solution})`."""
    bvp = obstacle_problem()
    out, prev = {}, None
    for kappa in scipy_references.CONTINUATION:
        if prev is None:
            prev = tdstar.solve(bvp, {"kappa": kappa}, guess=lower_right_path,
                                root_finder=optx.Dogleg(rtol=1e-10, atol=1e-10))
        else:
            prev = tdstar.solve(bvp, {"kappa": kappa}, guess=prev)
        out[kappa] = prev
    return bvp, out


@pytest.fixture(scope="module")
def scipy_costs():
    return {k: c for k, (c, _) in scipy_references.obstacle().items()}


def test_obstacle_default_steps(obstacle, scipy_costs):
    # The defaults (Tsit5 x 16) are within 1e-8 (relative) of scipy's cost at every
    # kappa of the continuation (measured 2.5e-9 at kappa = 0.01, the worst), and
    # the estimate is within 1.5 of the true error where that error is far above the
    # reference's own (~2e-11).
    _, sols = obstacle
    for kappa, sol in sols.items():
        assert abs(float(sol.cost) - scipy_costs[kappa]) < 1e-8 * scipy_costs[kappa]
    for kappa in (0.01, 0.1, 0.5):
        sol = sols[kappa]
        true = abs(float(sol.cost) - scipy_costs[kappa])
        assert true > 5e-10
        ratio = float(sol.cost_error) / true
        assert 1 / 1.5 < ratio < 1.5, (kappa, ratio)


def test_obstacle_gl3_eight_steps(obstacle, scipy_costs):
    # The case, named: 8 x 8 GL3 steps (the default before) are 5.7e-7
    # (relative) off at kappa = 0.01 (measured 9.63e-6 absolute), residual at
    # round-off; the estimate was measured at 1.0007 times the true error (asked
    # within a factor of 10, held here to 1.5).
    bvp, sols = obstacle
    sol = tdstar.solve(bvp, {"kappa": 0.01}, guess=sols[0.01], integrator=GL3)
    assert sol.steps == 8
    true = abs(float(sol.cost) - scipy_costs[0.01])
    assert true / scipy_costs[0.01] > 1e-7
    assert 1 / 1.5 < float(sol.cost_error) / true < 1.5


def test_obstacle_rtol(obstacle, scipy_costs):
    # From GL3's 8 steps (5.7e-7 off), rtol = 1e-8 chooses more steps per segment
    # (16 or 32) and reaches it against scipy's reference; the estimate says so too.
    bvp, sols = obstacle
    sol = tdstar.solve(bvp, {"kappa": 0.01}, guess=sols[0.01], integrator=GL3,
                       rtol=1e-8)
    assert sol.steps in (16, 32)
    cost = scipy_costs[0.01]
    assert abs(float(sol.cost) - cost) / cost < 1e-8
    assert float(sol.cost_error) <= 1e-8 * abs(float(sol.cost))
    # Already within the tolerance: solved once, on the steps given.
    again = tdstar.solve(bvp, {"kappa": 0.01}, guess=sol, integrator=GL3,
                         steps=sol.steps, rtol=1e-6)
    assert again.steps == sol.steps


# The double integrator x' = v, v' = u, rest at 0 to rest at 1 in unit time, cost
# int u^2 / 2, |u| <= U (tests/test_bounds.py derives the closed form:
# u = clip(b (1/2 - t), -U, U), linear on |t - 1/2| <= tau, tau^2 = 3 (U/4 - 1) / U,
# cost U^2 (1/2 - 2 tau / 3)). U = 4.05, just above the bang-bang limit U = 4: the
# bound is active on 1 - 2 tau = 81% of [0, 1].
U_MAX = 4.05


def _bounded_bvp():
    system = tdstar.NonholonomicSystem(lambda q, args: jnp.eye(1),
                                       lambda q, args: jnp.eye(1), nq=1, ny=1)
    problem = tdstar.OptimalControlProblem(
        system, lambda q, y, u, args: 0.5 * jnp.sum(u**2), quadratic=True,
        bounds=(-U_MAX, U_MAX))
    return tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed([0.0], [0.0]),
                      tdstar.Fixed([1.0], [0.0]))


def test_bound_active_most_of_the_time():
    tau = np.sqrt(3 * (U_MAX / 4 - 1) / U_MAX)
    assert 1 - 2 * tau > 0.8
    exact = U_MAX**2 * (0.5 - 2 * tau / 3)
    # The kinks of u fall inside steps and lower the order; measured with the
    # defaults (Tsit5 x 16): error 1.3e-6 (1.8e-7 relative), estimate 1.03 times it
    # (0.98-1.30 on 8 to 64 Tsit5 steps; with GL3, 0.95-1.06 on 8 to 64 steps, and
    # for U = 4.2 and 5).
    sol = tdstar.solve(_bounded_bvp(), guess="linear")
    true = abs(float(sol.cost) - exact)
    assert true / exact > 1e-7
    ratio = float(sol.cost_error) / true
    assert 1 / 1.5 < ratio < 1.5, ratio


def test_rtol_refused():
    bvp = _bounded_bvp()
    for bad in (-1.0, 0.0, float("nan"), "1e-8", True):
        with pytest.raises(ValueError, match="`rtol`"):
            tdstar.solve(bvp, guess="linear", rtol=bad)
    import diffrax

    with pytest.raises(ValueError, match="`rtol` chooses the steps"):
        tdstar.solve(bvp, guess="linear", rtol=1e-8,
                     integrator=tdstar.Adaptive(diffrax.Dopri8()))


def test_sweep_carries_it(obstacle, scipy_costs):
    # Each point of a sweep has the estimate of a solve (the same numbers: the same
    # nodes, the same finer pass), here against scipy's true error at two kappas.
    bvp, sols = obstacle
    kappas = jnp.array([0.025, 0.01])
    batch = tdstar.sweep(bvp, {"kappa": kappas}, guess=sols[0.025])
    assert batch.cost_error.shape == (2,)
    for i, kappa in enumerate((0.025, 0.01)):
        true = abs(float(batch.cost[i]) - scipy_costs[kappa])
        assert 1 / 1.5 < float(batch.cost_error[i]) / true < 1.5
