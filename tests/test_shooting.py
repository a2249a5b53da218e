"""Multiple shooting: closed forms, scipy's collocation solver, the sleigh's closed
form, honesty of converged solutions, failure paths, guesses, save/load."""


import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import (
    CountingH,
    lower_right_path,
    obstacle_problem,
    obstacle_scipy,
    sleigh_closed_form_bvp,
)

import tdstar


DOUBLE_INTEGRATOR = tdstar.Hamiltonian(
    lambda q, y, pq, py, args: jnp.sum(pq * y) + jnp.sum(py**2) / 2, nq=1, ny=1
)
DOGLEG = optx.Dogleg(rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------------------------
# Linear-quadratic closed forms.
# ---------------------------------------------------------------------------------


def test_double_integrator_rest_to_rest():
    # min (1/2) int u^2, x' = v, v' = u, rest at 0 to rest at 1 in unit time:
    # u = 6 - 12 t (x = 3 t^2 - 2 t^3), so cost = (1/2) int (6 - 12 t)^2 = 6, and from
    # H = pq v + py^2 / 2 (u = py): py(0) = u(0) = 6, pq = -u' = 12.
    bvp = tdstar.BVP(DOUBLE_INTEGRATOR, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0]),
                     tdstar.Fixed(q=[1.0], y=[0.0]))
    sol = tdstar.solve(bvp)
    assert bool(sol.converged)
    np.testing.assert_allclose(sol.zs[0, 2:], [12.0, 6.0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(sol.cost, 6.0, rtol=0, atol=1e-10)
    # Dense output against the closed form.
    ts = jnp.linspace(0.0, 1.0, 7)
    q, y, pq, py = sol.evaluate(ts)
    np.testing.assert_allclose(q[:, 0], 3 * ts**2 - 2 * ts**3, atol=1e-12)
    np.testing.assert_allclose(py[:, 0], 6 - 12 * ts, atol=1e-12)


@pytest.mark.parametrize("spelling", ["y=None", "free_y"])
def test_double_integrator_free_end_velocity(spelling):
    # v(1) free: transversality py(1) = 0, so u = py = pq (1 - t), x(1) = pq / 3 = 1:
    # pq = 3, py(0) = 3, cost (1/2) int 9 (1 - t)^2 = 3/2, and v(1) = 3/2.
    end = (tdstar.Fixed(q=[1.0]) if spelling == "y=None"
           else tdstar.Fixed(q=[1.0], y=[123.0], free_y=[0]))
    bvp = tdstar.BVP(DOUBLE_INTEGRATOR, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0]), end)
    sol = tdstar.solve(bvp)
    np.testing.assert_allclose(sol.zs[0, 2:], [3.0, 3.0], atol=1e-10)
    np.testing.assert_allclose(sol.cost, 1.5, atol=1e-10)
    np.testing.assert_allclose(sol.zs[-1, 3], 0.0, atol=1e-10)  # transversality
    np.testing.assert_allclose(sol.zs[-1, 1], 1.5, atol=1e-10)


def test_general_boundary_conditions_escape_hatch():
    # The rest-to-rest problem once more, every condition through `bc`.
    def bc(z0, z1, args):
        return jnp.array([z0[0], z0[1], z1[0] - 1.0, z1[1]])

    bvp = tdstar.BVP(DOUBLE_INTEGRATOR, 0.0, 1.0, None, None, bc=bc)
    sol = tdstar.solve(bvp, segments=4)
    np.testing.assert_allclose(sol.zs[0], [0.0, 0.0, 12.0, 6.0], atol=1e-10)
    np.testing.assert_allclose(sol.cost, 6.0, atol=1e-10)


