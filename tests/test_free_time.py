"""Free final time (`tdstar.FreeTime`): the horizon as a shooting unknown with the
maximum principle's condition `H(z(t1)) = 0`.

Expected values come from a closed form (the double integrator's energy-time
trade-off), scipy's collocation solver with the horizon as an unknown parameter (the
Chaplygin sleigh), and plain autodiff of the shooting residual (the Jacobian's column
for the horizon).

The double integrator q' = y, y' = u from rest at 0 to rest at d, cost
int_0^T (c + u^2/2) dt, T free. For a fixed T the energy optimum has u linear in t,
u = a + b t; the end conditions int_0^T u = 0 and int_0^T (T - t) u dt = d give
u = (6 d / T^2)(1 - 2 t / T) and int_0^T u^2/2 dt = 6 d^2 / T^3, so the fixed-horizon
optimum is J(T) = c T + 6 d^2 / T^3. dJ/dT = c - 18 d^2 / T^4 = 0 gives
T* = (18 d^2 / c)^(1/4), and J* = c T* + (6 d^2 / T*^4) T* = c T* + c T* / 3 =
4 c T* / 3. Then dT*/dc = -T* / (4 c), and by the envelope theorem dJ*/dc =
int_0^T* 1 dt = T* (also d(4 c T*/3)/dc = 4 T*/3 - T*/3). The extremal's position
is the cubic x(t) = d (3 s^2 - 2 s^3), s = t / T*. Gauss-Legendre with 3 stages
(order 6) integrates this polynomial extremal (degree <= 3) and the quadratic running
cost exactly, so every error is round-off.
"""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
from helpers import lower_right_path, sleigh_H, sleigh_rhs

import tdstar
from tdstar._bvp.guess import prepare_guess
from tdstar._shooting.shooting import plain_residual, Shooting, shooting_residual


D = 1.5
CS = np.array([1.0, 1.5, 2.0, 3.0])


def closed_form_T(c):
    return (18 * D**2 / c) ** 0.25


def metric(q, args):
    return jnp.eye(1)


def basis(q, args):
    return jnp.eye(1)


def energy_time_cost(q, y, u, args):
    return args["c"] + jnp.sum(u**2) / 2


def double_integrator_bvp(t1):
    # q in R, D = TQ with rho = 1 (y = qdot), metric 1: the force control is u = ydot.
    system = tdstar.NonholonomicSystem(metric, basis, nq=1, ny=1)
    problem = tdstar.OptimalControlProblem(system, energy_time_cost, quadratic=True)
    return tdstar.BVP(problem, 0.0, t1, tdstar.Fixed(q=[0.0], y=[0.0]),
                      tdstar.Fixed(q=[D], y=[0.0]))


def hand_written_H(q, y, pq, py, args):
    # tdstar's H = pq rho y + py ydot - L, maximised over u = ydot: u = py, and the
    # constant c of the cost enters as -c.
    return pq[0] * y[0] + py[0] ** 2 / 2 - args["c"]


SEGMENTS, STEPS = 4, 2


@pytest.fixture(scope="module")
def di():
    """The double integrator with free T from the default seed: `tdstar.direct` with
    the horizon free too, from the FreeTime guess 2.0 (T* = 2.52 at c = 1)."""
    bvp = double_integrator_bvp(tdstar.FreeTime(2.0))
    sol = tdstar.solve(bvp, {"c": 1.0}, segments=SEGMENTS, steps=STEPS)
    return bvp, sol


def test_double_integrator_closed_form(di):
    bvp, sol = di
    T = closed_form_T(1.0)
    assert bool(sol.converged)
    # Round-off only (GL3 is exact here): measured 0 to 4e-16.
    assert abs(float(sol.t1) - T) < 1e-10
    assert abs(float(sol.cost) - 4 * T / 3) < 1e-10
    np.testing.assert_allclose(np.asarray(sol.ts),
                               T * np.arange(SEGMENTS + 1) / SEGMENTS, rtol=0,
                               atol=1e-12)
    # The condition imposed, and (H autonomous) H = 0 all along the extremal.
    ts = jnp.linspace(0.0, T, 7)
    H = jax.vmap(lambda z: bvp.hamiltonian(z, sol.args))(sol.states(ts))
    assert float(jnp.max(jnp.abs(H))) < 1e-10
    # `evaluate` takes physical times: the cubic x(t) = D (3 s^2 - 2 s^3), s = t/T.
    q, y, _, _ = sol.evaluate(ts)
    s = np.asarray(ts) / T
    np.testing.assert_allclose(np.asarray(q[:, 0]), D * (3 * s**2 - 2 * s**3),
                               rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(y[:, 0]), D * (6 * s - 6 * s**2) / T,
                               rtol=0, atol=1e-10)


