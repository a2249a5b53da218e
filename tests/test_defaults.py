"""The defaults of `tdstar.solve` and `tdstar.sweep` (issue 32): with no integrator
named, the explicit Tsit5 on 16 steps per segment; any integrator named without
`steps` keeps 8, and the symplectic ones stay available.

Accuracy against scipy's `solve_bvp` (tests/scipy_references.py: hand-written
equations, tol 1e-8, the cost collocated as a state; within ~1e-12 relative of the
exact costs): the default solve reaches 1e-8 relative in the cost along the README's
continuation down to kappa = 0.01, where the defaults before (GaussLegendre(3) on 8
steps) were 6.5e-7 off.
"""

import diffrax as dfx
import jax
import optimistix as optx
import pytest
from helpers import lower_right_path, obstacle_problem
from scipy_references import obstacle as scipy_obstacle

import tdstar


jax.config.update("jax_enable_x64", True)

# The cost tolerance of issue 32's goal 3 (relative), which the default meets here
# (measured: 5.8e-11 at kappa = 0.25, 2.5e-9 at kappa = 0.01).
COST_RTOL = 1e-8


@pytest.fixture(scope="module")
def continuation():
    """The README's continuation with nothing but the first root finder named:
    `{kappa: Solution}`. (kappa = 0.5 from the bent path, then each from the last.)"""
    bvp = obstacle_problem()
    sol = tdstar.solve(bvp, {"kappa": 0.5}, guess=lower_right_path,
                       root_finder=optx.Dogleg(rtol=1e-10, atol=1e-10))
    out = {0.5: sol}
    for kappa in (0.25, 0.1, 0.05, 0.025, 0.01):
        sol = tdstar.solve(bvp, {"kappa": kappa}, guess=sol)
        out[kappa] = sol
    return out


def test_default_integrator_and_steps(continuation):
    sol = continuation[0.01]
    assert sol.integrator == tdstar.RungeKutta(dfx.Tsit5())
    assert sol.steps == 16


@pytest.mark.parametrize("kappa", [0.25, 0.01])
def test_default_cost_against_scipy(continuation, kappa):
    expected = scipy_obstacle()[kappa][0]
    sol = continuation[kappa]
    assert bool(sol.converged)
    assert abs(float(sol.cost) - expected) <= COST_RTOL * expected
    # The estimate says so too.
    assert float(sol.cost_error) <= COST_RTOL * expected


def test_named_integrator_keeps_eight_steps(continuation):
    # A symplectic integrator named without `steps`: 8 steps, as before.
    bvp = obstacle_problem()
    sol = tdstar.solve(bvp, {"kappa": 0.25}, guess=continuation[0.25],
                       integrator=tdstar.SymplecticEuler(), throw=False)
    assert sol.integrator == tdstar.SymplecticEuler() and sol.steps == 8
    # The default's own integrator, named, is named: 8 steps too.
    sol = tdstar.solve(bvp, {"kappa": 0.25}, guess=continuation[0.25],
                       integrator=tdstar.RungeKutta(dfx.Tsit5()))
    assert sol.steps == 8 and bool(sol.converged)
    # `steps` given with no integrator named is what it says.
    assert tdstar.solve(bvp, {"kappa": 0.25}, guess=continuation[0.25],
                        steps=8).steps == 8


def test_sweep_default(continuation):
    bvp = obstacle_problem()
    sol = tdstar.sweep(bvp, {"kappa": jax.numpy.array([0.025, 0.01])},
                       guess=continuation[0.025])
    assert sol.integrator == tdstar.RungeKutta(dfx.Tsit5()) and sol.steps == 16
    expected = scipy_obstacle()[0.01][0]
    assert abs(float(sol.cost[-1]) - expected) <= COST_RTOL * expected
