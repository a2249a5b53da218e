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

import jax.numpy as jnp
import numpy as np
import pytest

import tdstar
from tdstar._core.results import RESULTS
from tdstar._shooting.multi_arc import arcs_result


X1, V1 = 21 / 50, 3 / 5
COST = 5 / 18


def _double_integrator():
    return tdstar.NonholonomicSystem(
        lambda q, args: jnp.eye(1), lambda q, args: jnp.eye(1), nq=1, ny=1
    )


def _effort(q, y, u, args):
    return 0.5 * jnp.sum(u**2)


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
