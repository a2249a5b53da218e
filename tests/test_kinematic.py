"""Kinematic systems `qdot = basis(q) u` (`ny = 0`, issue 35 goal 1) against closed
forms: the Heisenberg group's sub-Riemannian geodesics and their conjugate times,
the unicycle's straight lines and turns in place, a bounded integrator.

Heisenberg: `X1 = (1, 0, -y/2)`, `X2 = (0, 1, x/2)`, `C = |u|^2 / 2`, so
`H = (h1^2 + h2^2) / 2` with `h1 = px - y pz / 2`, `h2 = py + x pz / 2`. `pz = omega`
is constant (z is cyclic) and Hamilton's equations give `h1' = -omega h2`,
`h2' = omega h1`: with `c = h1(0) + i h2(0)` (at the origin `c = px + i py`),
`x + i y = c (e^{i omega t} - 1) / (i omega)` (a circle of radius `|c| / omega`, run
once in `2 pi / omega`) and `z = |c|^2 (omega t - sin omega t) / (2 omega^2)`; the
cost is `|c|^2 T / 2`. The Jacobian of the exponential map vanishes where
`sin(tau) (sin(tau) - tau cos(tau)) = 0`, `tau = omega t / 2` (Montgomery, A Tour of
Subriemannian Geometries, section 1.5; Agrachev, Barilari and Boscain, A
Comprehensive Introduction to Sub-Riemannian Geometry, section 4.4.3): the first
conjugate time is `2 pi / |omega|`, the second `2 tau_1 / |omega|` with `tan(tau_1) =
tau_1`, `tau_1 in (pi, 3 pi / 2)`.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import tdstar


def heisenberg_basis(q, args):
    x, y, _ = q
    return jnp.array([[1.0, 0.0], [0.0, 1.0], [-y / 2, x / 2]])


def heisenberg_problem():
    system = tdstar.KinematicSystem(heisenberg_basis, nq=3, nu=2)
    return tdstar.OptimalControlProblem(system, lambda q, u, args: 0.5 * u @ u,
                                        quadratic=True)


def geodesic(t, c, omega):
    """The Heisenberg geodesic from the origin (module docstring)."""
    e = np.exp(1j * omega * t)
    xy = c * (e - 1) / (1j * omega)
    z = abs(c) ** 2 * (omega * t - np.sin(omega * t)) / (2 * omega**2)
    return np.array([xy.real, xy.imag, z])


def geodesic_guess(c, omega):
    def path(t):
        e = jnp.exp(1j * omega * t)
        xy = c * (e - 1) / (1j * omega)
        z = abs(c) ** 2 * (omega * t - jnp.sin(omega * t)) / (2 * omega**2)
        return (jnp.stack([xy.real, xy.imag, z]), jnp.zeros(0),
                jnp.array([c.real, c.imag, omega]), jnp.zeros(0))
    return path


C_SHORT, OMEGA_SHORT, T_SHORT = 0.8 + 0.6j, np.pi, 1.0  # half a circle: a minimum
C_LONG, OMEGA_LONG, T_LONG = 0.8 + 0.6j, 2 * np.pi, 1.5  # past two conjugate times


@pytest.fixture(scope="module")
def heisenberg():
    return heisenberg_problem()


@pytest.fixture(scope="module")
def short_bvp(heisenberg):
    end = geodesic(T_SHORT, C_SHORT, OMEGA_SHORT)
    return tdstar.BVP(heisenberg, 0.0, T_SHORT, tdstar.Fixed(q=jnp.zeros(3)),
                      tdstar.Fixed(q=jnp.asarray(end)))


@pytest.fixture(scope="module")
def short_solution(short_bvp):
    # No guess: the default seed (`tdstar.direct` from the straight line).
    return tdstar.solve(short_bvp, check_second_order=True)


@pytest.fixture(scope="module")
def long_solution(heisenberg):
    end = geodesic(T_LONG, C_LONG, OMEGA_LONG)
    bvp = tdstar.BVP(heisenberg, 0.0, T_LONG, tdstar.Fixed(q=jnp.zeros(3)),
                     tdstar.Fixed(q=jnp.asarray(end)))
    return tdstar.solve(bvp, guess=geodesic_guess(C_LONG, OMEGA_LONG),
                        check_second_order=True)


def test_heisenberg_hamiltonian(heisenberg):
    ham = heisenberg.hamiltonian()
    assert (ham.nq, ham.ny, ham.size) == (3, 0, 6)
    z = jnp.array([0.3, -0.2, 0.5, 1.1, 0.4, -2.0])
    x, y, _, px, py, pz = np.asarray(z)
    h1, h2 = px - y * pz / 2, py + x * pz / 2
    np.testing.assert_allclose(ham(z), 0.5 * (h1**2 + h2**2), rtol=1e-14)
    # qdot = h1 X1 + h2 X2; pqdot = -dH/dq = (-h2 pz / 2, h1 pz / 2, 0).
    field = [h1, h2, (-y * h1 + x * h2) / 2, -h2 * pz / 2, h1 * pz / 2, 0.0]
    np.testing.assert_allclose(ham.vector_field(0.0, z), field, rtol=1e-14,
                               atol=1e-15)
    np.testing.assert_allclose(ham.optimal_controls(z), [h1, h2], rtol=1e-14)
    # A Hamiltonian written by hand with `ny = 0` is accepted too.
    hand = tdstar.Hamiltonian(
        lambda q, y_, pq, py_, args: 0.5 * jnp.sum(
            (heisenberg_basis(q, args).T @ pq) ** 2), nq=3, ny=0)
    np.testing.assert_allclose(hand(z), ham(z), rtol=1e-14)


def test_heisenberg_from_no_guess(short_solution):
    sol = short_solution
    assert bool(sol.converged)
    # The costate at the origin is (Re c, Im c, omega), the cost |c|^2 T / 2
    # (module docstring); the integration's accuracy (GaussLegendre(3)).
    np.testing.assert_allclose(sol.zs[0, 3:], [C_SHORT.real, C_SHORT.imag,
                                               OMEGA_SHORT], atol=1e-8)
    np.testing.assert_allclose(sol.cost, abs(C_SHORT) ** 2 * T_SHORT / 2, rtol=1e-9)
    states = sol.states(jnp.linspace(0.0, T_SHORT, 7))
    expected = np.stack([geodesic(t, C_SHORT, OMEGA_SHORT)
                         for t in np.linspace(0.0, T_SHORT, 7)])
    np.testing.assert_allclose(states[:, :3], expected, atol=1e-8)
    # Half a circle, before the first conjugate time 2 pi / omega = 2: a minimum.
    assert sol.conjugate_times.shape == (0,)
    assert bool(sol.locally_optimal)


def test_heisenberg_conjugate_times(long_solution):
    sol = long_solution
    assert bool(sol.converged)
    np.testing.assert_allclose(sol.zs[0, 3:], [C_LONG.real, C_LONG.imag,
                                               OMEGA_LONG], atol=1e-8)
    tau1 = scipy.optimize.brentq(lambda t: np.tan(t) - t, np.pi + 0.1,
                                 1.5 * np.pi - 1e-9)
    expected = [2 * np.pi / OMEGA_LONG, 2 * tau1 / OMEGA_LONG]  # 1.0, 1.43030
    np.testing.assert_allclose(sol.conjugate_times, expected, atol=1e-6)
    assert not bool(sol.locally_optimal)


def test_heisenberg_direct_gauss(short_bvp):
    # Gauss collocation, 2 stages on 16 intervals (order 4): the costates at the
    # nodes are the continuity multipliers (tdstar._direct.kinematic). Against the
    # closed form to the method's accuracy, O(h^4) with h = 1/16 (measured: 2e-5 in
    # pz, 2e-6 relative in the cost).
    sol = tdstar.direct(short_bvp, nodes=16, integrator=tdstar.GaussLegendre(2))
    assert bool(sol.converged)
    assert sol.zs.shape == (17, 6)
    np.testing.assert_allclose(sol.zs[0, 3:], [C_SHORT.real, C_SHORT.imag,
                                               OMEGA_SHORT], atol=5e-5)
    np.testing.assert_allclose(sol.cost, abs(C_SHORT) ** 2 * T_SHORT / 2, rtol=5e-6)


def unicycle_basis(q, args):
    return jnp.array([[jnp.cos(q[2]), 0.0], [jnp.sin(q[2]), 0.0], [0.0, 1.0]])


@pytest.fixture(scope="module")
def unicycle():
    system = tdstar.KinematicSystem(unicycle_basis, nq=3, nu=2)
    # A weight `c` on the forward speed, swept below.
    return tdstar.OptimalControlProblem(
        system, lambda q, u, args: 0.5 * (args["c"] * u[0] ** 2 + u[1] ** 2),
        quadratic=True)


def test_unicycle_straight_line_sweep(unicycle):
    # Along the x axis at the constant speed L / T: u = (L / T, 0), w = B^T pq =
    # (c u1, u2), so pq = (c L / T, 0, 0) and the cost c L^2 / (2 T).
    L, T = 2.0, 1.0
    bvp = tdstar.BVP(unicycle, 0.0, T, tdstar.Fixed(q=jnp.zeros(3)),
                     tdstar.Fixed(q=jnp.array([L, 0.0, 0.0])))
    cs = jnp.array([1.0, 2.0, 3.0])
    def line(t):
        # The extremal at c = 1. (With zero costates the controls vanish and the
        # shooting Jacobian T B B^T has no y direction: singular.)
        return (jnp.array([L * t / T, 0.0, 0.0]), jnp.zeros(0),
                jnp.array([L / T, 0.0, 0.0]), jnp.zeros(0))

    sol = tdstar.sweep(bvp, {"c": cs}, guess=line)
    assert bool(jnp.all(sol.converged))
    np.testing.assert_allclose(sol.zs[:, 0, 3], cs * L / T, rtol=1e-10)
    np.testing.assert_allclose(sol.zs[:, 0, 4:], 0.0, atol=1e-10)
    np.testing.assert_allclose(sol.cost, cs * L**2 / (2 * T), rtol=1e-10)


def test_unicycle_turn_in_place_free_time(unicycle):
    # A turn in place by phi with C = u2^2 / 2 + 1 (time costs 1) and T free:
    # u2 = phi / T, cost phi^2 / (2 T) + T, least at T = phi / sqrt(2), where
    # H = p_theta^2 / 2 - 1 = 0.
    phi = 1.2
    system = unicycle.system
    problem = tdstar.OptimalControlProblem(
        system, lambda q, u, args: 0.5 * (u[0] ** 2 + u[1] ** 2) + 1.0,
        quadratic=True)
    bvp = tdstar.BVP(problem, 0.0, tdstar.FreeTime(1.0), tdstar.Fixed(q=jnp.zeros(3)),
                     tdstar.Fixed(q=jnp.array([0.0, 0.0, phi])))
    sol = tdstar.solve(bvp)
    assert bool(sol.converged)
    np.testing.assert_allclose(sol.ts[-1], phi / np.sqrt(2), rtol=1e-10)
    np.testing.assert_allclose(sol.zs[0, 3:], [0.0, 0.0, np.sqrt(2)], atol=1e-10)
    np.testing.assert_allclose(sol.cost, np.sqrt(2) * phi, rtol=1e-10)


def test_bounded_integrator_closed_form():
    # qdot = u, |u| <= 1, C = u^2 / 2 + 2 q, q(0) = 0, q(2) = 1. pdot = -dH/dq = 2,
    # u = clip(p): with p(0) = -1, u = 2 t - 1 on [0, 1] and u = 1 on [1, 2]
    # (q = t^2 - t, then t - 1: q(2) = 1), cost 1/6 - 1/3 + 1/2 + 1 = 4/3.
    system = tdstar.KinematicSystem(lambda q, args: jnp.ones((1, 1)), nq=1, nu=1)
    problem = tdstar.OptimalControlProblem(
        system, lambda q, u, args: 0.5 * u[0] ** 2 + 2 * q[0], quadratic=True,
        bounds=(-1.0 * jnp.ones(1), jnp.ones(1)))
    bvp = tdstar.BVP(problem, 0.0, 2.0, tdstar.Fixed(q=jnp.zeros(1)),
                     tdstar.Fixed(q=jnp.ones(1)))
    # From the unbounded extremal (p = 2 t - 3/2, u = p), as the default seed
    # would start, without compiling `tdstar.direct` for it.
    def unbounded(t):
        return (jnp.array([t**2 - 1.5 * t]), jnp.zeros(0), jnp.array([2 * t - 1.5]),
                jnp.zeros(0))

    sol = tdstar.solve(bvp, segments=8, guess=unbounded)
    assert bool(sol.converged)
    np.testing.assert_allclose(sol.zs[0, 1], -1.0, atol=1e-9)
    np.testing.assert_allclose(sol.cost, 4.0 / 3.0, rtol=1e-9)
    u = jax.vmap(lambda z: bvp.hamiltonian.optimal_controls(z))(
        sol.states(jnp.array([0.25, 0.5, 1.5])))
    np.testing.assert_allclose(u[:, 0], [-0.5, 0.0, 1.0], atol=1e-9)
    # tdstar.direct with the bounds: interior-point subproblems (the box's barrier in
    # the cost, down to mu = 1e-4; `tdstar._direct.interior`), within O(mu) and the
    # midpoint rule's O(h^2) of the closed form (measured: 1.4e-3 in the cost).
    seed = tdstar.direct(bvp)
    assert bool(seed.converged)
    np.testing.assert_allclose(seed.cost, 4.0 / 3.0, atol=3e-3)
    np.testing.assert_allclose(seed.zs[0, 1], -1.0, atol=3e-3)
    with pytest.raises(ValueError, match="takes mechanical problems only"):
        tdstar.multi_arc(bvp, guess=sol)


def test_save_and_load(short_solution, short_bvp, tmp_path):
    path = tmp_path / "heisenberg.npz"
    short_solution.save(path)
    loaded = tdstar.load(path, short_bvp.hamiltonian)
    np.testing.assert_array_equal(loaded.zs, short_solution.zs)


def test_errors(heisenberg):
    with pytest.raises(ValueError, match="`basis` must be callable"):
        tdstar.KinematicSystem(None, nq=3, nu=2)
    with pytest.raises(ValueError, match="`nu` must be a positive int"):
        tdstar.KinematicSystem(heisenberg_basis, nq=3, nu=0)
    # A basis of the wrong shape, at trace time: named, with the shape expected.
    wrong = tdstar.OptimalControlProblem(
        tdstar.KinematicSystem(lambda q, args: jnp.eye(3)[:2], nq=3, nu=2),
        lambda q, u, args: 0.5 * u @ u, quadratic=True)
    with pytest.raises(ValueError, match=r"`basis` must return .* shape \(3, 2\); "
                                         r"it returned shape \(2, 3\)"):
        wrong.hamiltonian()(jnp.zeros(6))
    with pytest.raises(ValueError, match="`cost` must return a scalar"):
        tdstar.OptimalControlProblem(heisenberg.system, lambda q, u, args: u,
                                     quadratic=True).hamiltonian()(jnp.ones(6))
    with pytest.raises(ValueError, match="bounds"):
        tdstar.OptimalControlProblem(heisenberg.system, heisenberg.cost,
                                     quadratic=True,
                                     bounds=(-jnp.ones(3), jnp.ones(3)))
    # Bounds as `bounds(args)`: of shape (nu,), checked at concrete args.
    callable_bounds = tdstar.OptimalControlProblem(
        heisenberg.system, heisenberg.cost, quadratic=True,
        bounds=lambda args: (-args["b"], args["b"]))
    bvp = tdstar.BVP(callable_bounds, 0.0, 1.0, tdstar.Fixed(q=jnp.zeros(3)),
                     tdstar.Fixed(q=jnp.ones(3)))
    with pytest.raises(ValueError, match=r"bounds\(args\)"):
        tdstar.solve(bvp, {"b": jnp.ones(3)}, guess="linear")
    from tdstar._model.bounds import check_bounds_at

    check_bounds_at(callable_bounds, {"b": jnp.ones(2)})  # (nu,): accepted
    with pytest.raises(ValueError, match="depend on `pq`"):
        heisenberg.optimal_controls(jnp.zeros(3), jnp.zeros(0), jnp.zeros(0))
    with pytest.raises(ValueError, match="no adapted velocities"):
        heisenberg.lagrangian(jnp.zeros(3), jnp.zeros(0), jnp.zeros(0))
    np.testing.assert_allclose(heisenberg.check_regularity(jnp.zeros(3),
                                                           jnp.zeros(2)), 1.0)
    with pytest.raises(ValueError, match="regularity check failed"):
        tdstar.OptimalControlProblem(heisenberg.system, lambda q, u, args: u[0]
                                     ).check_regularity(jnp.zeros(3), jnp.zeros(2))
    with pytest.raises(ValueError, match="`ny` must be an int >= 0"):
        tdstar.Hamiltonian(lambda *a: 0.0, nq=3, ny=-1)
