"""Terminal costs `tdstar.BVP(..., terminal_cost=phi)` (issue 35 goal 2): the
transversality condition `p(t1) = -d phi / dx` on the free components of the end
(tdstar.  _bvp.terminal), with a fixed and a free final time, in `tdstar.solve` and
`tdstar.direct`, against LQ closed forms and scipy's solve_bvp.
"""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

import tdstar


# The double integrator x' = v, v' = u, C = u^2 / 2, from (x, v) = (1, 0), the end
# free with phi = k x^2 / 2. Closed form (maximum principle, H = px v + pv u - u^2/2):
# u = pv, px = a constant, pv = a (T - t) (pv(T) = 0: v free, phi free of v), and
# px(T) = a = -k x(T) with x(T) = 1 + a T^3 / 3, so a = -k / (1 + k T^3 / 3), the
# cost a^2 T^3 / 6 + k x(T)^2 / 2 = (k / 2) / (1 + k T^3 / 3).
K, T = 3.0, 1.0
A = -K / (1 + K * T**3 / 3)
J = 0.5 * K / (1 + K * T**3 / 3)


@pytest.fixture(scope="module")
def double_integrator():
    system = tdstar.NonholonomicSystem(lambda q, args: jnp.eye(1),
                                       lambda q, args: jnp.eye(1), nq=1, ny=1)
    problem = tdstar.OptimalControlProblem(
        system, lambda q, y, u, args: 0.5 * jnp.sum(u**2), quadratic=True)
    return tdstar.BVP(problem, 0.0, T, tdstar.Fixed(q=jnp.ones(1), y=jnp.zeros(1)),
                      tdstar.Fixed(), terminal_cost=lambda q, y, args:
                      0.5 * args["k"] * q[0] ** 2)


@pytest.fixture(scope="module")
def lq_solution(double_integrator):
    return tdstar.solve(double_integrator, {"k": K})


def test_double_integrator_closed_form(lq_solution):
    sol = lq_solution
    assert bool(sol.converged)
    # z0 = (x, v, px, pv) = (1, 0, a, a T).
    np.testing.assert_allclose(sol.zs[0], [1.0, 0.0, A, A * T], atol=1e-10)
    # The end: px(T) = -k x(T), pv(T) = 0.
    np.testing.assert_allclose(sol.zs[-1, 2], -K * sol.zs[-1, 0], atol=1e-10)
    np.testing.assert_allclose(sol.zs[-1, 3], 0.0, atol=1e-10)
    # The reported cost includes the terminal cost.
    np.testing.assert_allclose(sol.cost, J, rtol=1e-10)


def test_double_integrator_direct(double_integrator):
    # phi is added to the discrete cost; the costates at the nodes are the discrete
    # Legendre transforms (p_N = -dphi/dx). Gauss collocation with 2 stages on 16
    # intervals is exact for this LQ problem's cubic x (u linear in t), up to the
    # solve's tolerance.
    sol = tdstar.direct(double_integrator, {"k": K}, nodes=16,
                        integrator=tdstar.GaussLegendre(2))
    assert bool(sol.converged)
    np.testing.assert_allclose(sol.zs[0], [1.0, 0.0, A, A * T], atol=1e-9)
    np.testing.assert_allclose(sol.cost, J, rtol=1e-10)


# A single integrator in the plane, q' = u (a kinematic system), C = |u|^2 / 2 + 1,
# phi = k |q - g|^2 / 2, T free: u = p constant, H = |p|^2 / 2 - 1 = 0 so |p| =
# sqrt 2, and p = -k (q(T) - g) along g from q(0) = 0: q(T) = p T gives
# T = (1 - sqrt 2 / k) / sqrt 2 (k > sqrt 2), the cost 2 T + 1 / k.
K_PLANE = 4.0
GOAL = np.array([0.6, 0.8])  # |g| = 1


def test_free_time_kinematic():
    system = tdstar.KinematicSystem(lambda q, args: jnp.eye(2), nq=2, nu=2)
    problem = tdstar.OptimalControlProblem(
        system, lambda q, u, args: 0.5 * u @ u + 1.0, quadratic=True)
    bvp = tdstar.BVP(problem, 0.0, tdstar.FreeTime(0.5), tdstar.Fixed(q=jnp.zeros(2)),
                     tdstar.Fixed(q=None), terminal_cost=lambda q, y, args:
                     0.5 * K_PLANE * jnp.sum((q - GOAL) ** 2))
    sol = tdstar.solve(bvp)
    assert bool(sol.converged)
    t1 = (1 - np.sqrt(2) / K_PLANE) / np.sqrt(2)
    np.testing.assert_allclose(sol.ts[-1], t1, rtol=1e-10)
    np.testing.assert_allclose(sol.zs[0, 2:], np.sqrt(2) * GOAL, atol=1e-10)
    np.testing.assert_allclose(sol.cost, 2 * t1 + 1 / K_PLANE, rtol=1e-10)


