"""`tdstar.RecedingHorizon` and `tdstar.receding_horizon` (issue 37, goal 3).

One configuration (the sleigh rest to rest, re-solves on 4 segments of 8 Tsit5
steps: a smaller program to compile than the default DOP853's) is shared by every
test: its re-solve and its closed loop are each compiled once.
"""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tdstar


jax.config.update("jax_enable_x64", True)

END = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
DISTURBANCE = np.array([0.3, -0.5])


def _bvp(t0=0.0, x0=np.zeros(5)):
    return tdstar.BVP(tdstar.chaplygin_sleigh_problem(), t0, 1.0,
                      tdstar.Fixed(q=x0[:3], y=x0[3:]),
                      tdstar.Fixed(q=END[:3], y=END[3:]))


CONFIG = dict(segments=4, integrator=tdstar.RungeKutta(dfx.Tsit5()), steps=8)


# The open-loop optimum on the default integrator with 64 steps per segment: the
# fine solve that test_resolve_matches_solve compares with is then the same compiled
# program (one GL3 solve fewer to compile than on the default steps).
FINE = dict(steps=64)


@pytest.fixture(scope="module")
def setup():
    bvp = _bvp()
    sol = tdstar.solve(bvp, **FINE)
    mpc = tdstar.RecedingHorizon(bvp, 0.05, min_horizon=0.1, **CONFIG)
    return bvp, sol, mpc


@pytest.fixture(scope="module")
def runs(setup):
    _, sol, mpc = setup
    return (tdstar.receding_horizon(mpc, sol),
            tdstar.receding_horizon(mpc, sol, disturbance=DISTURBANCE))


def _state(run, i):
    return np.concatenate([np.asarray(run.q[i]), np.asarray(run.y[i])])


def test_resolve_matches_solve(setup):
    # A warm re-solve from a state off the plan agrees with tdstar.solve from the
    # same state on the same discretisation (its own root finder, from the
    # direct method's seed), and with a fine Gauss-Legendre solve (8 x 64 steps)
    # to the discretisation error of 32 Tsit5 steps.
    _, sol, mpc = setup
    t = 0.3
    x = np.asarray(sol.states(jnp.asarray([t]))[0, :5]) + np.array(
        [0.01, -0.02, 0.03, 0.05, -0.04])
    plan = mpc.resolve(t, x[:3], x[3:], sol)
    assert bool(plan.converged)
    np.testing.assert_allclose(np.asarray(plan.ts), t + 0.7 * np.arange(5) / 4,
                               rtol=0, atol=1e-15)
    same = tdstar.solve(_bvp(t, x), **CONFIG)
    p, p_same = np.asarray(plan.zs[0, 5:]), np.asarray(same.zs[0, 5:])
    np.testing.assert_allclose(p, p_same, rtol=1e-9, atol=0)
    np.testing.assert_allclose(float(plan.cost), float(same.cost), rtol=1e-10)
    fine = tdstar.solve(_bvp(t, x), guess=same, **FINE)
    np.testing.assert_allclose(p, np.asarray(fine.zs[0, 5:]), rtol=2e-6, atol=0)
    # Warm from its own answer: converged at once.
    again = mpc.resolve(t, x[:3], x[3:], plan)
    assert int(again.iterations) <= 1


def test_loop_exact_model_reproduces_open_loop(setup, runs):
    # No disturbance and the exact model: the loop follows the open-loop optimum,
    # re-solves converging at once (1-2 corrections), and ends at the target with
    # its cost (the discretisation of 32 Tsit5 steps and the plant's 1e-10).
    _, sol, mpc = setup
    run, _ = runs
    assert bool(np.all(np.asarray(run.converged)))
    assert int(np.max(np.asarray(run.iterations))) <= 2
    np.testing.assert_allclose(np.asarray(run.resolve_ts), 0.05 * np.arange(19),
                               atol=1e-15)
    assert np.linalg.norm(_state(run, -1) - END) < 1e-5
    np.testing.assert_allclose(float(run.cost), float(sol.cost), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(run.plan_costs[0]), float(sol.cost),
                               rtol=1e-6)
    assert float(run.ts[-1]) == 1.0
    assert np.all(np.diff(np.asarray(run.ts)) > 0)


def test_loop_resolves_agree_with_solve(runs):
    # Each re-solve of the disturbed loop, from the state the loop measured, is
    # tdstar.solve's answer from that state (same discretisation).
    _, run = runs
    for k in (3, 12, 18):
        t = float(run.resolve_ts[k])
        i = int(np.argmin(np.abs(np.asarray(run.ts) - t)))
        assert abs(float(run.ts[i]) - t) < 1e-14
        x = _state(run, i)
        ref = tdstar.solve(_bvp(t, x), **CONFIG)
        np.testing.assert_allclose(np.asarray(run.plans[k, 0, :5]), x, atol=1e-14)
        np.testing.assert_allclose(np.asarray(run.plans[k, 0, 5:]),
                                   np.asarray(ref.zs[0, 5:]), rtol=1e-8)


def test_loop_under_disturbance(setup, runs):
    # Under a persistent force the open loop misses by 3.4 (examples/
    # sleigh_receding_horizon.py); the loop ends within 1e-2 at a cost within 5%
    # of the open-loop optimum.
    _, sol, _ = setup
    _, run = runs
    assert bool(np.all(np.asarray(run.converged)))
    assert np.linalg.norm(_state(run, -1) - END) < 1e-2
    assert 1.0 < float(run.cost) / float(sol.cost) < 1.05
    # The controller's output, without the disturbance.
    assert run.u.shape == (run.ts.shape[0], 2)


def test_bad_arguments(setup):
    bvp, sol, mpc = setup
    with pytest.raises(ValueError, match="`dt`"):
        tdstar.RecedingHorizon(bvp, 0.95, min_horizon=0.1)
    with pytest.raises(ValueError, match="`dt`"):
        tdstar.RecedingHorizon(bvp, -0.1)
    with pytest.raises(ValueError, match="`final`"):
        tdstar.RecedingHorizon(bvp, 0.05, final="hold")
    with pytest.raises(ValueError, match="`bvp`"):
        tdstar.RecedingHorizon(tdstar.BVP(bvp.problem, 0.0, tdstar.FreeTime(1.0),
                                          bvp.start, bvp.end), 0.05)
    with pytest.raises(ValueError, match="`bvp.start`"):
        tdstar.RecedingHorizon(tdstar.BVP(bvp.problem, 0.0, 1.0,
                                          tdstar.Fixed(q=np.zeros(3)), bvp.end), 0.05)
    with pytest.raises(ValueError, match="`mpc`"):
        tdstar.receding_horizon(bvp, sol)
    with pytest.raises(ValueError, match="`disturbance`"):
        tdstar.receding_horizon(mpc, sol, disturbance=np.zeros(3))
    with pytest.raises(ValueError, match="`q0`"):
        tdstar.receding_horizon(mpc, sol, q0=np.zeros(2))
    with pytest.raises(ValueError, match="`t`, `q`, `y`"):
        mpc.resolve(0.1, np.zeros(2), np.zeros(2), sol)
    with pytest.raises(ValueError, match="`plan`"):
        mpc.resolve(0.1, np.zeros(3), np.zeros(2), sol.zs)
    with pytest.raises(ValueError, match="`points`"):
        tdstar.receding_horizon(mpc, sol, points=0)

