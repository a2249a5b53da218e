"""The paper's Hamiltonians: autodiff vector fields against Hamilton's equations by
hand, finite differences, the running cost, and the trace-time checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference_gradient

import tdstar


N_POINTS = 100


def _random_params(key, n):
    return np.asarray(0.5 + 1.5 * jax.random.uniform(key, (n, 3)))


# ---------------------------------------------------------------------------------
# Hamilton's equations derived by hand from the printed Hamiltonians.
# ---------------------------------------------------------------------------------


def cvt_equations(z, J1, J2, m):
    """Section 4.5: derived from the printed H by hand.

    The paper prints the same equations, with `pdot_1 == -...` (a doubled `=`) and
    without the three admissibility equations (listed in section 3.1). The printed
    `pdot_x` has `(A^2 - J1 J2)`; differentiating H gives `2 A^2 - (J1 + J2) B`, which
    equals it identically (expand both), so we assert the printed form.
    """
    th1, th2, x, y1, y2, pth1, pth2, px, p1, p2 = z
    A = J1 * (1 - x) - J2 * x
    B = J1 * (1 - x) ** 2 + J2 * x**2
    return np.array(
        [
            (1 - x) * y2,
            x * y2,
            y1 / m,
            m**2 * p1,
            p2 / B**2 + A * y1 * y2 / (m * B),
            0.0,
            0.0,
            y2 * (pth1 - pth2)
            - p2 * y1 * y2 * (A**2 - J1 * J2) / (m * B**2)
            - 2 * p2**2 * A / B**3,
            -p2 * A * y2 / (m * B) - px / m,
            -p2 * A * y1 / (m * B) - pth1 * (1 - x) - pth2 * x,
        ]
    )


def sleigh_equations(z, m, J, b, kappa=0.0, xc=0.5, yc=0.5, paper_sign=False):
    """Sections 4.6 (kappa = 0) and end of 4.6 (obstacle), derived from the printed H.

    For the obstacle the paper prints `pdot_x = +kappa (x - x_C) / r^4` and
    `pdot_y = +kappa (y - y_C) / r^4`. That contradicts its own Hamiltonian, whose
    last term is `-kappa / (2 r^2)`: `pdot_x = -dH/dx = d/dx [kappa / (2 r^2)]
    = -kappa (x - x_C) / r^4`. The Lagrangian side of section 3.3 has the correct sign
    (`lambda_dot_1 = -kappa (x - x_C) / r^4`, with `lambda = pq`). tdstar implements the
    derived sign; `paper_sign=True` gives the printed one, to show that they differ.
    """
    x, y, th, y1, y2, px, py, pth, p1, p2 = z
    r2 = (x - xc) ** 2 + (y - yc) ** 2
    sign = 1.0 if paper_sign else -1.0
    return np.array(
        [
            np.cos(th) * y2 / m,
            np.sin(th) * y2 / m,
            y1 / J,
            J**2 * p1 / b**2,
            m**2 * p2,
            sign * kappa * (x - xc) / r2**2,
            sign * kappa * (y - yc) / r2**2,
            px * np.sin(th) * y2 / m - py * np.cos(th) * y2 / m,
            -pth / J,
            -px * np.cos(th) / m - py * np.sin(th) / m,
        ]
    )


def _cases():
    key = jax.random.PRNGKey(0)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    params = _random_params(k1, N_POINTS)
    states = np.asarray(jax.random.normal(k2, (N_POINTS, 10)))
    # CVT: keep 0 < x < 1 (finite gear ratio).
    cvt_states = states.copy()
    cvt_states[:, 2] = np.asarray(jax.random.uniform(k3, (N_POINTS,), minval=0.05,
                                                     maxval=0.95))
    kappas = np.asarray(jax.random.uniform(k4, (N_POINTS,), minval=0.01, maxval=1.0))
    return params, states, cvt_states, kappas


PARAMS, STATES, CVT_STATES, KAPPAS = _cases()


@pytest.fixture(scope="module")
def vf():
    """One compiled vector field per example, the parameters traced."""

    @jax.jit
    def cvt_vf(p, z):
        return tdstar.cvt(*p).vector_field(0.0, z, None)

    @jax.jit
    def sleigh_vf(p, z):
        return tdstar.chaplygin_sleigh(*p).vector_field(0.0, z, None)

    @jax.jit
    def obstacle_vf(p, z, kappa):
        H = tdstar.chaplygin_obstacle(*p, x_C=0.5, y_C=0.5)
        return H.vector_field(0.0, z, {"kappa": kappa})

    return cvt_vf, sleigh_vf, obstacle_vf


def test_cvt_vector_field_equals_hand_derived(vf):
    cvt_vf, _, _ = vf
    for p, z in zip(PARAMS, CVT_STATES):
        got = np.asarray(cvt_vf(p, z))
        want = cvt_equations(z, *p)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_sleigh_vector_field_equals_hand_derived(vf):
    _, sleigh_vf, _ = vf
    for p, z in zip(PARAMS, STATES):
        got = np.asarray(sleigh_vf(p, z))
        np.testing.assert_allclose(got, sleigh_equations(z, *p), rtol=1e-12,
                                   atol=1e-12)


def test_obstacle_vector_field_equals_derived_not_printed(vf):
    _, _, obstacle_vf = vf
    printed_differs = 0
    for p, z, kappa in zip(PARAMS, STATES, KAPPAS):
        got = np.asarray(obstacle_vf(p, z, kappa))
        want = sleigh_equations(z, *p, kappa=kappa)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        printed = sleigh_equations(z, *p, kappa=kappa, paper_sign=True)
        printed_differs += not np.allclose(got, printed, rtol=1e-6, atol=1e-6)
    # The printed signs of pdot_x, pdot_y are wrong at every point (kappa > 0).
    assert printed_differs == N_POINTS


@pytest.mark.parametrize("example", ["cvt", "sleigh", "obstacle"])
def test_vector_field_equals_finite_differences_of_H(example):
    # Independent of autodiff: Hamilton's equations from 4th-order central differences
    # of the scalar H (step 1e-3: truncation ~1e-12 * |H^(5)|, round-off ~1e-13).
    if example == "cvt":
        H, args, states = tdstar.cvt(1.3, 0.7, 1.1), None, CVT_STATES[:10]
    elif example == "sleigh":
        H, args, states = tdstar.chaplygin_sleigh(1.2, 0.8, 0.3), None, STATES[:10]
    else:
        H = tdstar.chaplygin_obstacle(1.2, 0.8, 0.3)
        args, states = {"kappa": 0.4}, STATES[:10]
    H_np = jax.jit(lambda z: H(z, args))
    vf = jax.jit(lambda z: H.vector_field(0.0, z, args))
    for z in states:
        grad = central_difference_gradient(lambda x: float(H_np(x)), z, step=1e-3)
        want = np.concatenate([grad[5:], -grad[:5]])
        np.testing.assert_allclose(np.asarray(vf(z)), want, rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("example", ["cvt", "obstacle"])
def test_field_jacobian_equals_finite_differences_of_the_field(example):
    # `field_jacobian` (forward over the flat gradient) against 4th-order central
    # differences of `vector_field` (step 1e-3, as above), column by column.
    if example == "cvt":
        H, args, states = tdstar.cvt(1.3, 0.7, 1.1), None, CVT_STATES[:3]
    else:
        H = tdstar.chaplygin_obstacle(1.2, 0.8, 0.3)
        args, states = {"kappa": 0.4}, STATES[:3]
    vf = jax.jit(lambda z: H.vector_field(0.0, z, args))
    jac = jax.jit(lambda z: H.field_jacobian(0.0, z, args))
    for z in states:
        want = np.stack([
            central_difference_gradient(lambda x: float(vf(x)[i]), z, step=1e-3)
            for i in range(z.size)])
        np.testing.assert_allclose(np.asarray(jac(z)), want, rtol=1e-7, atol=1e-7)


def test_lagrangian_is_running_cost_and_controls():
    # `lagrangian` is the inverse Legendre transform; for the paper's problems it must
    # equal the integrand (u1^2 + u2^2)/2 [+ kappa/(2 r^2)] with the controls of
    # sections 3.1 and 3.2 written out here by hand.
    m, J, b, kappa = 1.3, 0.7, 0.2, 0.3
    obstacle = tdstar.chaplygin_obstacle(m, J, b)
    cvt = tdstar.cvt(1.3, 0.7, 1.1)
    for z, zc in zip(STATES[:20], CVT_STATES[:20]):
        x, y, th, y1, y2, px, py, pth, p1, p2 = z
        u1, u2 = m * p2, J * p1 / b
        r2 = (x - 0.5) ** 2 + (y - 0.5) ** 2
        want = (u1**2 + u2**2) / 2 + kappa / (2 * r2)
        got = obstacle.lagrangian(jnp.asarray(z), {"kappa": kappa})
        np.testing.assert_allclose(got, want, rtol=1e-12)
        np.testing.assert_allclose(
            obstacle.optimal_controls(jnp.asarray(z), {"kappa": kappa}), [u1, u2],
            rtol=1e-12,
        )
        # The controls reproduce the controlled equations of section 3.2:
        # ydot2 / m = u1, b ydot1 / J = u2.
        zdot = obstacle.vector_field(0.0, jnp.asarray(z), {"kappa": kappa})
        np.testing.assert_allclose(zdot[4] / m, u1, rtol=1e-12)
        np.testing.assert_allclose(b * zdot[3] / J, u2, rtol=1e-12)
        # CVT, section 3.1: u1 = ydot2 B - y1 y2 A / m, u2 = ydot1 / m.
        J1, J2, mc = 1.3, 0.7, 1.1
        xc, y1c, y2c = zc[2], zc[3], zc[4]
        A = J1 * (1 - xc) - J2 * xc
        B = J1 * (1 - xc) ** 2 + J2 * xc**2
        zcdot = cvt.vector_field(0.0, jnp.asarray(zc), None)
        u = np.array([zcdot[4] * B - y1c * y2c * A / mc, zcdot[3] / mc])
        np.testing.assert_allclose(cvt.optimal_controls(jnp.asarray(zc)), u, rtol=1e-12,
                                   atol=1e-12)
        np.testing.assert_allclose(cvt.lagrangian(jnp.asarray(zc)), u @ u / 2,
                                   rtol=1e-12)


# ---------------------------------------------------------------------------------
# Trace-time checks.
# ---------------------------------------------------------------------------------


def test_H_must_return_a_real_scalar():
    vector_H = tdstar.Hamiltonian(lambda q, y, pq, py, args: q * pq, nq=1, ny=1)
    with pytest.raises(ValueError, match="must return a scalar; it returned shape"):
        vector_H.vector_field(0.0, jnp.ones(4), None)
    complex_H = tdstar.Hamiltonian(
        lambda q, y, pq, py, args: jnp.sum(q * pq) + 1j, nq=1, ny=1
    )
    with pytest.raises(ValueError, match="real floating scalar"):
        complex_H(jnp.ones(4))


def test_state_sizes_and_dtypes_are_checked():
    H = tdstar.chaplygin_sleigh()
    with pytest.raises(ValueError, match=r"`z` must have shape \(10,\).*got shape"):
        H.vector_field(0.0, jnp.ones(8), None)
    with pytest.raises(ValueError, match="`z` has dtype int"):
        H(jnp.ones(10, dtype=int))
    with pytest.raises(ValueError, match="`z` has complex dtype"):
        H(jnp.ones(10, dtype=complex))
    with pytest.raises(ValueError, match=r"`py` must have shape \(2,\)"):
        H.join(jnp.ones(3), jnp.ones(2), jnp.ones(3), jnp.ones(3))
    with pytest.raises(ValueError, match="`z0` must have shape"):
        tdstar.flow(H, jnp.ones(6), 0.0, 1.0, steps=2)
    with pytest.raises(ValueError, match="`z0` has dtype int"):
        tdstar.flow(H, jnp.ones(10, dtype=int), 0.0, 1.0, steps=2)


def test_constructor_checks():
    with pytest.raises(ValueError, match="`nq` must be a positive int"):
        tdstar.Hamiltonian(lambda *a: 0.0, nq=0, ny=1)
    # ny = 0 is a kinematic system's (tests/test_kinematic.py); a negative or
    # fractional count is not.
    for ny in (1.5, -1):
        with pytest.raises(ValueError, match="`ny` must be an int >= 0"):
            tdstar.Hamiltonian(lambda *a: 0.0, nq=1, ny=ny)
    with pytest.raises(ValueError, match="`H` must be callable"):
        tdstar.Hamiltonian(3.0, nq=1, ny=1)
    with pytest.raises(ValueError, match=r"args=\{'kappa': value\}"):
        tdstar.chaplygin_obstacle()(jnp.ones(10), None)


def test_split_join_roundtrip():
    H = tdstar.cvt()
    z = jnp.arange(10.0)
    assert jnp.array_equal(H.join(*H.split(z)), z)
    q, y, pq, py = H.split(z)
    assert q.shape == (3,) and y.shape == (2,) and pq.shape == (3,) and py.shape == (2,)