def test_a_second_solve_from_nothing_compiles_nothing(di, caplog):
    # The seed is `tdstar.direct` on a copy of the BVP made at every call (once a
    # fixed-horizon copy by `eqx.tree_at`): the second call must reuse the first
    # one's programs (it once compiled the direct solve again at every call, 4 s
    # each on the sleigh).
    bvp, _ = di
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        sol = tdstar.solve(bvp, {"c": 1.5}, segments=SEGMENTS, steps=STEPS)
    compiled = [r.getMessage() for r in caplog.records
                if r.getMessage().startswith("Compiling")]
    assert compiled == []
    assert abs(float(sol.t1) - closed_form_T(1.5)) < 1e-10


def test_hand_written_hamiltonian_is_the_problems(di):
    # The H that docs/free_time.md tells a user to write is the problem's.
    bvp, _ = di
    z = jnp.array([0.3, -0.7, 1.1, 0.4])
    args = {"c": 1.7}
    H = tdstar.Hamiltonian(hand_written_H, 1, 1)
    assert abs(float(H(z, args)) - float(bvp.hamiltonian(z, args))) < 1e-14


@pytest.mark.parametrize("integrator", [tdstar.GaussLegendre(3), tdstar.RungeKutta()],
                         ids=["GL3", "DOP853"])
def test_jacobian_column_for_the_horizon_is_exact(di, integrator):
    # The custom JVP's Jacobian (blocks and the T column from one forward pass)
    # against plain forward-mode autodiff through every flow, at the solution and
    # off it: equal to round-off, so Newton converges quadratically. The blocks come
    # from 2n + 1 tangents each pushed through all segments (`block_jacobian`; at
    # once for the explicit method, a lockstep integrator); plain autodiff pushes
    # every column of the whole residual, (segments - 1) 2n + n + 1 of them.
    bvp, sol = di
    shooting = Shooting(bvp, integrator, STEPS, SEGMENTS)
    u = shooting.unknowns(sol.zs[:-1], sol.t1 - sol.ts[0])
    exact_jacobian = jax.jit(jax.jacfwd(
        lambda v: shooting_residual(v, sol.args, shooting)))
    plain_jacobian = jax.jit(jax.jacfwd(
        lambda v: plain_residual(v, sol.args, shooting)))
    for point in (u, u + 0.1 * jnp.sin(jnp.arange(u.shape[0]))):
        exact, plain = exact_jacobian(point), plain_jacobian(point)
        assert exact.shape == (u.shape[0], u.shape[0])
        np.testing.assert_allclose(np.asarray(exact), np.asarray(plain), rtol=0,
                                   atol=1e-12)
        # The T column is not trivially zero.
        assert float(jnp.max(jnp.abs(exact[:, -1]))) > 0.1


def test_horizon_derivative_by_implicit_differentiation(di):
    bvp, sol = di
    T = closed_form_T(1.0)
    sens = tdstar.sensitivity(bvp, sol)
    # dT*/dc = -T*/(4 c), dJ*/dc = T* (module docstring); measured ~1e-15 relative.
    np.testing.assert_allclose(float(sens.t1["c"]), -T / 4, rtol=1e-8)
    np.testing.assert_allclose(float(sens.cost["c"]), T, rtol=1e-8)