def test_condition_count_is_checked():
    with pytest.raises(ValueError, match="give 2 conditions but 2 \\(nq \\+ ny\\) = 4"):
        tdstar.BVP(DOUBLE_INTEGRATOR, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0]), None)
    with pytest.raises(ValueError, match=r"`end.q` must have shape \(1,\)"):
        tdstar.BVP(DOUBLE_INTEGRATOR, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0]),
                   tdstar.Fixed(q=[1.0, 2.0], y=[0.0]))
    with pytest.raises(ValueError, match="`free_y` has index 3, outside 0..0"):
        tdstar.BVP(DOUBLE_INTEGRATOR, 0.0, 1.0,
                   tdstar.Fixed(q=[0.0], y=[0.0], free_y=[3]),
                   tdstar.Fixed(q=[1.0], y=[0.0]))


# ---------------------------------------------------------------------------------
# The paper's obstacle problem against scipy's collocation solver.
# ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def obstacle():
    """The obstacle BVP at kappa = 0.25 on the lower-right branch."""
    bvp = obstacle_problem()
    sol = tdstar.solve(bvp, {"kappa": 0.25}, guess=lower_right_path,
                       root_finder=DOGLEG)
    return bvp, sol


@pytest.fixture(scope="module")
def fine(obstacle):
    """The same extremal on 8 segments x 32 GL3 steps (discretisation error ~1e-11),
    named: the default Tsit5 on 32 steps leaves ~1e-9 in the end conditions."""
    bvp, coarse = obstacle
    return tdstar.solve(bvp, {"kappa": 0.25}, guess=coarse,
                        integrator=tdstar.GaussLegendre(3), steps=32)


@pytest.mark.slow
def test_obstacle_agrees_with_scipy_collocation(obstacle):
    _, sol = obstacle
    # scipy from the same kind of guess (the bent path, zero costates), not from ours.
    t = np.linspace(0.0, 1.0, 41)
    q, y = jax.vmap(lower_right_path)(jnp.asarray(t))
    z = np.concatenate([np.asarray(q), np.asarray(y), np.zeros((41, 5))], axis=1).T
    ref, ref_cost = obstacle_scipy(0.25, t, z, tol=1e-9)
    assert ref.status == 0, ref.message
    np.testing.assert_allclose(float(sol.cost), ref_cost, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(sol.zs[0, 5:]), ref.y[5:, 0], rtol=1e-6)
    # The paper's printed cost (section 3.3), reproduced to 0.3% with b = 0.1.
    assert abs(float(sol.cost) - 17.0242) / 17.0242 < 3e-3


def test_converged_solution_is_honest(obstacle, fine):
    # Re-integrate the reported initial state with another integrator (diffrax Dopri8
    # at 1e-13): the end conditions hold to the discretisation error (measured
    # 7.9e-8 with 8 x 8 GL3 steps, 4.1e-8 with the default 8 x 16 Tsit5 steps,
    # 1.3e-11 with the 8 x 32 GL3 steps here, 4^6 times less than on 8), and the
    # reported shooting residual is at round-off.
    bvp, _ = obstacle
    sol = fine
    assert float(sol.residual) < 1e-12
    z1 = tdstar.flow(bvp.hamiltonian, sol.zs[0], 0.0, 1.0, sol.args,
                     integrator=tdstar.Adaptive(dfx.Dopri8(), rtol=1e-13, atol=1e-13))
    np.testing.assert_allclose(z1[:5], [1.0, 1.0, 0.0, 0.0, 0.0], rtol=0, atol=1e-10)
    # Dense output against the same independent integration.
    ts = jnp.array([0.13, 0.5, 0.77])
    zs = tdstar.flow(bvp.hamiltonian, sol.zs[0], 0.0, ts, sol.args,
                     integrator=tdstar.Adaptive(dfx.Dopri8(), rtol=1e-13, atol=1e-13))
    np.testing.assert_allclose(sol.states(ts), zs, rtol=1e-10, atol=1e-10)
    # The solution's nodes are where `evaluate` says they are.
    np.testing.assert_allclose(sol.states(sol.ts), sol.zs, rtol=0, atol=1e-13)


