"""What is left of issue 35 around state constraints and terminal costs: the entry
points that do not solve a constrained problem say so (`tdstar.sweep` along an
arclength branch or traced, `jax.jit`),
and `tdstar.multi_arc` takes a terminal cost.

The bounded double integrator with a terminal reward (closed form): `x' = v`,
`v' = u`, `|u| <= 1`, from rest at 0, both end components free, minimise
`int u^2 / 2 dt - c x(1)` with `c = 2`. Transversality (tdstar's `H = p.f - L`, so
`p(1) = -dphi/dx`): `p_x = c`, `p_v(1) = 0`, `p_v' = -p_x`, so `p_v = c (1 - t)` and
`u = min(1, c (1 - t))`: at the bound until `t = 1 - 1/c = 1/2`, then `2 (1 - t)`. The
running cost `(1/2)(1/2 + int_{1/2}^1 4 (1 - t)^2 dt) = 1/3`,
`x(1) = int_0^1 (1 - t) u dt = 3/8 + 1/12 = 11/24`, the total `1/3 - 11/12 = -7/12`.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import double_integrator_system as _double_integrator, effort as _effort

import tdstar


C = 2.0
COST = -7.0 / 12.0
SWITCH = 0.5


def _reward(q, y, args):
    return -C * q[0]


def test_multi_arc_with_a_terminal_cost():
    # Before: multi_arc's cost left out the terminal cost (measured 1/3, the running
    # cost alone, for -7/12), though its end conditions had its transversality.
    problem = tdstar.OptimalControlProblem(_double_integrator(), _effort,
                                           quadratic=True, bounds=(-1.0, 1.0))
    bvp = tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed([0.0], [0.0]),
                     tdstar.Fixed(), terminal_cost=_reward)
    clipped = tdstar.solve(bvp, guess="linear", steps=64)
    arcs = tdstar.multi_arc(bvp, clipped)
    assert arcs.structure == ((1,), (0,))
    assert abs(float(arcs.switching_times[0]) - SWITCH) < 1e-12
    assert abs(float(arcs.cost) - COST) < 1e-12
    ts = np.linspace(0.0, 1.0, 11)
    u = np.asarray(arcs.controls(jnp.asarray(ts)))[:, 0]
    assert np.max(np.abs(u - np.minimum(1.0, C * (1 - ts)))) < 1e-12


def _speed_limit(q, y, args):
    return 1.2 - y[0]


@pytest.fixture(scope="module")
def limited():
    # The double integrator from rest at 0 to rest at 1 with v <= 1.2 (the
    # unconstrained optimum reaches 1.5): tests/test_boundary_arcs.py solves it.
    problem = tdstar.OptimalControlProblem(_double_integrator(), _effort,
                                           quadratic=True, constraints=_speed_limit)
    return tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed([0.0], [0.0]),
                      tdstar.Fixed([1.0], [0.0]))


def test_sweep_of_constraints_refuses_what_it_cannot_follow(limited):
    # Before the constrained sweep (tests/test_constrained_sweep.py): tdstar.sweep
    # solved the unconstrained Hamiltonian's problem, with the constraint ignored
    # (silently wrong), then refused constraints outright. Now it solves them point
    # by point; an arclength branch or a traced sweep, which would need one shooting
    # for every point, is refused before anything is solved.
    kappas = {"a": jnp.linspace(0.0, 1.0, 3)}
    with pytest.raises(ValueError, match="constraints"):
        tdstar.sweep(limited, kappas, mode=tdstar.Arclength("a", ds=0.1, max_steps=5))
    with pytest.raises(ValueError, match="jax.jit"):
        jax.jit(lambda a: tdstar.sweep(limited, {"a": a}).costs)(kappas["a"])


@pytest.mark.parametrize("entry", ["solve", "solve_constrained"])
def test_constraints_under_jit_are_refused(limited, entry):
    # Before: a TracerBoolConversionError from inside the seed's schedule.
    fn = getattr(tdstar, entry)
    with pytest.raises(ValueError, match="jax.jit"):
        jax.jit(lambda a: fn(limited, {"a": a}).cost)(1.0)
    with pytest.raises(ValueError, match="jax.jit"):
        jax.jit(lambda: fn(limited).cost)()