def test_warm_start_carries_the_horizon(di):
    # A Solution as guess brings its own T (the FreeTime guess, 2.0, is then not
    # used): restarted at the optimum, Newton has nothing left to do.
    bvp, sol = di
    again = tdstar.solve(bvp, {"c": 1.0}, guess=sol, segments=SEGMENTS, steps=STEPS)
    assert int(again.iterations) <= 1
    assert abs(float(again.t1) - closed_form_T(1.0)) < 1e-10
    other = tdstar.solve(bvp, {"c": 2.0}, guess=sol, segments=SEGMENTS, steps=STEPS)
    assert abs(float(other.t1) - closed_form_T(2.0)) < 1e-10
    # Onto another segment count: evaluated at the same fractions of its own
    # horizon, t = s_k T*, where the extremal is the closed-form cubic.
    T = closed_form_T(1.0)
    nodes = prepare_guess(bvp, sol, 3)
    s = np.arange(4) / 3
    np.testing.assert_allclose(np.asarray(nodes[:, 0]), D * (3 * s**2 - 2 * s**3),
                               rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(nodes[:, 1]), D * (6 * s - 6 * s**2) / T,
                               rtol=0, atol=1e-10)


def test_bc_with_free_time(di):
    # A hand-written Hamiltonian whose ends come through `bc` (the same conditions
    # as `tdstar.Fixed` gives), from the problem-built solution as guess: the same
    # optimum, with H = 0 added for the horizon.
    _, sol = di
    ham = tdstar.Hamiltonian(hand_written_H, 1, 1)

    def bc(z0, z1, args):
        return jnp.concatenate([z0[:2], z1[:2] - jnp.array([D, 0.0])])

    bvp = tdstar.BVP(ham, 0.0, tdstar.FreeTime(1.0), None, None, bc=bc)
    other = tdstar.solve(bvp, {"c": 1.0}, guess=sol, segments=SEGMENTS, steps=STEPS)
    assert abs(float(other.t1) - closed_form_T(1.0)) < 1e-10
    assert abs(float(other.cost) - 4 * closed_form_T(1.0) / 3) < 1e-10


@pytest.mark.parametrize("mode", [tdstar.Continuation(), tdstar.Independent()],
                         ids=["continuation", "independent"])
def test_sweep_over_the_cost_of_time(di, mode):
    bvp, sol = di
    sols = tdstar.sweep(bvp, {"c": jnp.asarray(CS)}, guess=sol, mode=mode,
                        segments=SEGMENTS, steps=STEPS)
    assert bool(jnp.all(sols.converged))
    T = closed_form_T(CS)
    # The sweep's tolerance (ContinuationNewton, 1e-12 on the unknowns) is inside.
    np.testing.assert_allclose(np.asarray(sols.t1), T, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(sols.cost), 4 * CS * T / 3, rtol=0,
                               atol=1e-10)
    np.testing.assert_allclose(np.asarray(sols.ts[:, -1]), T, rtol=0, atol=1e-10)
    if isinstance(mode, tdstar.Continuation):
        sens = tdstar.sensitivity(bvp, sols)
        np.testing.assert_allclose(np.asarray(sens.t1["c"]), -T / (4 * CS),
                                   rtol=1e-8)


# ---------------------------------------------------------------------------------
# The Chaplygin sleigh with free final time against scipy's solve_bvp.
# ---------------------------------------------------------------------------------

SLEIGH_C = 10.0
SLEIGH_START = np.zeros(5)
SLEIGH_END = np.array([1.0, 1.0, 0.0, 0.0, 0.0])


def sleigh_time_cost(q, y, u, args):
    return jnp.sum(u**2) / 2 + args["c"]


@pytest.fixture(scope="module")
def sleigh_scipy():
    """scipy's collocation solver in the rescaled time s in [0, 1], z' = p f(z), the
    horizon the unknown parameter p (from 1), with the condition H(z(1)) - c = 0,
    from the bent path (zero costates) on 41 nodes."""
    s = np.linspace(0.0, 1.0, 41)
    q, y = jax.vmap(lower_right_path)(jnp.asarray(s))
    z = np.concatenate([np.asarray(q), np.asarray(y), np.zeros((41, 5))], axis=1).T

    def conditions(za, zb, p):
        return np.concatenate([za[:5] - SLEIGH_START, zb[:5] - SLEIGH_END,
                               [sleigh_H(zb) - SLEIGH_C]])

    ref = scipy.integrate.solve_bvp(lambda s, z, p: p[0] * sleigh_rhs(z), conditions,
                                    s, z, p=[1.0], tol=1e-10, max_nodes=100000)
    assert ref.status == 0, ref.message
    T = float(ref.p[0])

    def running_cost(s):
        z = ref.sol(s)
        return (z[9] ** 2 + (z[8] / 0.1) ** 2) / 2 + SLEIGH_C  # u1 = m p2, u2 = J p1/b

    cost = T * scipy.integrate.quad(running_cost, 0.0, 1.0, epsabs=1e-13,
                                    epsrel=1e-13, limit=500)[0]
    return T, cost