def test_cost_is_the_integral_of_the_running_cost(obstacle, fine):
    # Independent quadrature of (u1^2 + u2^2)/2 + kappa/(2 r^2) along the dense output
    # (Gauss-Legendre, 64 nodes per node interval), on the fine solution so that the
    # dense output's own error (~1e-11) does not dominate.
    sol = fine
    x, w = np.polynomial.legendre.leggauss(64)
    total = 0.0
    for a, b in zip(np.asarray(sol.ts[:-1]), np.asarray(sol.ts[1:])):
        t = (a + b) / 2 + (b - a) / 2 * x
        z = np.asarray(sol.states(jnp.asarray(t)))
        p1, p2 = z[:, 8], z[:, 9]
        r2 = (z[:, 0] - 0.5) ** 2 + (z[:, 1] - 0.5) ** 2
        L = ((p2) ** 2 + (p1 / 0.1) ** 2) / 2 + 0.25 / (2 * r2)
        total += (b - a) / 2 * np.sum(w * L)
    np.testing.assert_allclose(float(sol.cost), total, rtol=1e-11)
    # The default (8 x 16 Tsit5 steps) cost is within 1e-9 of it (measured 6e-11
    # against scipy's cost, tests/scipy_references.py).
    np.testing.assert_allclose(float(obstacle[1].cost), total, rtol=1e-9)


def test_new_kappa_reuses_the_compiled_solve(obstacle):
    bvp, sol = obstacle
    counting = CountingH(bvp.hamiltonian.H)
    bvp = eqx.tree_at(lambda b: b.hamiltonian.H, bvp, counting)
    warm = tdstar.solve(bvp, {"kappa": 0.26}, guess=sol)
    calls = counting.calls  # the first solve traced (and compiled) once
    warm2 = tdstar.solve(bvp, {"kappa": 0.27}, guess=warm)
    assert counting.calls == calls > 0  # the second reused it: H not even called
    # (Iterations count the default's chord steps, one residual each: measured 9,
    # where Newton's Jacobian at every step takes 4.)
    assert bool(warm2.converged) and int(warm2.iterations) <= 12
    assert float(warm2.cost) > float(warm.cost) > float(sol.cost)


def test_solve_is_jittable(obstacle):
    bvp, sol = obstacle

    @jax.jit
    def cost(kappa):
        return tdstar.solve(bvp, {"kappa": kappa}, guess=sol).cost

    np.testing.assert_allclose(cost(0.25), sol.cost, rtol=1e-12)


# ---------------------------------------------------------------------------------
# The closed form of section 3.2 as a boundary-value problem.
# ---------------------------------------------------------------------------------


