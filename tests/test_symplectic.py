"""Integrators: the closed-form sleigh, orders, symplecticity, exact derivatives of
the discrete map, long-time energy behaviour, and failure paths."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
from helpers import CountingH
from scipy.stats import linregress

import tdstar


OBSTACLE = tdstar.chaplygin_obstacle()  # m = J = 1, b = 0.1, centre (0.5, 0.5)
KAPPA = {"kappa": 0.25}
# A state whose unit-time orbit passes well clear of the obstacle centre.
Z0 = jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0, -2.0, 0.5, 0.3, 2.0])

SYMPLECTIC = [
    tdstar.GaussLegendre(1),
    tdstar.GaussLegendre(2),
    tdstar.GaussLegendre(3),
    tdstar.SymplecticEuler(),
]
IDS = ["GL1", "GL2", "GL3", "SymplecticEuler"]


def omega(n):
    """The canonical symplectic matrix in the ordering z = (q, y, pq, py)."""
    return np.block([[np.zeros((n, n)), np.eye(n)], [-np.eye(n), np.zeros((n, n))]])


@pytest.fixture(scope="module")
def reference():
    # Independent of the symplectic code: diffrax Dopri8 at 1e-14.
    return tdstar.flow(
        OBSTACLE,
        Z0,
        0.0,
        1.0,
        KAPPA,
        integrator=tdstar.Adaptive(dfx.Dopri8(), rtol=1e-14, atol=1e-14),
    )


# ---------------------------------------------------------------------------------
# The closed form of section 3.2.
# ---------------------------------------------------------------------------------


def test_sleigh_closed_form_section_3_2():
    # With kappa = 0 and p_x = p_y = 0, Hamilton's equations (section 4.6) give
    # p_theta = a (constant), p1 = p10 - a t / J, y1' = J^2 p1 / b^2, theta' = y1 / J,
    # p2 constant, y2' = m^2 p2. In the paper's constants (section 3.2):
    #   theta(t) = c3 t^3/(6J) + c4 t^2/(2J) + (c5 t + c6)/J,  y2 = c7 t + c8,
    # with c3 = -J a / b^2, c4 = J^2 p10 / b^2, c5 = y10, c6 = J theta0, c7 = m^2 p2,
    # c8 = y20, and x, y by quadrature of cos(theta) y2 / m, sin(theta) y2 / m.
    # Controls: u1 = c7 / m as printed. The paper prints u2 = (c3 t + c4) / J, but its
    # own controlled equation b ydot1 / J = u2 (with ydot1 = c3 t + c4) gives
    # u2 = b (c3 t + c4) / J: the print drops the factor b (harmless only for b = 1).
    m, J, b = 1.2, 0.8, 0.5
    x0, y0, th0, y10, y20 = 0.1, -0.2, 0.3, 0.4, 0.5
    a, p10, p2 = 0.7, -0.3, 0.6
    H = tdstar.chaplygin_sleigh(m, J, b)
    z0 = jnp.array([x0, y0, th0, y10, y20, 0.0, 0.0, a, p10, p2])
    c3, c4, c5, c6 = -J * a / b**2, J**2 * p10 / b**2, y10, J * th0
    c7, c8 = m**2 * p2, y20

    def theta(t):
        return c3 * t**3 / (6 * J) + c4 * t**2 / (2 * J) + (c5 * t + c6) / J

    ts = np.array([0.25, 0.5, 0.75, 1.0])
    for integrator, steps in [
        (tdstar.GaussLegendre(3), 50),
        (tdstar.Adaptive(dfx.Dopri8(), rtol=1e-13, atol=1e-13), None),
    ]:
        zs = np.asarray(
            tdstar.flow(H, z0, 0.0, ts, integrator=integrator, steps=steps)
        )
        for t, z in zip(ts, zs):
            quad = lambda f: scipy.integrate.quad(f, 0, t, epsabs=1e-14,  # noqa: E731
                                                  epsrel=1e-14, limit=200)[0]
            x = x0 + quad(lambda s: np.cos(theta(s)) * (c7 * s + c8)) / m
            y = y0 + quad(lambda s: np.sin(theta(s)) * (c7 * s + c8)) / m
            want_state = [x, y, theta(t), c3 * t**2 / 2 + c4 * t + c5,
                          c7 * t + c8, 0.0, 0.0, a, p10 - a * t / J, p2]
            np.testing.assert_allclose(z, want_state, rtol=0, atol=1e-10)
            u = np.asarray(H.optimal_controls(jnp.asarray(z)))
            u2_derived = b * (c3 * t + c4) / J
            np.testing.assert_allclose(u, [c7 / m, u2_derived], rtol=0, atol=1e-10)
            u2_printed = (c3 * t + c4) / J
            assert abs(u[1] - u2_printed) > 0.1 * abs(u2_printed)


def test_tableaux_from_nodes_match_the_printed_ones():
    # The printed tableaux (Hairer, Lubich, Wanner, Table II.1.1) for s <= 3 against the
    # collocation construction used for s > 3; and the order conditions B(2s), C(s)
    # (sum_j a_ij c_j^(k-1) = c_i^k / k) that make it Gauss collocation.
    from tdstar._integrators.gauss_legendre import PRINTED_TABLEAUX, tableau_from_nodes

    for s in (1, 2, 3):
        for printed, computed in zip(PRINTED_TABLEAUX[s], tableau_from_nodes(s)):
            np.testing.assert_allclose(computed, printed, rtol=0, atol=1e-15)
    for s in range(1, 7):
        A, b, c = tableau_from_nodes(s)
        for k in range(1, 2 * s + 1):
            np.testing.assert_allclose(b @ c ** (k - 1), 1 / k, rtol=0, atol=1e-13)
        for k in range(1, s + 1):
            np.testing.assert_allclose(A @ c ** (k - 1), c**k / k, rtol=0, atol=1e-13)


# ---------------------------------------------------------------------------------
# Orders.
# ---------------------------------------------------------------------------------

# Three step counts per method, spanning the same range as a finer fit would, and the
# steps of one piece, which divides them all (see `uniform_steps`).
ORDER_STEPS = {
    "GL1": ([25, 100, 400], 25),
    "GL2": ([8, 16, 32], 8),
    "GL3": ([14, 28, 48], 2),  # below 14 steps the error is not yet asymptotic
    "SymplecticEuler": ([100, 400, 1600], 100),
}


def uniform_steps(piece, base):
    """`run(n)`: `piece(z, a, b) -> (z, cost)` (`base` uniform steps on [a, b]) over
    n / base equal pieces of [0, 1] in a `fori_loop`, from Z0: n uniform steps of
    1 / n, the same steps as one call with `steps=n`, in one compiled program for
    every n (a program per step count compiled ~0.5-2 s each)."""

    @jax.jit
    def run(k):
        h = 1.0 / k

        def body(i, carry):
            z, cost = carry
            z, piece_cost = piece(z, i * h, (i + 1) * h)
            return z, cost + piece_cost

        return jax.lax.fori_loop(0, k, body, (Z0, jnp.zeros(())))

    def steps(n):
        assert n % base == 0, (n, base)
        return run(n // base)

    return steps


@pytest.mark.parametrize("integrator,name", list(zip(SYMPLECTIC, IDS)), ids=IDS)
def test_empirical_order(integrator, name, reference):
    steps, base = ORDER_STEPS[name]
    run = uniform_steps(lambda z, a, b: (tdstar.flow(
        OBSTACLE, z, a, b, KAPPA, integrator=integrator, steps=base), jnp.zeros(())),
        base)
    errors = []
    for n in steps:
        z1, _ = run(n)
        errors.append(float(jnp.max(jnp.abs(z1 - reference))))
    steps = np.array(steps)
    # All errors well above the reference's own accuracy (~1e-13).
    assert min(errors) > 1e-11
    slope = linregress(np.log(1.0 / steps), np.log(errors)).slope
    expected = {"GL1": 2, "GL2": 4, "GL3": 6, "SymplecticEuler": 1}[name]
    assert abs(slope - expected) < 0.3, (name, slope, errors)


# Explicit Runge-Kutta methods with diffrax's tableaux, fixed steps: their order, and
# that the cost quadrature riding along has the same order. The reference is the same
# independent Dopri8 flow at 1e-14 (adaptive, diffrax's own stepping), and for the
# quadrature an adaptive Dopri8 with the cost as an extra ODE component.
RK_ORDER_STEPS = {"Dopri8": ([12, 16, 22], 2, 8), "Bosh3": ([100, 140, 200], 20, 3)}


@pytest.mark.parametrize("name", list(RK_ORDER_STEPS))
def test_runge_kutta_empirical_order_of_flow_and_quadrature(name, reference):
    steps, base, expected = RK_ORDER_STEPS[name]
    integrator = tdstar.RungeKutta(getattr(dfx, name)())
    assert integrator.order == expected
    integrand = lambda t, z: OBSTACLE.lagrangian(z, KAPPA)  # noqa: E731
    exact = tdstar.Adaptive(dfx.Dopri8(), rtol=1e-14, atol=1e-14)
    _, _, cost_ref = exact.segment(OBSTACLE, Z0, 0.0, 1.0, KAPPA, None, integrand)

    def piece(z, a, b):
        z1, result, cost = integrator.segment(OBSTACLE, z, a, b, KAPPA, base,
                                              integrand)
        # A failed step poisons the state: every later piece and the error see it.
        return jnp.where(result == tdstar.RESULTS.successful, z1, jnp.nan), cost

    run = uniform_steps(piece, base)
    errors, cost_errors = [], []
    for n in steps:
        z1, cost = run(n)
        assert bool(jnp.all(jnp.isfinite(z1)))
        errors.append(float(jnp.max(jnp.abs(z1 - reference))))
        cost_errors.append(float(jnp.abs(cost - cost_ref)))
    assert min(errors) > 1e-11 and min(cost_errors) > 1e-12
    for errs in (errors, cost_errors):
        slope = linregress(np.log(1.0 / np.array(steps)), np.log(errs)).slope
        assert abs(slope - expected) < 0.3, (name, slope, errs)


@pytest.mark.user_xla
def test_lockstep_segments_equal_one_segment_at_a_time():
    # `segments` of a lockstep integrator (DOP853: every interval stepped in one
    # loop, the step vmapped) against `segment` on each interval alone, with the cost
    # quadrature riding along: the same arithmetic on each lane, so equal to the last
    # bits (measured: identical; 1e-15 relative allowed for a vectorised libm). The
    # intervals differ in start, length and direction of time.
    integrator = tdstar.RungeKutta()
    assert integrator.lockstep and not tdstar.GaussLegendre(3).lockstep
    integrand = lambda t, z: OBSTACLE.lagrangian(z, KAPPA)  # noqa: E731
    z0s = Z0[None] + 0.05 * jnp.sin(jnp.arange(40.0)).reshape(4, 10)
    t0s, t1s = jnp.array([0.0, 0.3, 0.5, 1.0]), jnp.array([0.3, 0.5, 1.2, 0.6])
    # Jitted (one program each, reused below), as the solves run them.
    many = jax.jit(lambda z, a, b: integrator.segments(OBSTACLE, z, a, b, KAPPA, 7,
                                                       integrand))
    one = jax.jit(lambda z, a, b: integrator.segment(OBSTACLE, z, a, b, KAPPA, 7,
                                                     integrand))
    z1s, results, quads = many(z0s, t0s, t1s)
    assert z1s.shape == (4, 10) and quads.shape == (4,)
    assert np.all(np.asarray(results == tdstar.RESULTS.successful))
    for i in range(4):
        z1, result, quad = one(z0s[i], t0s[i], t1s[i])
        assert result == tdstar.RESULTS.successful
        np.testing.assert_allclose(np.asarray(z1s[i]), np.asarray(z1), rtol=1e-15,
                                   atol=1e-15)
        np.testing.assert_allclose(float(quads[i]), float(quad), rtol=1e-15)
    # `step_states`, the same loop keeping every step's state (the Jacobi fields'
    # grid): its last states and quadratures are `segments`' to the last bit.
    zs, results_kept, quads_kept = jax.jit(
        lambda z, a, b: integrator.step_states(OBSTACLE, z, a, b, KAPPA, 7,
                                               integrand))(z0s, t0s, t1s)
    assert zs.shape == (4, 7, 10)
    np.testing.assert_array_equal(np.asarray(zs[:, -1]), np.asarray(z1s))
    np.testing.assert_array_equal(np.asarray(quads_kept), np.asarray(quads))
    assert np.all(np.asarray(results_kept == tdstar.RESULTS.successful))
    # A non-finite lane is marked in its own result only.
    bad = z0s.at[2, 0].set(jnp.nan)
    _, results, _ = many(bad, t0s, t1s)
    assert np.asarray(results == tdstar.RESULTS.nonfinite_state).tolist() == [
        False, False, True, False]


# ---------------------------------------------------------------------------------
# Symplecticity and exact derivatives of the discrete map.
# ---------------------------------------------------------------------------------


@pytest.mark.parametrize("integrator", SYMPLECTIC, ids=IDS)
def test_flow_jacobian_is_symplectic(integrator):
    steps = 400 if isinstance(integrator, tdstar.SymplecticEuler) else 20
    fn = jax.jit(
        lambda z: tdstar.flow(OBSTACLE, z, 0.0, 1.0, KAPPA, integrator=integrator,
                              steps=steps)
    )
    M = np.asarray(jax.jacfwd(fn)(Z0))
    Om = omega(5)
    defect = np.max(np.abs(M.T @ Om @ M - Om))
    assert defect <= 1e-11, defect
    # And the map is not trivially symplectic: it moves the state a lot.
    assert np.max(np.abs(M - np.eye(10))) > 1.0


def test_adaptive_flow_jacobian_is_not_symplectic():
    fn = lambda z: tdstar.flow(  # noqa: E731
        OBSTACLE, z, 0.0, 1.0, KAPPA,
        integrator=tdstar.Adaptive(dfx.Tsit5(), rtol=1e-4, atol=1e-4),
    )
    M = np.asarray(jax.jacfwd(fn)(Z0))
    Om = omega(5)
    defect = np.max(np.abs(M.T @ Om @ M - Om))
    assert defect > 1e-6, defect


@pytest.mark.parametrize(
    "integrator,steps",
    [(tdstar.GaussLegendre(3), 20), (tdstar.SymplecticEuler(), 50),
     (tdstar.RungeKutta(dfx.Dopri8()), 16)],
    ids=["GL3", "SymplecticEuler", "DOP853"],
)
def test_jacobian_is_derivative_of_discrete_map(integrator, steps):
    # jacfwd through the implicit stage solves against central differences of the same
    # discrete map (steps fixed): they agree to the differences' own accuracy (~1e-8),
    # so the derivative is that of the discrete map, not of some other iteration.
    fn = jax.jit(
        lambda z: tdstar.flow(OBSTACLE, z, 0.0, 1.0, KAPPA, integrator=integrator,
                              steps=steps)
    )
    M = np.asarray(jax.jacfwd(fn)(Z0))
    eps = 1e-6
    for i in range(10):
        e = np.zeros(10)
        e[i] = eps
        fd = (np.asarray(fn(Z0 + e)) - np.asarray(fn(Z0 - e))) / (2 * eps)
        np.testing.assert_allclose(M[:, i], fd, rtol=1e-6, atol=1e-6)


def test_jacobian_with_respect_to_args_and_times():
    # Derivatives with respect to kappa and t1 flow through the implicit solves too.
    def fn(kappa, t1):
        return tdstar.flow(OBSTACLE, Z0, 0.0, t1, {"kappa": kappa},
                           integrator=tdstar.GaussLegendre(3), steps=40)

    dk, dt = jax.jacfwd(fn, argnums=(0, 1))(0.25, 1.0)
    eps = 1e-6
    fd_k = (fn(0.25 + eps, 1.0) - fn(0.25 - eps, 1.0)) / (2 * eps)
    np.testing.assert_allclose(dk, fd_k, rtol=1e-6, atol=1e-6)
    # d z(t1) / d t1 of the discrete map with fixed steps is close to the vector field
    # (to the method's accuracy, 1e-6 at 40 steps).
    np.testing.assert_allclose(
        dt, OBSTACLE.vector_field(1.0, fn(0.25, 1.0), KAPPA), rtol=1e-5, atol=1e-5
    )


# ---------------------------------------------------------------------------------
# Long time: bounded energy error against an explicit method's drift.
# ---------------------------------------------------------------------------------

# A sleigh orbit (b = 1) that stays bounded over t in [0, 1000] (|y1| < 12, |y2| < 21);
# most orbits of this Hamiltonian grow without bound, this one was found by a search.
LONG_SLEIGH = tdstar.chaplygin_sleigh(m=1.0, J=1.0, b=1.0)
LONG_Z0 = jnp.array([0.05, 0.4, -0.2, 8.4, 0.2, -0.9, -0.1, 0.03, 0.0, 0.2])
LONG_TS = jnp.linspace(0.0, 1000.0, 201)[1:]  # 200 intervals x 500 steps = 10^5 steps


def energy_error(integrator):
    zs = tdstar.flow(LONG_SLEIGH, LONG_Z0, 0.0, LONG_TS, integrator=integrator,
                     steps=500)
    return np.asarray(jax.vmap(LONG_SLEIGH)(zs) - LONG_SLEIGH(LONG_Z0))


@pytest.mark.slow
def test_long_time_energy_bounded_for_gauss_drifts_for_explicit():
    # Same order (2) and the same step h = 0.01: implicit midpoint (GL1) against Heun.
    gauss = np.abs(energy_error(tdstar.GaussLegendre(1)))
    heun = np.abs(energy_error(tdstar.Adaptive(dfx.Heun())))
    t = np.asarray(LONG_TS)
    # Measured (h = 0.01, 10^5 steps): GL1's error oscillates between 5e-3 and 9e-3
    # in every window with no trend (least-squares slope x T = -7e-4); Heun's grows,
    # its minimum over [750, 1000] (1.8e-2) above GL1's maximum, slope x T = 3.8e-2.
    first, second = gauss[t <= 500].max(), gauss[t > 500].max()
    assert gauss.max() < 1.5e-2, gauss.max()
    assert second < 1.5 * first, (first, second)
    gauss_drift = linregress(t, gauss).slope * 1000
    heun_drift = linregress(t, heun).slope * 1000
    assert abs(gauss_drift) < 0.2 * gauss.max(), gauss_drift
    assert heun_drift > 10 * abs(gauss_drift), (heun_drift, gauss_drift)
    assert heun[t > 750].min() > gauss.max(), (heun[t > 750].min(), gauss.max())


# ---------------------------------------------------------------------------------
# Failures: result codes, throw, vmap isolation; bad input.
# ---------------------------------------------------------------------------------

QUARTIC = tdstar.Hamiltonian(
    lambda q, y, pq, py, args: jnp.sum(pq**2 + py**2) / 2 + jnp.sum(q**4 + y**4) / 4,
    nq=1,
    ny=1,
)


OMEGA = 3.0
OSCILLATORS = tdstar.Hamiltonian(
    lambda q, y, pq, py, args: (jnp.sum(pq**2 + py**2)
                                + OMEGA**2 * jnp.sum(q**2 + y**2)) / 2,
    nq=1,
    ny=1,
)


@pytest.mark.parametrize("stages", [1, 2])
def test_exact_newton_fallback_on_a_step_too_long_for_the_cheap_iteration(stages):
    # One step of h = 2 on harmonic oscillators of frequency 3. For a linear system
    # the cheap iteration's error obeys e <- (I - P M) e = K^3 e, with
    # K = h A (x) J and P = I + K + K^2 (tdstar/_integrators/implicit.py); here
    # rho(K)^3 > 1, so it diverges, and only the factorised simplified Newton (exact
    # for a linear system) can solve the stages. Closed form: Gauss-Legendre with s
    # stages applied to z' = L z is the (s, s) Pade approximant of exp(h L) (Hairer,
    # Wanner, "Solving ODEs II", section IV.3): (I - hL/2)^-1 (I + hL/2) for s = 1, and
    # (I - hL/2 + (hL)^2/12)^-1 (I + hL/2 + (hL)^2/12) for s = 2.
    from tdstar._integrators.gauss_legendre import tableau

    h = 2.0
    A = tableau(stages)[0]
    L = np.zeros((4, 4))
    L[0, 2] = L[1, 3] = 1.0
    L[2, 0] = L[3, 1] = -(OMEGA**2)
    K = h * np.kron(A, L)
    assert max(abs(np.linalg.eigvals(K))) ** 3 > 1.5  # the cheap iteration diverges
    hL = h * L
    if stages == 1:
        num, den = np.eye(4) + hL / 2, np.eye(4) - hL / 2
    else:
        num = np.eye(4) + hL / 2 + hL @ hL / 12
        den = np.eye(4) - hL / 2 + hL @ hL / 12
    z0 = np.array([1.0, -0.5, 0.3, 2.0])
    expected = np.linalg.solve(den, num @ z0)
    traj = tdstar.integrate(OSCILLATORS, jnp.asarray(z0), 0.0, jnp.asarray([h]),
                            integrator=tdstar.GaussLegendre(stages), steps=1,
                            throw=False)
    assert traj.result == tdstar.RESULTS.successful
    np.testing.assert_allclose(traj.zs[-1], expected, rtol=0, atol=1e-13)


def test_stage_solve_failure_is_reported():
    # One step of length 1 on a stiff quartic oscillator: the simplified Newton
    # iteration cannot converge.
    z0 = jnp.array([10.0, 10.0, 0.0, 0.0])
    traj = tdstar.integrate(QUARTIC, z0, 0.0, 1.0, steps=1, throw=False)
    assert traj.result == tdstar.RESULTS.stage_solve_failed
    with pytest.raises(tdstar.IntegrationError,
                       match="stage equations .* did not converge"):
        tdstar.flow(QUARTIC, z0, 0.0, 1.0, steps=1)
    # Inside a user's jit there are no concrete values: equinox's runtime error,
    # with the same message.
    with pytest.raises(Exception, match="stage equations .* did not converge"):
        jax.block_until_ready(
            jax.jit(lambda z: tdstar.flow(QUARTIC, z, 0.0, 1.0, steps=1))(z0)
        )
    # Enough steps and it succeeds.
    traj = tdstar.integrate(QUARTIC, z0, 0.0, 1.0, steps=400, throw=False)
    assert traj.result == tdstar.RESULTS.successful


def test_vmap_failure_does_not_poison_the_batch():
    bad = jnp.array([0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # at centre
    batch = jnp.stack([Z0, bad, Z0 + 0.01])
    for integrator, steps in [
        (tdstar.GaussLegendre(3), 20),
        (tdstar.Adaptive(dfx.Tsit5(), rtol=1e-8, atol=1e-8), None),
    ]:
        trajs = jax.vmap(
            lambda z: tdstar.integrate(OBSTACLE, z, 0.0, 1.0, KAPPA,
                                       integrator=integrator, steps=steps,
                                       throw=False)
        )(batch)
        ok = np.asarray(trajs.result == tdstar.RESULTS.successful)
        assert ok.tolist() == [True, False, True]
        for i in (0, 2):
            alone = tdstar.flow(OBSTACLE, batch[i], 0.0, 1.0, KAPPA,
                                integrator=integrator, steps=steps)
            np.testing.assert_allclose(trajs.zs[i, -1], alone, rtol=1e-13, atol=1e-13)
    gl = jax.vmap(
        lambda z: tdstar.integrate(OBSTACLE, z, 0.0, 1.0, KAPPA, steps=20, throw=False)
    )(batch)
    codes = np.asarray(gl.result == tdstar.RESULTS.nonfinite_state)
    assert codes.tolist() == [False, True, False]
    with pytest.raises(Exception, match="non-finite"):
        tdstar.flow(OBSTACLE, bad, 0.0, 1.0, KAPPA, steps=20)


def test_adaptive_max_steps_reported():
    traj = tdstar.integrate(
        OBSTACLE, Z0, 0.0, 1.0, KAPPA,
        integrator=tdstar.Adaptive(dfx.Tsit5(), rtol=1e-12, atol=1e-12, max_steps=4),
        throw=False,
    )
    assert traj.result == tdstar.RESULTS.max_steps_reached
    with pytest.raises(Exception, match="maximum number of solver steps"):
        tdstar.flow(OBSTACLE, Z0, 0.0, 1.0, KAPPA,
                    integrator=tdstar.Adaptive(dfx.Tsit5(), max_steps=4))


def test_grid_output_matches_piecewise_flows():
    ts = jnp.array([0.3, 0.6, 1.0])
    zs = tdstar.flow(OBSTACLE, Z0, 0.0, ts, KAPPA, steps=10)
    z = Z0
    for a, b, row in zip([0.0, 0.3, 0.6], ts, zs):
        z = tdstar.flow(OBSTACLE, z, a, b, KAPPA, steps=10)
        np.testing.assert_allclose(row, z, rtol=1e-14, atol=1e-14)


def test_new_kappa_does_not_recompile():
    counting = CountingH(OBSTACLE.H)
    H = tdstar.Hamiltonian(counting, nq=3, ny=2)
    tdstar.flow(H, Z0, 0.0, 1.0, {"kappa": 0.1}, steps=7)
    calls = counting.calls
    tdstar.flow(H, Z0, 0.0, 1.0, {"kappa": 0.2}, steps=7)
    tdstar.flow(H, Z0, 0.0, 2.0, {"kappa": 0.3}, steps=7)
    assert counting.calls == calls > 0


def test_bad_flow_input():
    with pytest.raises(ValueError, match="fixed-step integrator: pass `steps=N`"):
        tdstar.flow(OBSTACLE, Z0, 0.0, 1.0, KAPPA)
    with pytest.raises(ValueError, match="`steps` must be a positive int"):
        tdstar.flow(OBSTACLE, Z0, 0.0, 1.0, KAPPA, steps=0)
    with pytest.raises(ValueError, match="`stages` must be an int from 1 to 6"):
        tdstar.GaussLegendre(7)
    with pytest.raises(ValueError, match="`integrator` must be a tdstar integrator"):
        tdstar.flow(OBSTACLE, Z0, 0.0, 1.0, KAPPA, integrator="rk4")
    with pytest.raises(ValueError,
                       match="`hamiltonian` must be a `tdstar.Hamiltonian`"):
        tdstar.flow(lambda *a: 0.0, Z0, 0.0, 1.0, steps=2)
    with pytest.raises(ValueError, match="`t1` must be a scalar or a non-empty 1-D"):
        tdstar.flow(OBSTACLE, Z0, 0.0, jnp.ones((2, 2)), KAPPA, steps=2)
    with pytest.raises(ValueError, match="`solver` must be a diffrax solver"):
        tdstar.Adaptive("tsit5")