@pytest.mark.slow
def test_sleigh_free_time_agrees_with_scipy(sleigh_scipy):
    T_ref, cost_ref = sleigh_scipy
    system = tdstar.chaplygin_sleigh_problem().system
    problem = tdstar.OptimalControlProblem(system, sleigh_time_cost, quadratic=True)
    bvp = tdstar.BVP(problem, 0.0, tdstar.FreeTime(1.0),
                     tdstar.Fixed(q=SLEIGH_START[:3], y=SLEIGH_START[3:]),
                     tdstar.Fixed(q=SLEIGH_END[:3], y=SLEIGH_END[3:]))
    sol = tdstar.solve(bvp, {"c": SLEIGH_C}, steps=16)
    # scipy at tol 1e-10 (4205 nodes) and 8 x 16 GL3 steps: measured 3e-13 in T,
    # 8e-13 in the cost (T = 1.44539, J = 19.2719).
    np.testing.assert_allclose(float(sol.t1), T_ref, rtol=1e-9)
    np.testing.assert_allclose(float(sol.cost), cost_ref, rtol=1e-9)
    assert abs(float(bvp.hamiltonian(sol.zs[-1], sol.args))) < 1e-10
    # Time rescaling: the sleigh's rest-to-rest energy scales as T^-3 (y ~ 1/T,
    # u ~ 1/T^2), so its J(T) = c T + E / T^3 has the double integrator's form and
    # J* = 4 c T*/3 too.
    np.testing.assert_allclose(float(sol.cost), 4 * SLEIGH_C * float(sol.t1) / 3,
                               rtol=1e-10)


# ---------------------------------------------------------------------------------
# Bad input.
# ---------------------------------------------------------------------------------


@pytest.mark.parametrize("guess", [0.0, -1.0, np.nan, np.inf, 0])
def test_free_time_guess_must_be_positive_and_finite(guess):
    with pytest.raises(ValueError, match="`guess`"):
        tdstar.FreeTime(guess)


def test_free_time_guess_must_be_a_scalar():
    with pytest.raises(ValueError, match="`guess` must be a scalar"):
        tdstar.FreeTime([1.0, 2.0])


def test_direct_with_a_free_time_closed_form(di):
    # The midpoint transcription of the energy-time double integrator, T free. On a
    # fixed horizon its optimum costs E_N(T) = 6 D^2 / (T^3 (1 - 1/N^2)):
    # test_direct.py's 6 / (1 - h^2) at T = D = 1, scaled (u = D x''/T^2; the
    # transcription is covariant under t = T s, h = T/N). So J_N(T) = c T + E_N(T)
    # is stationary at T_N = T* (1 - 1/N^2)^(-1/4), where J_N = 4 c T_N / 3: order 2
    # towards T* (at N = 64, the default seed's node count for 4 segments, whose
    # compiled program it shares: T_N - T* = 1.5e-4).
    bvp, _ = di
    N = 64
    sol = tdstar.direct(bvp, {"c": 1.0}, nodes=N)
    T_N = closed_form_T(1.0) * (1 - 1 / N**2) ** -0.25
    assert bool(sol.converged)
    assert abs(float(sol.ts[-1] - sol.ts[0]) - T_N) < 1e-10
    assert abs(float(sol.cost) - 4 * T_N / 3) < 1e-10
    np.testing.assert_allclose(np.asarray(sol.ts), T_N * np.arange(N + 1) / N,
                               rtol=0, atol=1e-10)