def unicycle_basis(q, args):
    return jnp.array([[jnp.cos(q[2]), 0.0], [jnp.sin(q[2]), 0.0], [0.0, 1.0]])


def _unicycle_bvp(end, phi):
    system = tdstar.KinematicSystem(unicycle_basis, nq=3, nu=2)
    problem = tdstar.OptimalControlProblem(
        system, lambda q, u, args: 0.5 * u @ u, quadratic=True)
    return tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=jnp.zeros(3)), end,
                      terminal_cost=phi)


def test_unicycle_against_solve_bvp():
    # The unicycle from the origin, its end free, phi = k |(x, y) - g|^2 / 2 +
    # (theta - pi/2)^2 / 2. Reference: scipy's collocation on Hamilton's equations
    # written by hand, H = (px cos th + py sin th)^2 / 2 + pth^2 / 2, with
    # p(1) = -dphi/dq.
    k, g = 5.0, np.array([1.0, 0.5])

    def phi(q, y, args):
        return 0.5 * k * jnp.sum((q[:2] - g) ** 2) + 0.5 * (q[2] - np.pi / 2) ** 2

    bvp = _unicycle_bvp(tdstar.Fixed(q=None), phi)
    # From rest with zero costates ("linear": the free end takes the start's
    # values): with the terminal cost the end conditions p(1) + k (q(1) - g)
    # have the Jacobian I + k B B^T in p(0) there, regular.
    sol = tdstar.solve(bvp, guess="linear")
    assert bool(sol.converged)

    def rhs(t, s):
        x, y, th, px, py, pth = s
        v = px * np.cos(th) + py * np.sin(th)
        return np.array([v * np.cos(th), v * np.sin(th), pth, 0 * px, 0 * py,
                         -v * (-px * np.sin(th) + py * np.cos(th))])

    def bc(s0, s1):
        return np.concatenate([s0[:3], s1[3:5] + k * (s1[:2] - g),
                               [s1[5] + (s1[2] - np.pi / 2)]])

    ts = np.linspace(0.0, 1.0, 41)
    guess = np.asarray(sol.states(jnp.asarray(ts))).T
    ref = scipy.integrate.solve_bvp(rhs, bc, ts, guess, tol=1e-10, max_nodes=100000)
    assert ref.success
    np.testing.assert_allclose(sol.zs[0], ref.sol(0.0), atol=1e-7)
    np.testing.assert_allclose(sol.zs[-1], ref.sol(1.0), atol=1e-7)


def test_errors(double_integrator):
    problem = double_integrator.problem
    start = tdstar.Fixed(q=jnp.ones(1), y=jnp.zeros(1))
    with pytest.raises(ValueError, match="`terminal_cost` must be a function"):
        tdstar.BVP(problem, 0.0, 1.0, start, tdstar.Fixed(), terminal_cost=1.0)
    with pytest.raises(ValueError, match="`end` fixes every component"):
        tdstar.BVP(problem, 0.0, 1.0, start, tdstar.Fixed(q=jnp.zeros(1),
                                                          y=jnp.zeros(1)),
                   terminal_cost=lambda q, y, args: q[0] ** 2)
    with pytest.raises(ValueError, match="`end` as a `tdstar.Fixed`"):
        tdstar.BVP(problem, 0.0, 1.0, start, None,
                   bc=lambda z0, z1, args: z1[:2],
                   terminal_cost=lambda q, y, args: q[0] ** 2)
    # A terminal cost on a component the end fixes (v here): named, in solve and
    # direct alike.
    bvp = tdstar.BVP(problem, 0.0, 1.0, start, tdstar.Fixed(y=jnp.zeros(1)),
                     terminal_cost=lambda q, y, args: q[0] ** 2 + y[0] ** 2)
    with pytest.raises(ValueError, match=r"depends on y\[0\], which `end` fixes"):
        tdstar.solve(bvp, guess="linear")
    with pytest.raises(ValueError, match=r"depends on y\[0\], which `end` fixes"):
        tdstar.direct(bvp)
    # The second-order test does not take the terminal cost's Hessian: refused.
    with pytest.raises(ValueError, match="with a `terminal_cost`"):
        tdstar.solve(double_integrator, {"k": K}, guess="linear",
                     check_second_order=True)
    with pytest.raises(ValueError, match="must return a real scalar"):
        tdstar.solve(tdstar.BVP(problem, 0.0, 1.0, start, tdstar.Fixed(),
                                terminal_cost=lambda q, y, args: q), guess="linear")