def test_sleigh_closed_form_costates_are_recovered():
    # With p_x = p_y = 0 the sleigh's extremals are known in closed form (section
    # 3.2; see test_symplectic.py): take the end state from it, and `solve` must
    # return the costates that generated it.
    bvp, costates = sleigh_closed_form_bvp()
    sol = tdstar.solve(bvp)
    np.testing.assert_allclose(sol.zs[0, 5:], costates, rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------
# Failures and bad input.
# ---------------------------------------------------------------------------------


def test_too_few_iterations_is_reported_and_raised(obstacle):
    bvp, _ = obstacle
    sol = tdstar.solve(bvp, {"kappa": 0.25}, guess=lower_right_path,
                       root_finder=DOGLEG, max_steps=3, throw=False)
    assert not bool(sol.converged)
    assert sol.result == tdstar.RESULTS.shooting_max_steps
    with pytest.raises(tdstar.ShootingError,
                       match=r"(?s)max_steps.*Residual reached: .* after 3 iterations"
                             r".*more `segments`"):
        tdstar.solve(bvp, {"kappa": 0.25}, guess=lower_right_path,
                     root_finder=DOGLEG, max_steps=3)


def test_path_through_the_obstacle_centre_is_nonfinite_not_converged(obstacle):
    # The default guess is the straight line (0,0) -> (1,1); with an even number of
    # segments a node sits exactly on the obstacle centre, where H is singular.
    bvp, _ = obstacle
    sol = tdstar.solve(bvp, {"kappa": 0.25}, throw=False)
    assert not bool(sol.converged)
    assert sol.result == tdstar.RESULTS.nonfinite_state
    with pytest.raises(tdstar.ShootingError, match="non-finite"):
        tdstar.solve(bvp, {"kappa": 0.25})


def test_bad_guesses_and_arguments(obstacle):
    bvp, sol = obstacle
    with pytest.raises(ValueError, match=r"shape \(segments \+ 1, 2 \(nq \+ ny\)\) = "
                                         r"\(9, 10\); got shape \(9, 8\)"):
        tdstar.solve(bvp, {"kappa": 0.25}, guess=np.zeros((9, 8)))
    with pytest.raises(ValueError, match=r"must return y of shape \(2,\)"):
        tdstar.solve(bvp, {"kappa": 0.25},
                     guess=lambda t: (jnp.zeros(3), jnp.zeros(3)))
    with pytest.raises(ValueError, match="must map t to `\\(q, y\\)`"):
        tdstar.solve(bvp, {"kappa": 0.25}, guess=lambda t: jnp.zeros(10))
    with pytest.raises(ValueError, match="`segments` must be a positive int"):
        tdstar.solve(bvp, {"kappa": 0.25}, segments=0)
    with pytest.raises(ValueError, match="`bvp` must be a `tdstar.BVP`"):
        tdstar.solve(bvp.hamiltonian)


# ---------------------------------------------------------------------------------
# Guesses, warm starts, save and load.
# ---------------------------------------------------------------------------------


def test_warm_start_onto_another_grid_and_from_arrays(obstacle):
    bvp, sol = obstacle
    # A previous Solution on 8 segments warm-starts a solve on 4, on the same step
    # (twice the default 16 per segment): the same discrete extremal.
    other = tdstar.solve(bvp, {"kappa": 0.25}, guess=sol, segments=4, steps=32)
    assert bool(other.converged) and int(other.iterations) <= 3
    np.testing.assert_allclose(other.cost, sol.cost, rtol=1e-9)
    # Node states as an array, and a full-state path, give the same solution.
    again = tdstar.solve(bvp, {"kappa": 0.25}, guess=np.asarray(sol.zs))
    np.testing.assert_allclose(again.zs, sol.zs, rtol=0, atol=1e-9)
    path = lambda t: tdstar.chaplygin_obstacle().split(sol.states(t))  # noqa: E731
    again = tdstar.solve(bvp, {"kappa": 0.25}, guess=path)
    np.testing.assert_allclose(again.zs, sol.zs, rtol=0, atol=1e-9)


def test_save_load_roundtrip(obstacle, tmp_path):
    bvp, sol = obstacle
    path = tmp_path / "sol.npz"
    sol.save(path)
    loaded = tdstar.load(path, bvp.hamiltonian)
    for name in ("converged", "iterations", "residual", "cost", "ts", "zs"):
        assert np.array_equal(np.asarray(getattr(loaded, name)),
                              np.asarray(getattr(sol, name))), name
    assert loaded.result == sol.result
    assert np.array_equal(np.asarray(loaded.args["kappa"]),
                          np.asarray(sol.args["kappa"]))
    assert loaded.integrator == sol.integrator and loaded.steps == sol.steps
    np.testing.assert_array_equal(loaded.states(0.3), sol.states(0.3))
    # Without the Hamiltonian it still warm-starts on the same grid.
    bare = tdstar.load(path)
    warm = tdstar.solve(bvp, {"kappa": 0.25}, guess=bare)
    assert int(warm.iterations) <= 2
    with pytest.raises(ValueError, match="has no Hamiltonian"):
        bare.evaluate(0.5)


# The derivative of the cost and the costates in kappa through `solve` (optimistix's
# implicit adjoint) against central differences: tests/test_sweeps.py,
# test_grad_and_jacfwd_through_solve and test_dcost_dkappa_against_finite_differences_
# and_the_envelope.


# ---------------------------------------------------------------------------------
# The helper that the residual's JVP rule binds its flows with.
# ---------------------------------------------------------------------------------


@pytest.mark.user_xla
def test_bound_whole_changes_no_derivative():
    """`tdstar._core.tracing.bound_whole` only changes how `jax.linearize` traces: every
    derivative of a wrapped function with a loop (first and second order, forward and
    reverse, linearize, in both arguments) is that of the function itself, exactly."""
    from tdstar._core.tracing import bound_whole

    def fn(x, a):
        def body(c, _):
            return jnp.sin(c) * a + 0.1 * c**2, None

        return jax.lax.scan(body, x, None, length=5)[0]

    def wrapped(x, a):
        return bound_whole(fn, x, a)

    x, a = jnp.array([0.3, -0.2]), jnp.asarray(1.3)
    for transform in (jax.jacfwd, jax.jacrev, jax.hessian):
        got = jax.tree.leaves(transform(wrapped, argnums=(0, 1))(x, a))
        want = jax.tree.leaves(transform(fn, argnums=(0, 1))(x, a))
        assert len(got) == len(want) > 0
        for f, g in zip(got, want):
            np.testing.assert_array_equal(np.asarray(f), np.asarray(g))
    out, lin = jax.linearize(lambda y: wrapped(y, a), x)
    _, tangent = jax.jvp(lambda y: fn(y, a), (x,), (x,))
    np.testing.assert_array_equal(np.asarray(out), np.asarray(fn(x, a)))
    np.testing.assert_array_equal(np.asarray(lin(x)), np.asarray(tangent))


# ---------------------------------------------------------------------------------
# Trust regions at the round-off floor (src/tdstar/_core/round_off.py).
# ---------------------------------------------------------------------------------


def test_trust_region_stops_on_a_rejection_at_round_off():
    from tdstar._core.round_off import stop_at_round_off

    dogleg = optx.Dogleg(rtol=1e-10, atol=1e-10)
    solver = stop_at_round_off(dogleg)
    # Other root finders are passed through as they are.
    for other in (optx.Newton(rtol=1e-8, atol=1e-8), tdstar.ContinuationNewton()):
        assert stop_at_round_off(other) is other

    def fn(y, args):
        return y**2 - 2.0, None

    y = jnp.array([1.0, 3.0])
    f_struct = jax.ShapeDtypeStruct((2,), y.dtype)
    state = solver.init(fn, y, None, {}, f_struct, None, frozenset())

    def at(rejected_steps, residual):
        s = eqx.tree_at(lambda s: s.num_steps_since_acceptance, state,
                        jnp.asarray(rejected_steps))
        return eqx.tree_at(lambda s: s.f_info.residual, s, jnp.asarray(residual))

    def stops(s):
        done, _ = solver.terminate(fn, y, None, {}, s, frozenset())
        return bool(done)

    # A rejected step with the accepted point's residual below atol (1e-10, max
    # norm) ends the solve; not with a residual above it, nor after an accepted
    # step (Dogleg's own Cauchy test decides then: not yet, at its initial state).
    assert stops(at(1, [3e-15, -1e-14]))
    assert not stops(at(1, [3e-15, 2e-10]))
    assert not stops(at(0, [3e-15, -1e-14]))
    # And the wrapped solver finds the same root as Dogleg itself.
    ours = optx.root_find(fn, solver, y, has_aux=True)
    theirs = optx.root_find(fn, dogleg, y, has_aux=True)
    np.testing.assert_allclose(ours.value, np.sqrt(2.0) * np.ones(2), rtol=1e-12)
    np.testing.assert_allclose(ours.value, theirs.value, rtol=1e-12)