def test_direct_gauss_with_a_free_time_is_exact():
    # With GaussLegendre(2) the fixed-horizon optimum is the continuous one
    # (tests/test_direct.py: the Gauss step is exact on the double integrator), so
    # E_N(T) = 6 D^2 / T^3 at any N and the free horizon is T* itself, J = 4 c T*/3:
    # the border of the KKT matrix by T with the stage slopes among the unknowns.
    # (At the default tol, 1e-11 on the KKT residual, T stops 1.7e-11 off: the
    # tolerance asked for here takes one more step, to round-off.)
    bvp = double_integrator_bvp(tdstar.FreeTime(2.0))
    sol = tdstar.direct(bvp, {"c": 1.0}, nodes=8, integrator=tdstar.GaussLegendre(2),
                        tol=1e-13)
    T = closed_form_T(1.0)
    assert bool(sol.converged)
    assert abs(float(sol.ts[-1] - sol.ts[0]) - T) < 1e-12
    assert abs(float(sol.cost) - 4 * T / 3) < 1e-12


@pytest.mark.parametrize("stages", [1, 2])
def test_direct_searches_the_horizon_along_the_path(stages):
    # `direct` with a free final time first moves the FreeTime guess to the best
    # horizon for the path it starts from (`_search_horizon`, src/tdstar/_direct/).
    # Along the cubic rest-to-rest path the cost is J(T) = c T + 6 D^2 / T^3 (up to
    # the transcription's O(h^2)), minimal at the closed form T* itself: from a
    # guess 3.2x too short, the search lands within 1% of T* (measured 0.72% with
    # either transcription on 16 intervals: the parabola's error on the grid of
    # ratio 2^(1/4), whose points nearest T* are 6-10% off; without the parabola
    # the test fails). With a fixed end velocity that is not zero the
    # rescaled path would leave it: the guess is kept.
    from tdstar._direct import direct as _direct, iteration as _iteration

    def cubic(t, T0=0.8):
        s = t / T0
        return jnp.array([D * (3 * s**2 - 2 * s**3)])

    def searched(end_velocity):
        system = tdstar.NonholonomicSystem(metric, basis, nq=1, ny=1)
        problem = tdstar.OptimalControlProblem(system, energy_time_cost,
                                               quadratic=True)
        bvp = tdstar.BVP(problem, 0.0, tdstar.FreeTime(0.8),
                         tdstar.Fixed(q=[0.0], y=[0.0]),
                         tdstar.Fixed(q=[D], y=[end_velocity]))
        args = {"c": jnp.asarray(1.0)}
        disc, ts = _direct._discrete(bvp, 16, stages, None)
        X = _direct._initial_states(disc, *_direct._path_arrays(disc, cubic, ts, args),
                                    args)
        Z = _direct._initial_slopes(disc, X)

        @jax.jit
        def run(X, Z):
            X, Z = _iteration._project(disc, X, Z, args)
            return _iteration._search_horizon(disc, X, Z, args)[2]

        return float(run(X, Z))

    assert abs(searched(0.0) / closed_form_T(1.0) - 1) < 1e-2
    assert searched(0.5) == 0.8


def test_negative_horizon_is_reported(di):
    # Inside jit the FreeTime guess is traced and not checked. The equations have
    # the root T = -(18 d^2/c)^(1/4) too (they depend on T^4), no trajectory forward
    # in time; started near it, from the fixed-horizon extremal of the module
    # docstring on the horizon g < 0 (x = D (3 s^2 - 2 s^3), s = t/g, px = 12 D/g^3,
    # py = u = 6 D (1 - 2 s)/g^2), Newton finds it.
    ham = tdstar.Hamiltonian(hand_written_H, 1, 1)

    def path(t, g):
        s = t / g
        return (jnp.array([D * (3 * s**2 - 2 * s**3)]),
                jnp.array([D * (6 * s - 6 * s**2) / g]),
                jnp.array([12 * D / g**3]), jnp.array([6 * D * (1 - 2 * s) / g**2]))

    @jax.jit
    def result(g):
        bvp = tdstar.BVP(ham, 0.0, tdstar.FreeTime(g), tdstar.Fixed(q=[0.0], y=[0.0]),
                         tdstar.Fixed(q=[D], y=[0.0]))
        sol = tdstar.solve(bvp, {"c": 1.0}, guess=lambda t: path(t, g),
                           segments=SEGMENTS, steps=STEPS, throw=False)
        return sol.result, sol.t1

    res, t1 = result(-2.4)
    assert res == tdstar.RESULTS.nonpositive_horizon
    assert abs(float(t1) + closed_form_T(1.0)) < 1e-8
