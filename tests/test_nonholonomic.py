"""The construction of sections 2-4, from mechanics to the Hamiltonian on T*D.

Expected values come from the paper's printed formulas (section cited beside each),
from closed forms derived in the comments, or from independent computations written
here (coordinate Christoffel symbols, Lagrange multipliers in coordinates, the
Euler-Lagrange equations with multipliers of equation (eqELmulti)), never from the
code under test. Float64 throughout (conftest.py).
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import max_abs_diff

import tdstar
from tdstar import NonholonomicSystem, OptimalControlProblem


N_POINTS = 100
# Identities evaluated by different arithmetic agree to a few ulps of the values'
# scale; 1e-12 relative to that scale is the tolerance for every identity here.
RTOL = 1e-12


def close(got, expected, rtol=RTOL):
    """`max |got - expected| <= rtol * max(1, max |expected|)`; returns the error."""
    err = max_abs_diff(got, expected)
    scale = max(1.0, float(max(np.max(np.abs(np.asarray(x))) for x in
                               jax.tree_util.tree_leaves(expected))))
    assert err <= rtol * scale, (err, scale)
    return err


# ---------------------------------------------------------------------------------
# The paper's mechanics beyond the library's problems (tdstar.cvt_problem,
# tdstar.chaplygin_sleigh_problem, tdstar.chaplygin_obstacle_problem). Parameters are
# array fields of the modules, so they are traced.
# ---------------------------------------------------------------------------------


class Diagonal(eqx.Module):
    """A constant diagonal metric."""

    entries: jax.Array

    def __call__(self, q, args):
        return jnp.diag(self.entries)


class CentreOfMassMetric(eqx.Module):
    """The sleigh metric of the kinetic energy as the text of section 3.2 describes it:
    `m |v_C|^2 / 2 + I thetadot^2 / 2`, `x_C = x + a cos`, `y_C = y + a sin`, with `I`
    the inertia about the centre of mass. Expanding `|v_C|^2 = xdot^2 + ydot^2 +
    2 a thetadot (-sin xdot + cos ydot) + a^2 thetadot^2` gives the matrix below.
    """

    m: jax.Array
    I: jax.Array
    a: jax.Array

    def __call__(self, q, args):
        s, c = jnp.sin(q[2]), jnp.cos(q[2])
        m, a = self.m, self.a
        return jnp.array(
            [
                [m, 0.0, -m * a * s],
                [0.0, m, m * a * c],
                [-m * a * s, m * a * c, m * a**2 + self.I],
            ]
        )


def quadratic_cost(q, y, u, args):
    return 0.5 * jnp.sum(u**2)


def cosh_cost(q, y, u, args):
    return jnp.sum(jnp.cosh(u) - 1)


CVT_P = dict(J1=1.3, J2=0.7, m=2.0)
SLEIGH_P = dict(m=1.5, J=0.8, b=0.3)


def sleigh_system(m, J, b):
    # The reading tdstar implements (module docstring of tdstar._model.nonholonomic):
    # diag(m, m, b J), the printed diag(m, m, J) at b = 1.
    return tdstar.chaplygin_sleigh_problem(m, J, b).system


def random_points(seed, n=N_POINTS, cvt=False):
    """`n` random (q, y, ydot, pq, py); for the CVT, x in (0.05, 0.95) (x < 1)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 3))
    if cvt:
        q[:, 2] = rng.uniform(0.05, 0.95, size=n)
    return (q, rng.normal(size=(n, 2)), rng.normal(size=(n, 2)),
            rng.normal(size=(n, 3)), rng.normal(size=(n, 2)))


def batched(fn):
    return jax.jit(jax.vmap(fn))


# ---------------------------------------------------------------------------------
# Section 3.1 and 4.5: the CVT against its printed formulas.
# ---------------------------------------------------------------------------------


def cvt_printed(q, y, ydot, J1, J2, m):
    """The CVT's printed formulas (sections 3.1, 4.5), as functions of one point."""
    x = q[2]
    A = J1 * (1 - x) - J2 * x
    B = (1 - x) ** 2 * J1 + J2 * x**2
    den = J1 - 2 * J1 * x + J1 * x**2 + J2 * x**2
    # P = P^i_j dq^j (x) d/dq^i; the coefficient of dtheta1 (x) d/dtheta2 is P^2_1.
    P = jnp.array(
        [
            [J1 * (1 - x) ** 2 / den, J2 * x * (1 - x) / den, 0.0],
            [J1 * x * (1 - x) / den, J2 * x**2 / den, 0.0],
            [0.0, 0.0, 1.0],
        ]
    )
    X2 = jnp.array([1 - x, x, 0.0])
    return dict(
        P=P,
        lie=jnp.array([-1 / m, 1 / m, 0.0]),
        bracket=-(1 / m) * (J1 * (1 - x) - J2 * x) / (J2 * x**2 + J1 * (1 - x) ** 2)
        * X2,
        ell=y[1] ** 2 / 2 * ((1 - x) ** 2 * J1 + J2 * x**2) + y[0] ** 2 / (2 * m),
        # Unforced: ydot1 / m = 0, ydot2 B - y1 y2 A / m = 0.
        ydot_free=jnp.array([0.0, y[0] * y[1] * A / (m * B)]),
        # Controlled: u1 = ydot2 B - y1 y2 A / m, u2 = ydot1 / m (paper's labels).
        u_paper=jnp.array([ydot[1] * B - y[0] * y[1] * A / m, ydot[0] / m]),
        L=0.5 * (ydot[1] * B - y[0] * y[1] * A / m) ** 2 + ydot[0] ** 2 / (2 * m**2),
        det=B**2 / m**2,
        # Not printed; derived from the Koszul formula in the comment of
        # test_cvt_christoffel_closed_form: the only nonzero symbol.
        Gamma_2_12=-A / (m * B),
    )


@pytest.fixture(scope="module")
def cvt_problem():
    return tdstar.cvt_problem(**CVT_P)


def test_cvt_against_printed_formulas(cvt_problem):
    """Projector, brackets, l, controlled equations, L, regularity: section 3.1/4.5."""
    system = cvt_problem.system
    q, y, ydot, _, _ = random_points(1, cvt=True)

    def built(q, y, ydot):
        u = system.controls_from_motion(q, y, ydot)
        return dict(
            P=system.projector(q),
            lie=system.lie_bracket(q)[:, 0, 1],
            bracket=system.nonholonomic_bracket(q)[:, 0, 1],
            ell=system.restricted_lagrangian(q, y),
            ydot_free=system.nonholonomic_equations(q, y)[1],
            # tdstar numbers u like the basis; the paper's (u1, u2) = (u_2, u_1).
            u_paper=u[::-1],
            L=cvt_problem.lagrangian(q, y, ydot),
            det=jnp.linalg.det(cvt_problem.regularity_matrix(q, y, ydot)),
            Gamma_2_12=system.christoffel(q)[1, 0, 1],
        )

    got = batched(built)(q, y, ydot)
    expected = batched(lambda q, y, ydot: cvt_printed(q, y, ydot, **CVT_P))(q, y, ydot)
    for key in expected:
        close(got[key], expected[key])
    # The controlled equations, the other way: u -> ydot.
    u = got["u_paper"][:, ::-1]
    ydot_back = batched(lambda q, y, u: system.controlled_equations(q, y, u)[1])(
        q, y, u
    )
    close(ydot_back, ydot)
    # The admissibility conditions: thetadot1 = (1 - x) y2, thetadot2 = x y2,
    # xdot = y1 / m.
    qdot = batched(lambda q, y: system.nonholonomic_equations(q, y)[0])(q, y)
    x, m = q[:, 2], CVT_P["m"]
    close(qdot, np.stack([(1 - x) * y[:, 1], x * y[:, 1], y[:, 0] / m], axis=1))


def test_cvt_christoffel_closed_form(cvt_problem):
    r"""All eight Christoffel symbols of the CVT, against the Koszul formula by hand.

    With g = G^D = diag(1/m, B(x)), e_1(g_22) = B'(x)/m = -2A/m is the only nonzero
    derivative along the frame (e_2 has no x component), and [e_1, e_2] =
    (1/m)(-1, 1, 0) gives C_122 = G([e_1, e_2], e_2) = -A/m = -C_212, the other
    C_ABD zero. Then 2 Gamma_122 = e_1 g_22 + C_122 + C_212 ... written out:
    2 Gamma_122 = -2A/m - A/m + A/m, 2 Gamma_212 = -2A/m + A/m + A/m = 0,
    2 Gamma_221 = 2A/m - A/m - A/m = 0, and all others vanish, so
    Gamma^2_12 = -A/(m B) is the only nonzero symbol: nabla_{e_1} e_2 = -A/(mB) e_2,
    nabla_{e_2} e_1 = 0, and the torsion Gamma^2_12 - Gamma^2_21 = C^2_12 is the
    printed [[X1, X2]] = -(A / (m B)) X2.
    """
    q, *_ = random_points(2, cvt=True)
    Gamma = batched(cvt_problem.system.christoffel)(q)
    x = q[:, 2]
    A = CVT_P["J1"] * (1 - x) - CVT_P["J2"] * x
    B = CVT_P["J1"] * (1 - x) ** 2 + CVT_P["J2"] * x**2
    expected = np.zeros((N_POINTS, 2, 2, 2))
    expected[:, 1, 0, 1] = -A / (CVT_P["m"] * B)
    close(Gamma, expected)


# ---------------------------------------------------------------------------------
# Sections 3.2 and 4.6: the Chaplygin sleigh, and which reading of its print.
# ---------------------------------------------------------------------------------


def sleigh_printed(q, y, ydot, m, J, b):
    th = q[2]
    c, s = jnp.cos(th), jnp.sin(th)
    P = jnp.array([[c**2, c * s, 0.0], [c * s, s**2, 0.0], [0.0, 0.0, 1.0]])
    a = jnp.sqrt(b * J / m)  # b = a^2 m / J
    return dict(
        P=P,
        lie=jnp.array([-s / (J * m), c / (J * m), 0.0]),
        bracket=jnp.zeros(3),
        ell=y[1] ** 2 / (2 * m) + b * y[0] ** 2 / (2 * J),
        ydot_free=jnp.zeros(2),
        # b ydot1 / J = u2, ydot2 / m = u1 (paper's labels).
        u_paper=jnp.array([ydot[1] / m, b * ydot[0] / J]),
        L=0.5 * (b**2 * ydot[0] ** 2 / J**2 + ydot[1] ** 2 / m**2),
        # Printed as a^4 / J^4 (section 4.6); equal to b^2 / (J^2 m^2) = det of the
        # printed L's Hessian diag(b^2 / J^2, 1 / m^2).
        det=a**4 / J**4,
        det_from_L=b**2 / (J**2 * m**2),
    )


@pytest.fixture(scope="module")
def sleigh_problem():
    return tdstar.chaplygin_sleigh_problem(**SLEIGH_P)


def test_sleigh_against_printed_formulas(sleigh_problem):
    """Projector, brackets (zero), l, equations, L, regularity: sections 3.2, 4.6."""
    system = sleigh_problem.system
    q, y, ydot, _, _ = random_points(3)

    def built(q, y, ydot):
        u = system.controls_from_motion(q, y, ydot)
        det = jnp.linalg.det(sleigh_problem.regularity_matrix(q, y, ydot))
        return dict(
            P=system.projector(q),
            lie=system.lie_bracket(q)[:, 0, 1],
            bracket=system.nonholonomic_bracket(q)[:, 0, 1],
            ell=system.restricted_lagrangian(q, y),
            ydot_free=system.nonholonomic_equations(q, y)[1],
            u_paper=u[::-1],
            L=sleigh_problem.lagrangian(q, y, ydot),
            det=det,
            det_from_L=det,
        )

    got = batched(built)(q, y, ydot)
    expected = batched(lambda q, y, ydot: sleigh_printed(q, y, ydot, **SLEIGH_P))(
        q, y, ydot
    )
    for key in expected:
        close(got[key], expected[key])
    # The complement projector kills D and fixes its orthogonal complement, spanned
    # by (-sin, cos, 0) for this metric.
    Qp = batched(system.complement_projector)(q)
    normal = np.stack([-np.sin(q[:, 2]), np.cos(q[:, 2]), 0 * q[:, 2]], axis=1)
    close(np.einsum("nij,nj->ni", Qp, normal), normal)


def test_sleigh_metric_readings():
    """Pin down which reading of the sleigh's print tdstar implements (section 3.2).

    The print gives the metric diag(m, m, J), a kinetic energy "of the centre of
    mass at distance a plus rotation", and l = y2^2/(2m) + b y1^2/(2J) with
    b = a^2 m / J. These cannot all hold:
    - diag(m, m, J) gives l with b = 1;
    - the text's kinetic energy (I the inertia about the centre of mass, J the
      frame's scale) gives b = (I + m a^2) / J, i.e. 1 + a^2 m / J for I = J, and a
      projector whose theta row is (-m a sin, m a cos, I + m a^2) / (I + m a^2),
      not the printed (0, 0, 1);
    - diag(m, m, b J) gives the printed l and P (test above).
    """
    m, J, b = SLEIGH_P["m"], SLEIGH_P["J"], SLEIGH_P["b"]
    q, y, *_ = random_points(4)
    basis = sleigh_system(m, J, b).basis

    printed_metric = NonholonomicSystem(Diagonal(jnp.array([m, m, J])), basis,
                                        nq=3, ny=2)
    ell = batched(printed_metric.restricted_lagrangian)(q, y)
    close(ell, y[:, 1] ** 2 / (2 * m) + y[:, 0] ** 2 / (2 * J))  # b = 1
    printed_ell = y[:, 1] ** 2 / (2 * m) + b * y[:, 0] ** 2 / (2 * J)
    assert np.max(np.abs(ell - printed_ell)) > 0.1

    a, inertia = 0.7, J  # I = J: the text's J thetadot^2 / 2
    text = NonholonomicSystem(
        CentreOfMassMetric(jnp.asarray(m), jnp.asarray(inertia), jnp.asarray(a)),
        basis, nq=3, ny=2,
    )
    ell_text = batched(text.restricted_lagrangian)(q, y)
    b_text = 1 + a**2 * m / J
    close(ell_text, y[:, 1] ** 2 / (2 * m) + b_text * y[:, 0] ** 2 / (2 * J))
    P_text = batched(text.projector)(q)
    th, Ic = q[:, 2], inertia + m * a**2
    close(P_text[:, 2], np.stack([-m * a * np.sin(th) / Ic, m * a * np.cos(th) / Ic,
                                  np.ones_like(th)], axis=1))
    # ... so that the printed P (theta row (0, 0, 1)) does not hold for it.
    assert np.max(np.abs(P_text[:, 2, :2])) > 0.1


def test_sleigh_lagrangian_submanifold(sleigh_problem):
    """Equations (eqlagsub) of section 4.2 for the sleigh, against Remark 4.2's print.

    From the definitions, with L = b^2 ydot1^2 / (2 J^2) + ydot2^2 / (2 m^2) (no q, y
    dependence) and rho as printed:
        mu_i = dL/dq^i - gamma_j d_i rho^j_A y^A:  mu_x = mu_y = 0,
            mu_theta = (y2 / m)(gamma_x sin - gamma_y cos);
        mu_A = dL/dy^A - gamma_j rho^j_A:  mu_1 = -gamma_theta / J,
            mu_2 = -(gamma_x cos + gamma_y sin) / m;
        gamma_1 = b^2 ydot1 / J^2, gamma_2 = ydot2 / m^2.
    The remark prints mu_1 = -b^2 gamma_theta / J and
    mu_2 = -m (gamma_x cos + gamma_y cos): a spurious b^2, m for 1/m, and cos for
    sin. The rest of the print agrees.
    """
    m, J, b = SLEIGH_P["m"], SLEIGH_P["J"], SLEIGH_P["b"]
    system = sleigh_problem.system
    q, y, ydot, gq, _ = random_points(15)

    def eqlagsub(q, y, ydot, gq):
        L = sleigh_problem.lagrangian
        mu_q = jax.grad(L, argnums=0)(q, y, ydot) - jax.grad(
            lambda q_: gq @ system.rho(q_) @ y)(q)
        mu_y = jax.grad(L, argnums=1)(q, y, ydot) - system.rho(q).T @ gq
        return mu_q, mu_y, jax.grad(L, argnums=2)(q, y, ydot)

    mu_q, mu_y, gamma = batched(eqlagsub)(q, y, ydot, gq)
    c, s_ = np.cos(q[:, 2]), np.sin(q[:, 2])
    gx, gy, gth = gq.T
    close(mu_q, np.stack([0 * c, 0 * c, y[:, 1] / m * (gx * s_ - gy * c)], axis=1))
    close(mu_y, np.stack([-gth / J, -(gx * c + gy * s_) / m], axis=1))
    close(gamma, np.stack([b**2 * ydot[:, 0] / J**2, ydot[:, 1] / m**2], axis=1))
    printed_mu = np.stack([-(b**2) * gth / J, -m * (gx * c + gy * c)], axis=1)
    assert np.min(np.max(np.abs(mu_y - printed_mu), axis=0)) > 0.1


# ---------------------------------------------------------------------------------
# The built Hamiltonians against the hand-written ones (tdstar.hamiltonians).
# ---------------------------------------------------------------------------------


HAND_WRITTEN = {
    "cvt": (lambda: tdstar.cvt(**CVT_P), lambda: tdstar.cvt_problem(**CVT_P)),
    "sleigh": (lambda: tdstar.chaplygin_sleigh(**SLEIGH_P),
               lambda: tdstar.chaplygin_sleigh_problem(**SLEIGH_P)),
    "obstacle": (lambda: tdstar.chaplygin_obstacle(**SLEIGH_P, x_C=0.5, y_C=0.3),
                 lambda: tdstar.chaplygin_obstacle_problem(**SLEIGH_P, x_C=0.5,
                                                           y_C=0.3)),
}


@pytest.mark.parametrize("name", list(HAND_WRITTEN))
def test_built_hamiltonian_equals_hand_written(name):
    """The library's problems built from mechanics: value, gradient and Hessian at 100
    points, in the entry-wise form of `.hamiltonian()` and the matrix form of
    `hamiltonian_value`; and the controls (the paper's labels permuted)."""
    hand_fn, problem_fn = HAND_WRITTEN[name]
    hand, problem = hand_fn(), problem_fn()
    q, y, _, pq, py = random_points(5, cvt=name == "cvt")
    z = np.concatenate([q, y, pq, py], axis=1)
    args = {"kappa": 0.25} if name == "obstacle" else None

    def evaluate(ham, hessian=True):
        fn = jax.vmap(lambda z_: dict(
            H=ham(z_, args), grad=jax.grad(ham)(z_, args),
            hess=jax.hessian(ham)(z_, args) if hessian else None,
            u=ham.optimal_controls(z_, args),
        ))
        return eqx.filter_jit(fn)(jnp.asarray(z))

    expected = evaluate(hand)
    expected["u"] = expected["u"][:, ::-1]
    got = evaluate(problem.hamiltonian())
    for key in expected:
        close(got[key], expected[key])
    matrix_form = tdstar.Hamiltonian(problem.hamiltonian_value, nq=3, ny=2,
                                     optimal_controls_fn=problem.hamiltonian().optimal_controls_fn)
    got = evaluate(matrix_form)
    for key in expected:
        close(got[key], expected[key])


def test_kappa_is_traced():
    """A new kappa in `args` reuses the compiled vector field (no recompilation)."""
    traces = []

    class Counting(eqx.Module):
        cost: eqx.Module

        def __call__(self, q, y, u, args):
            traces.append(None)
            return self.cost(q, y, u, args)

    obstacle = tdstar.chaplygin_obstacle_problem(**SLEIGH_P)
    problem = OptimalControlProblem(obstacle.system, Counting(obstacle.cost),
                                    quadratic=True)
    H = problem.hamiltonian()
    vf = eqx.filter_jit(H.vector_field)
    z = jnp.linspace(0.1, 1.0, 10)
    v1 = vf(0.0, z, {"kappa": jnp.asarray(0.1)})
    n = len(traces)
    v2 = vf(0.0, z, {"kappa": jnp.asarray(0.5)})
    assert len(traces) == n
    # kappa enters only pdot_x, pdot_y = -dH/dx, -dH/dy, linearly.
    assert np.max(np.abs(v2 - v1)) > 0
    close(np.asarray(v2 - v1)[[0, 1, 2, 3, 4, 7, 8, 9]], np.zeros(8))


# ---------------------------------------------------------------------------------
# The connection beyond the paper.
# ---------------------------------------------------------------------------------


def test_holonomic_sphere_christoffel():
    """D = TQ on the sphere, coordinate frame: the standard Christoffel symbols.

    Metric R^2 (dtheta^2 + sin^2 theta dphi^2): Gamma^theta_phiphi = -sin cos,
    Gamma^phi_thetaphi = Gamma^phi_phitheta = cot theta, the rest zero.
    """
    R = 1.7
    system = NonholonomicSystem(
        lambda q, args: R**2 * jnp.diag(jnp.array([1.0, jnp.sin(q[0]) ** 2])),
        lambda q, args: jnp.eye(2), nq=2, ny=2,
    )
    rng = np.random.default_rng(6)
    q = np.stack([rng.uniform(0.2, np.pi - 0.2, N_POINTS),
                  rng.uniform(-3, 3, N_POINTS)], axis=1)
    Gamma = batched(system.christoffel)(q)
    th = q[:, 0]
    expected = np.zeros((N_POINTS, 2, 2, 2))
    expected[:, 0, 1, 1] = -np.sin(th) * np.cos(th)
    expected[:, 1, 0, 1] = expected[:, 1, 1, 0] = np.cos(th) / np.sin(th)
    close(Gamma, expected)
    # A coordinate frame has no brackets.
    close(batched(system.lie_bracket)(q), np.zeros((N_POINTS, 2, 2, 2)))


def test_holonomic_polar_orthonormal_frame():
    """D = TR^2 in polar coordinates with the orthonormal frame e_1 = d/dr,
    e_2 = (1/r) d/dphi: a holonomic distribution whose frame has brackets,
    [e_1, e_2] = -(1/r) e_2. The Levi-Civita connection of the plane gives
    nabla_{e_2} e_2 = -(1/r) e_1, nabla_{e_2} e_1 = (1/r) e_2, nabla_{e_1} = 0:
    Gamma^1_22 = -1/r, Gamma^2_21 = 1/r, the rest zero."""
    system = NonholonomicSystem(
        lambda q, args: jnp.diag(jnp.array([1.0, q[0] ** 2])),
        lambda q, args: jnp.diag(jnp.array([1.0, 1 / q[0]])), nq=2, ny=2,
    )
    rng = np.random.default_rng(7)
    q = np.stack([rng.uniform(0.3, 3, N_POINTS), rng.uniform(-3, 3, N_POINTS)], 1)
    Gamma = batched(system.christoffel)(q)
    r = q[:, 0]
    expected = np.zeros((N_POINTS, 2, 2, 2))
    expected[:, 0, 1, 1] = -1 / r
    expected[:, 1, 1, 0] = 1 / r
    close(Gamma, expected)
    C = batched(system.structure_functions)(q)
    expected_C = np.zeros((N_POINTS, 2, 2, 2))
    expected_C[:, 1, 0, 1], expected_C[:, 1, 1, 0] = -1 / r, 1 / r
    close(C, expected_C)


class RandomMetric(eqx.Module):
    """G(q) = I + A(q) A(q)^T, A(q) = A0 + sum_l sin(q_l) A_l: smooth, SPD."""

    A: jax.Array  # (n + 1, n, n)

    def __call__(self, q, args):
        A = self.A[0] + jnp.einsum("l,lij->ij", jnp.sin(q), self.A[1:])
        return jnp.eye(q.shape[0]) + A @ A.T


class RandomBasis(eqx.Module):
    """rho(q) = R0 + sum_l cos(q_l) R_l + q_0 q_1 R_{n+1}: a generic frame."""

    R: jax.Array  # (n + 2, n, k)

    def __call__(self, q, args):
        n = q.shape[0]
        return (self.R[0] + jnp.einsum("l,lij->ij", jnp.cos(q), self.R[1 : n + 1])
                + q[0] * q[1] * self.R[n + 1])


class RandomPotential(eqx.Module):
    c: jax.Array

    def __call__(self, q, args):
        return jnp.sum(self.c * jnp.sin(q)) + 0.5 * jnp.sum(q**2) * args["g"]


def random_system(seed=8, n=4, k=2):
    rng = np.random.default_rng(seed)
    return NonholonomicSystem(
        RandomMetric(jnp.asarray(0.5 * rng.normal(size=(n + 1, n, n)))),
        RandomBasis(jnp.asarray(rng.normal(size=(n + 2, n, k)))),
        RandomPotential(jnp.asarray(rng.normal(size=n))),
        nq=n, ny=k,
    )


RANDOM_ARGS = {"g": 0.8}


@pytest.fixture(scope="module")
def random_sys():
    return random_system()


def test_connection_identities_random_system(random_sys):
    """Metricity, the torsion identity against an independently computed bracket,
    the projectors, and the spray against the Koszul symbols, at 100 points."""
    system, args = random_sys, RANDOM_ARGS
    rng = np.random.default_rng(9)
    q, y = rng.normal(size=(N_POINTS, 4)), rng.normal(size=(N_POINTS, 2))

    def one(q, y):
        rho, G = system.basis(q, args), system.metric(q, args)
        g = rho.T @ G @ rho
        Gamma = system.christoffel(q, args)
        # e_A(g_BD), by a forward derivative of g along each e_A.
        e_g = jax.vmap(lambda v: jax.jvp(
            lambda q_: system.basis(q_, args).T @ system.metric(q_, args)
            @ system.basis(q_, args), (q,), (v,))[1])(rho.T)
        metricity = e_g - (jnp.einsum("eab,ed->abd", Gamma, g)
                           + jnp.einsum("ead,be->abd", Gamma, g))
        # The Lie bracket from directional derivatives of the vector fields
        # (not from the Jacobian that the library uses), projected by solving
        # g c = rho^T G v for the frame components.
        def field(A):
            return lambda q_: system.basis(q_, args)[:, A]

        def lie(A, B):
            dB = jax.jvp(field(B), (q,), (rho[:, A],))[1]
            dA = jax.jvp(field(A), (q,), (rho[:, B],))[1]
            return dB - dA

        C = jnp.stack([jnp.stack([jnp.linalg.solve(g, rho.T @ G @ lie(A, B))
                                  for B in range(2)], axis=-1)
                       for A in range(2)], axis=-2)  # [C, A, B]
        torsion = Gamma - jnp.swapaxes(Gamma, 1, 2) - C
        P = system.projector(q, args)
        Qc = system.complement_projector(q, args)
        spray_koszul = g @ jnp.einsum("cab,a,b->c", Gamma, y, y)
        return dict(
            metricity=metricity, torsion=torsion,
            PP=P @ P - P, Prho=P @ rho - rho, GP=G @ P - (G @ P).T, PQ=P @ Qc,
            spray=system.spray(q, y, args) - spray_koszul,
            structure=system.structure_functions(q, args) - C,
        ), dict(g=g, Gamma=Gamma, P=P)

    residuals, scales = batched(one)(q, y)
    # Residuals of identities: zero to round-off of the quantities' scale.
    scale = max(float(np.max(np.abs(s))) for s in scales.values())
    for key, r in residuals.items():
        assert np.max(np.abs(r)) <= RTOL * scale, (key, np.max(np.abs(r)), scale)


def test_equations_match_lagrange_multipliers_in_coordinates(random_sys):
    """Section 2's Lagrange multiplier rule in coordinates, solved independently.

    With the constraint 1-forms mu^a (a basis of the annihilator of D, here the
    null space of rho^T), the Lagrange-d'Alembert equations with a force F are
        G qddot + (D_qdot G) qdot - (1/2) grad <qdot, G qdot> + grad V = F + mu^T lam,
        mu qddot + (D_qdot mu) qdot = 0,
    a linear system for (qddot, lam). The frame equations must give the same
    qddot = d/dt (rho y) = (D_qdot rho) y + rho ydot, with the force controls
    u = rho^T F (the virtual work of F on e_A).
    """
    system, args = random_sys, RANDOM_ARGS
    n, k = 4, 2

    def mu_of(q):
        # A smooth basis of the annihilator of D: rows of the Euclidean projector
        # onto D's Euclidean complement annihilate D (any basis serves the
        # multiplier rule); n - k of them are independent at these points.
        r = system.basis(q, args)
        return (jnp.eye(n) - r @ jnp.linalg.solve(r.T @ r, r.T))[: n - k]

    def one(q, y, F):
        rho, G = system.basis(q, args), system.metric(q, args)
        qdot = rho @ y
        dG = jax.jvp(lambda q_: system.metric(q_, args), (q,), (qdot,))[1]
        grad_ke = jax.grad(lambda q_: qdot @ system.metric(q_, args) @ qdot)(q)
        grad_V = jax.grad(system.potential)(q, args)
        mu = mu_of(q)
        dmu = jax.jvp(mu_of, (q,), (qdot,))[1]
        K = jnp.block([[G, -mu.T], [mu, jnp.zeros((n - k, n - k))]])
        rhs = jnp.concatenate([F - dG @ qdot + 0.5 * grad_ke - grad_V, -dmu @ qdot])
        qddot = jnp.linalg.solve(K, rhs)[:n]

        u = rho.T @ F
        _, ydot = system.controlled_equations(q, y, u, args)
        drho = jax.jvp(lambda q_: system.basis(q_, args), (q,), (qdot,))[1]
        _, ydot0 = system.nonholonomic_equations(q, y, args)
        _, ydot_u0 = system.controlled_equations(q, y, jnp.zeros(k), args)
        acc = system.controls_from_motion(q, y, ydot, args, controls="acceleration")
        _, ydot_acc = system.controlled_equations(q, y, acc, args,
                                                  controls="acceleration")
        g = rho.T @ G @ rho
        return (
            dict(qddot=drho @ y + rho @ ydot, ydot0=ydot0, ydot_acc=ydot_acc,
                 acc=acc),
            # The acceleration convention, u^C = ydot^C + Gamma y y + (G^D)^-1 e(V),
            # is the force convention raised by G^D; the unforced equations are the
            # u = 0 case.
            dict(qddot=qddot, ydot0=ydot_u0, ydot_acc=ydot,
                 acc=jnp.linalg.solve(g, u)),
            jnp.linalg.matrix_rank(mu),
        )

    rng = np.random.default_rng(10)
    q, y, F = (rng.normal(size=(N_POINTS, d)) for d in (n, k, n))
    got, expected, rank = batched(one)(q, y, F)
    assert np.all(np.asarray(rank) == n - k)
    for key in expected:
        close(got[key], expected[key], rtol=1e-11)


# ---------------------------------------------------------------------------------
# The paper's equivalence claim (section 4.4): Hamilton's equations of the built H
# and the Euler-Lagrange equations with multipliers (eqELmulti) of L.
# ---------------------------------------------------------------------------------


def multiplier_vector_field(L, rho_fn, nq, ny):
    """Equation (eqELmulti) as a first-order system in s = (q, y, v = ydot, lam):

        qdot = rho y,   ydot = v,
        d/dt dL/dv = dL/dy - rho^T lam, i.e.
            L_vv vdot = L_y - rho^T lam - L_vq qdot - L_vy v,
        lamdot_i = dL/dq^i - lam_j d_i rho^j_A y^A.

    Written from L and rho only, with no Legendre transform."""

    def field(t, s, args):
        q, y, v, lam = s[:nq], s[nq:nq + ny], s[nq + ny:nq + 2 * ny], s[nq + 2 * ny:]
        rho = rho_fn(q, args)
        qdot = rho @ y
        L_v = lambda q_, y_, v_: jax.grad(L, argnums=2)(q_, y_, v_, args)  # noqa: E731
        L_vv = jax.jacfwd(L_v, argnums=2)(q, y, v)
        L_vq = jax.jacfwd(L_v, argnums=0)(q, y, v)
        L_vy = jax.jacfwd(L_v, argnums=1)(q, y, v)
        L_y = jax.grad(L, argnums=1)(q, y, v, args)
        L_q = jax.grad(L, argnums=0)(q, y, v, args)
        vdot = jnp.linalg.solve(L_vv, L_y - rho.T @ lam - L_vq @ qdot - L_vy @ v)
        lamdot = L_q - jax.grad(lambda q_: lam @ rho_fn(q_, args) @ y)(q)
        return jnp.concatenate([qdot, v, vdot, lamdot])

    return field


@eqx.filter_jit
def legendre_inverse_by_newton(L, q, y, py, args):
    """Solve dL/dv (q, y, v) = py for v by Newton's method, here in the test."""
    L_v = jax.grad(L, argnums=2)

    def step(_, v):
        r = L_v(q, y, v, args) - py
        return v - jnp.linalg.solve(jax.hessian(L, argnums=2)(q, y, v, args), r)

    v = jax.lax.fori_loop(0, 60, step, jnp.zeros_like(y))
    return v, jnp.max(jnp.abs(L_v(q, y, v, args) - py))


def integrate_multipliers(L, rho_fn, nq, ny, s0, ts, args):
    """eqELmulti integrated by scipy's DOP853 (an integrator independent of tdstar's)
    at tolerance 1e-13; returns the states at `ts`."""
    from scipy.integrate import solve_ivp

    field = jax.jit(multiplier_vector_field(L, rho_fn, nq, ny))
    # The field is autonomous; a fixed t keeps one compiled signature.
    out = solve_ivp(lambda t, s: np.asarray(field(0.0, s, args)), (0.0, float(ts[-1])),
                    np.asarray(s0), method="DOP853", t_eval=np.asarray(ts),
                    rtol=1e-13, atol=1e-13)
    assert out.success, out.message
    return out.y.T


def multiplier_side(H, L, rho_fn, z0, ts, args):
    """The multiplier side from the data corresponding to `z0 = (q, y, pq, py)`:
    lam = pq and v = ydot from py = dL/dv. Returns (q, y, lam, dL/dv) at `ts`, in the
    layout of the flat state, and the multiplier states."""
    nq, ny = H.nq, H.ny
    q0, y0, pq0, py0 = H.split(jnp.asarray(z0))
    v0, residual = legendre_inverse_by_newton(L, q0, y0, py0, args)
    assert residual <= 1e-13 * (1 + np.max(np.abs(py0)))
    s = integrate_multipliers(L, rho_fn, nq, ny, np.concatenate([q0, y0, v0, pq0]),
                              ts, args)
    q, y, v, lam = s[:, :nq], s[:, nq:nq + ny], s[:, nq + ny:nq + 2 * ny], s[:, -nq:]
    py = jax.jit(jax.vmap(lambda q_, y_, v_: jax.grad(L, argnums=2)(q_, y_, v_, args)))(
        q, y, v)
    return np.concatenate([q, y, lam, np.asarray(py)], axis=1), s


def compare_with_multipliers(H, L, rho_fn, z0, args, T=1.0):
    """Both sides from corresponding data at 4 times in (0, T]: the max difference
    of (q, y, pq vs lam, py vs dL/dv), and the multiplier states."""
    ts = np.linspace(0.0, T, 5)[1:]
    lagrange, s = multiplier_side(H, L, rho_fn, z0, ts, args)
    # Tsit5 rather than Dopri8: the same 1e-13 tolerance, and less to compile.
    tol = 1e-13
    zs = tdstar.flow(H, jnp.asarray(z0), 0.0, jnp.asarray(ts), args,
                     integrator=tdstar.Adaptive(dfx.Tsit5(), rtol=tol, atol=tol,
                                                max_steps=100_000))
    return float(np.max(np.abs(lagrange - np.asarray(zs)))), s


def test_equivalence_cvt_printed_lagrangian():
    """The CVT's printed L (section 3.1) in eqELmulti vs the flow of the built H."""
    J1, J2, m = CVT_P["J1"], CVT_P["J2"], CVT_P["m"]

    def L(q, y, v, args):
        x = q[2]
        A, B = J1 * (1 - x) - J2 * x, (1 - x) ** 2 * J1 + J2 * x**2
        return 0.5 * (v[1] * B - y[0] * y[1] * A / m) ** 2 + v[0] ** 2 / (2 * m**2)

    def rho_fn(q, args):
        x = q[2]
        return jnp.array([[0.0, 1 - x], [0.0, x], [1 / m, 0.0]])

    H = tdstar.cvt_problem(J1, J2, m).hamiltonian()
    z0 = jnp.array([0.1, -0.2, 0.4, 0.3, -0.5, 0.2, -0.1, 0.3, 0.4, -0.2])
    err, s = compare_with_multipliers(H, L, rho_fn, z0, None)
    assert err <= 1e-9, err
    # Not a trivial motion: x moves and the multipliers change.
    assert np.ptp(np.asarray(s[:, 2])) > 0.05 and np.ptp(np.asarray(s[:, -1])) > 0.05


def _random_cost(q, y, u, args):
    # A q-dependent quadratic cost with a linear term.
    W = jnp.array([[2.0 + jnp.sin(q[0]), 0.3], [0.3, 1.0 + q[1] ** 2]])
    return 0.5 * u @ W @ u + 0.2 * jnp.sum(y * u) + jnp.cos(q[2])


def random_acceleration_problem():
    """The random 3-dimensional system with potential, `_random_cost` and
    acceleration controls: built of module-level parts, so that the same problem
    built again has the structure found for the first (`structure_of`'s cache, by
    value): its analysis (`_find_structure`, exact algebra over the generic
    entries) takes 3-5 s of CPU, 13-17 s before polynomial.py collected its terms in
    one dict."""
    return OptimalControlProblem(random_system(seed=14, n=3, k=2), _random_cost,
                                 controls="acceleration", quadratic=True)


def test_equivalence_random_system():
    """A random 3-dimensional system with potential and a q-dependent quadratic cost,
    acceleration controls: eqELmulti of the built L vs the flow of the built H."""
    problem = random_acceleration_problem()
    random_sys = problem.system
    rng = np.random.default_rng(11)
    z0 = jnp.asarray(0.3 * rng.normal(size=10))
    err, _ = compare_with_multipliers(
        problem.hamiltonian(), problem.lagrangian,
        lambda q, args: random_sys.basis(q, args), z0, RANDOM_ARGS)
    assert err <= 1e-9, err


# ---------------------------------------------------------------------------------
# A non-quadratic, strictly convex cost: Newton's inverse of the Legendre transform.
# ---------------------------------------------------------------------------------


def cosh_sleigh_printed_H(z, m, J, b):
    r"""The sleigh with C = cosh(u_1) + cosh(u_2) - 2, derived by hand.

    With Gamma = 0 and V = 0, u = G^D ydot = (b ydot1 / J, ydot2 / m) and the
    maximum condition dC/du = (G^D)^{-1} py gives sinh(u) = w = (J p1 / b, m p2). So
    H = pq.rho y + max_u (w.u - C(u)) = pq.rho y + sum_A C*(w_A) with the convex
    conjugate of cosh(u) - 1, C*(w) = w asinh(w) - sqrt(1 + w^2) + 1."""
    x, y_, th, y1, y2, px, py_, pth, p1, p2 = z
    w = jnp.array([J * p1 / b, m * p2])
    conj = jnp.sum(w * jnp.arcsinh(w) - jnp.sqrt(1 + w**2) + 1)
    return (px * jnp.cos(th) * y2 / m + py_ * jnp.sin(th) * y2 / m + pth * y1 / J
            + conj)


@pytest.fixture(scope="module")
def cosh_sleigh():
    p = dict(m=1.0, J=1.0, b=1.0)
    return p, OptimalControlProblem(sleigh_system(**p), cosh_cost)


def test_cosh_cost_hamiltonian_closed_form(cosh_sleigh):
    """Value, gradient, Hessian and controls against the closed-form conjugate."""
    p, problem = cosh_sleigh
    q, y, _, pq, py = random_points(12)
    z = jnp.asarray(np.concatenate([q, y, pq, 2 * py], axis=1))
    H = problem.hamiltonian()

    def both(z):
        hand = lambda z_: cosh_sleigh_printed_H(z_, **p)  # noqa: E731
        u = H.optimal_controls(z)
        return (dict(H=H(z), g=jax.grad(H)(z), h=jax.hessian(H)(z), u=u),
                dict(H=hand(z), g=jax.grad(hand)(z), h=jax.hessian(hand)(z),
                     u=jnp.arcsinh(jnp.array([p["J"] * z[8] / p["b"], p["m"] * z[9]]))))

    got, expected = eqx.filter_jit(jax.vmap(both))(z)
    for key in expected:
        close(got[key], expected[key])


def test_cosh_cost_shooting_and_equivalence(cosh_sleigh):
    """A shooting solution with the Newton-built H, checked directly against the
    first-order optimality conditions: the Euler-Lagrange equations with multipliers
    (eqELmulti) of the cosh L, written from the printed controlled equations and
    integrated from the solution's initial data, reproduce the extremal (the paper's
    equivalence claim, to 1e-9 along it) and reach the prescribed end state."""
    p, problem = cosh_sleigh
    m, J, b = p["m"], p["J"], p["b"]

    def L(q, y, v, args):
        # Section 3.2's controlled equations: paper's u1 = ydot2 / m, u2 = b ydot1/J.
        return jnp.cosh(v[1] / m) + jnp.cosh(b * v[0] / J) - 2

    def rho_fn(q, args):
        th = q[2]
        return jnp.array([[0.0, jnp.cos(th) / m], [0.0, jnp.sin(th) / m],
                          [1 / J, 0.0]])

    H = problem.hamiltonian()
    T, target = 2.0, np.array([0.6, 0.2, 0.3])
    bvp = tdstar.BVP(H, 0.0, T, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=target, y=[0.0, 0.0]))
    sol = tdstar.solve(bvp, None, segments=4, steps=16, max_steps=200,
                       root_finder=optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10))
    assert float(sol.residual) <= 1e-10
    # The shooting nodes are the flow of H (Gauss-Legendre, order 6, 16 steps per
    # segment, whose truncation error is ~1e-11 here) at t = 0, 0.5, ..., 2.
    lagrange, s = multiplier_side(H, L, rho_fn, sol.zs[0], sol.ts[1:], None)
    err = float(np.max(np.abs(lagrange - np.asarray(sol.zs[1:]))))
    assert err <= 1e-9, err
    close(s[-1, :3], target, rtol=1e-9)
    close(s[-1, 3:5], np.zeros(2), rtol=1e-9)
    # The controls are not small: the cost is far from its quadratic approximation
    # cosh(u) - 1 ~ u^2 / 2, so the Newton inverse is exercised.
    u = np.asarray(eqx.filter_jit(lambda zs: jax.vmap(H.optimal_controls)(zs))(sol.zs))
    assert np.max(np.abs(u)) > 1.0


# ---------------------------------------------------------------------------------
# A system from outside the paper: the vertical rolling disk on an inclined plane.
# ---------------------------------------------------------------------------------


def test_rolling_disk_hand_derived():
    """The rolling disk of examples/rolling_disk.py against its Hamiltonian by hand.

    q = (x, y, theta, phi), e_1 = R cos(phi) d/dx + R sin(phi) d/dy + d/dtheta (roll),
    e_2 = d/dphi (turn), G = diag(m, m, I, K), V = m g sin(alpha) x. Then
    G^D = diag(I + m R^2, K) =: diag(M, K), constant; [e_1, e_2] =
    (R sin, -R cos, 0, 0) is G-orthogonal to D, so Gamma = 0; e_1(V) = m g sin(alpha)
    R cos(phi). With forces and C = |u|^2 / 2: w = (G^D)^{-1} py = u and
    H = |w|^2 / 2 - w.(e(V)) + pq.rho y, i.e.
    H = p1^2/(2M^2) + p2^2/(2K^2) - p1 m g sin(alpha) R cos(phi) / M
        + y1 (p_x R cos(phi) + p_y R sin(phi) + p_theta) + p_phi y2.
    """
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).parents[1] / "examples" / "rolling_disk.py"
    spec = importlib.util.spec_from_file_location("rolling_disk", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    params = dict(m=1.2, R=0.4, I=0.1, K=0.05, g=9.81, alpha=0.2)
    H = module.rolling_disk_problem().hamiltonian()
    args = {k: jnp.asarray(v) for k, v in params.items()}

    def hand(z):
        x, y, th, ph, y1, y2, px, py_, pth, pph, p1, p2 = z
        m, R, I, K, g, al = (params[k]
                             for k in ("m", "R", "I", "K", "g", "alpha"))
        M = I + m * R**2
        return (p1**2 / (2 * M**2) + p2**2 / (2 * K**2)
                - p1 * m * g * np.sin(al) * R * jnp.cos(ph) / M
                + y1 * (px * R * jnp.cos(ph) + py_ * R * jnp.sin(ph) + pth)
                + pph * y2)

    z = jnp.asarray(np.random.default_rng(13).normal(size=(N_POINTS, 12)))
    got = eqx.filter_jit(jax.vmap(lambda z_: (H(z_, args), jax.grad(H)(z_, args))))(z)
    expected = jax.jit(jax.vmap(lambda z_: (hand(z_), jax.grad(hand)(z_))))(z)
    close(got, expected)


# ---------------------------------------------------------------------------------
# The structure the built Hamiltonian is written over (what makes it compile to about
# the arithmetic of a hand-derived one).
# ---------------------------------------------------------------------------------


def test_structure_of_the_paper_systems():
    """The entries read off the programs are those a derivation by hand finds.

    Sleigh: rho has the entries X1^theta, X2^x, X2^y; G^D is diagonal (no term of
    the off-diagonal entry is non-zero, by data flow); G^D_22 = m (cos^2 + sin^2) / m^2
    is free of theta and the spray's second component, whose two terms cancel
    (Gamma = 0, section 3.2), is zero, both by exact algebra (`_by_algebra`: data
    flow alone keeps both); the first has no non-zero term. CVT: G^D = diag(1/m,
    B(x)) depends on x, and the only non-zero symbol Gamma^2_12
    (test_cvt_christoffel_closed_form) leaves the spray's second component alone. A
    generic system keeps everything."""
    from tdstar._model.structure import _find_structure, structure_of

    sleigh = _find_structure(tdstar.chaplygin_obstacle_problem(**SLEIGH_P),
                             {"kappa": 0.25})
    assert sleigh.rho == ((0, 1), (1, 1), (2, 0))
    assert sleigh.metric == ((0, 0), (1, 1), (2, 2))
    assert sleigh.restricted == ((0, 0), (1, 1))
    assert sleigh.restricted_at is not None
    assert sleigh.spray == () and sleigh.force == ()
    assert sleigh.rho_dot == ((0, 1), (1, 1)) and sleigh.metric_dot == ()
    # |u|^2 / 2: W = I and g = 0, numbers.
    assert sleigh.cost_hessian == ((0, 0), (1, 1))
    assert sleigh.cost_hessian_value == (1.0, 1.0) and sleigh.cost_gradient == ()
    cvt = _find_structure(tdstar.cvt_problem(**CVT_P), None)
    assert cvt.restricted == ((0, 0), (1, 1)) and cvt.restricted_at is None
    assert cvt.spray == (1,)
    # The generic system of test_equivalence_random_system, whose structure that
    # test found (`structure_of`: `_find_structure` once per problem; the entries
    # asserted are the system's, whatever the cost).
    generic = structure_of(random_acceleration_problem(), RANDOM_ARGS)
    assert len(generic.rho) == 6 and len(generic.metric) == 9
    assert generic.restricted == ((0, 0), (0, 1), (1, 1))
    assert generic.restricted_at is None
    assert generic.spray == (0, 1) and generic.force == (0, 1)


# Functions that the old sampled structure (q in (0.2, 0.8), args in (0.5, 1.5))
# took for constants: each is constant on that box and not outside it (issue 33).
# `on = 0` is the same problem with the feature replaced by its value on the box.
class _Feature(eqx.Module):
    case: str = eqx.field(static=True)
    on: float = eqx.field(static=True)

    def cost(self, q, y, u, args):
        weight, linear = 1.0, 0.0
        if self.case == "weight":
            weight = 1 + self.on * 10 * jax.nn.relu(q[0] - 1) ** 2
        elif self.case == "switch":
            weight = jnp.where(args["a"] > 2, 1.0 + 3.0 * self.on, 1.0)
        elif self.case == "linear":
            linear = self.on * jax.nn.relu(q[1] - 1) * u[0]
        return 0.5 * weight * jnp.sum(u**2) + linear

    def potential(self, q, args):
        return self.on * 3.0 * jax.nn.relu(q[0] - 1) ** 2

    def frame(self, q, args):
        # The sleigh's frame (m = J = 1) with X1^x zero for x < 1.
        th = q[2]
        zero = jnp.zeros_like(th)
        X1 = jnp.stack([self.on * jax.nn.relu(q[0] - 1), zero, 1.0 + zero])
        X2 = jnp.stack([jnp.cos(th), jnp.sin(th), zero])
        return jnp.stack([X1, X2], axis=1)


def _feature_problem(case, on):
    f = _Feature(case, on)
    sleigh = sleigh_system(**SLEIGH_P)
    system = NonholonomicSystem(
        sleigh.metric, f.frame if case == "frame" else sleigh.basis,
        f.potential if case == "potential" else None, nq=3, ny=2)
    return OptimalControlProblem(system, f.cost, quadratic=True)


@pytest.mark.parametrize("case", ["weight", "switch", "potential", "frame", "linear"])
def test_structure_does_not_depend_on_sampled_values(case):
    """Costs, potentials and frames that are constant (or zero) on a box of sample
    points and not outside it: the built Hamiltonian equals the matrix form
    `hamiltonian_value` (which takes no structure) in value and gradient at points
    outside the box (x, y in (1.5, 3), args["a"] = 3), to 1e-12. Before the
    structure came from the program (issue 33), each was baked in as its value on the
    box, and solves converged to the box problem's cost."""
    args = {"a": 3.0}
    rng = np.random.default_rng(23)
    z = rng.normal(size=(20, 10))
    z[:, :2] = rng.uniform(1.5, 3.0, size=(20, 2))
    z = jnp.asarray(z)

    def evaluate(H):
        return eqx.filter_jit(jax.vmap(lambda z_: (H(z_, args),
                                                   jax.grad(H)(z_, args))))(z)

    problem = _feature_problem(case, 1.0)
    got = evaluate(problem.hamiltonian())
    expected = evaluate(tdstar.Hamiltonian(problem.hamiltonian_value, nq=3, ny=2))
    box = _feature_problem(case, 0.0)
    on_box = evaluate(tdstar.Hamiltonian(box.hamiltonian_value, nq=3, ny=2))
    # The feature does change H there (else the test could not fail).
    assert max_abs_diff(expected, on_box) > 1e-2
    close(got, expected, rtol=1e-12)


class ZeroEntry(eqx.Module):
    """A generic frame with its entry (0, 1) zero for every q."""

    basis: eqx.Module

    def __call__(self, q, args):
        return self.basis(q, args).at[0, 1].set(0.0)


@pytest.mark.parametrize("controls", ["force", "acceleration"])
def test_entry_form_is_the_matrix_form_generic(controls):
    """On a generic system with one zero in its frame (a dense metric depending on q,
    the spray, a potential, a q-dependent quadratic cost with a linear term), the
    entry-wise Hamiltonian is the matrix-form `hamiltonian_value`: value and gradient
    at 100 points; and so is the entry-wise Lagrangian (`OptimalControlProblem.
    lagrangian`) with its gradient."""
    dense = random_system(seed=14, n=3, k=2)
    system = NonholonomicSystem(dense.metric, ZeroEntry(dense.basis), dense.potential,
                                nq=3, ny=2)
    problem = OptimalControlProblem(system, _random_cost, controls=controls,
                                    quadratic=True)
    built = problem.hamiltonian()
    matrix = tdstar.Hamiltonian(problem.hamiltonian_value, nq=3, ny=2)
    z = jnp.asarray(0.5 * np.random.default_rng(17).normal(size=(N_POINTS, 10)))

    def evaluate(H):
        return eqx.filter_jit(jax.vmap(lambda z_: (
            H(z_, RANDOM_ARGS), jax.grad(H)(z_, RANDOM_ARGS))))(z)

    from tdstar._model.problem import built_lagrangian
    from tdstar._model.structure import structure_of

    # (`structure_of`: the structure that `built` then reads, found once.)
    assert structure_of(problem, RANDOM_ARGS).folds(3, 2)
    close(evaluate(built), evaluate(matrix))

    # The Lagrangian that `tdstar.direct` differentiates, over the same entries:
    # value and gradient in (q, y, ydot) against the matrix form's. (Its Hessian is
    # that of the same function through the entries' own derivative rules, which
    # test_entry_derivatives_are_autodiff_of_the_entries checks to third order; the
    # matrix form's Hessian here would take 15 s to trace and compile.)
    lean = built_lagrangian(problem, built)

    def lagrangian(L):
        def f(v):
            return L(v[:3], v[3:5], v[5:], RANDOM_ARGS)

        return eqx.filter_jit(jax.vmap(lambda v: (f(v), jax.grad(f)(v))))(z[:, :7])

    close(lagrangian(lean), lagrangian(problem.lagrangian))


class ScaledFrame(eqx.Module):
    """A frame that depends on `args` too: `g * basis(q)`."""

    basis: eqx.Module

    def __call__(self, q, args):
        return args["g"] * self.basis(q, args)


@pytest.mark.parametrize("name", ["sleigh", "cvt", "generic"])
def test_entry_derivatives_are_autodiff_of_the_entries(name):
    """The built Hamiltonian takes the frame's and the metric's entries with their own
    derivative rule (`_lean_entries`): it agrees with plain autodiff of the same
    entries, to 1e-13, in value, in first, second and third derivatives in q in
    every order of forward and reverse mode (the generic system: the orders tdstar
    composes, and pure forward mode), and in derivatives in a parameter that comes
    through `args` (closed over), at 20 random points."""
    from tdstar._model.entries import _lean_entries
    from tdstar._model.structure import _find_structure

    if name == "generic":
        dense = random_system(seed=14, n=3, k=2)
        system = NonholonomicSystem(dense.metric, ScaledFrame(ZeroEntry(dense.basis)),
                                    nq=3, ny=2)
    else:
        system = (sleigh_system(**SLEIGH_P) if name == "sleigh"
                  else tdstar.cvt_problem(**CVT_P).system)
        system = NonholonomicSystem(system.metric, ScaledFrame(system.basis),
                                    nq=3, ny=2)
    S = _find_structure(OptimalControlProblem(system, _quadratic_cost,
                                              quadratic=True), RANDOM_ARGS)
    assert len(S.rho_entry_partials) == len(S.rho) > 0
    for user, pattern, partials in ((system.rho, S.rho, S.rho_entry_partials),
                                    (system.G, S.metric, S.metric_entry_partials)):

        def lean(q, g, user=user, pattern=pattern, partials=partials):
            fn = lambda q_: user(q_, {"g": g})  # noqa: E731
            return jnp.stack(list(_lean_entries(fn, q, pattern, partials).values()))

        def plain(q, g, user=user, pattern=pattern):
            v = user(q, {"g": g})
            return jnp.stack([v[idx] for idx in pattern])

        def derivatives(f):
            jf, jr = jax.jacfwd, jax.jacrev
            kinds = dict(
                value=lambda q, g: f(q, g), fwd=lambda q, g: jf(f)(q, g),
                rev=lambda q, g: jr(f)(q, g), fwd_rev=lambda q, g: jf(jr(f))(q, g),
                rev_fwd=lambda q, g: jr(jf(f))(q, g),
                rev_rev=lambda q, g: jr(jr(f))(q, g),
                fwd3=lambda q, g: jf(jf(jf(f)))(q, g),
                rev3=lambda q, g: jr(jr(jr(f)))(q, g),
                g=lambda q, g: jr(f, argnums=1)(q, g),
                g_q=lambda q, g: jf(jr(f), argnums=1)(q, g),
                q_g=lambda q, g: jr(jf(f, argnums=1))(q, g),
            )
            if name == "generic":
                # The generic system's fourteen entries (all of the frame's and the
                # metric's) make the nested rules costly to trace: here only the
                # orders tdstar composes (the vector field is a gradient, the
                # flow's Jacobian and Gauss-Legendre's stage Jacobian forward over
                # it, their derivatives forward again), with pure forward mode. The
                # orders that start with reverse over reverse or over forward (rev3,
                # rev_fwd, rev_rev: 5.3 s of tracing) are checked by the sleigh and
                # the CVT on the same code.
                for kind in ("rev3", "rev_fwd", "rev_rev"):
                    del kinds[kind]
                kinds["fwd_fwd_rev"] = lambda q, g: jf(jf(jr(f)))(q, g)
            return eqx.filter_jit(jax.vmap(
                lambda q, g: {k: fn(q, g) for k, fn in kinds.items()},
                in_axes=(0, None)))

        rng = np.random.default_rng(23)
        q = jnp.asarray(rng.uniform(0.05, 0.95, size=(20, 3)))
        close(derivatives(lean)(q, 0.8), derivatives(plain)(q, 0.8), rtol=1e-13)


def _quadratic_cost(q, y, u, args):
    return 0.5 * jnp.sum(u**2)


# ---------------------------------------------------------------------------------
# Bad input: each check names itself.
# ---------------------------------------------------------------------------------


def test_bad_metric_and_basis():
    basis = lambda q, args: jnp.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])  # noqa
    q = jnp.array([0.1, 0.2, 0.3])
    nonsym = NonholonomicSystem(
        lambda q, args: jnp.array([[1.0, 0.5, 0], [0.0, 1, 0], [0, 0, 1]]), basis,
        nq=3, ny=2)
    with pytest.raises(ValueError, match="metric symmetry check failed at q ="):
        nonsym.check(q)
    indefinite = NonholonomicSystem(
        lambda q, args: jnp.diag(jnp.array([1.0, -2.0, 1.0])), basis, nq=3, ny=2)
    with pytest.raises(ValueError, match="metric positive-definiteness check failed"):
        indefinite.check(q)
    deficient = NonholonomicSystem(
        lambda q, args: jnp.eye(3),
        lambda q, args: jnp.array([[1.0, 2.0], [q[0], 2 * q[0]], [0.0, 0.0]]),
        nq=3, ny=2)
    with pytest.raises(ValueError, match="basis rank check failed .* rank 1"):
        deficient.check(q)
    # A valid system passes.
    sleigh_system(**SLEIGH_P).check(q)


def test_bad_costs():
    system = sleigh_system(**SLEIGH_P)
    q, y, ydot = jnp.array([0.1, 0.2, 0.3]), jnp.array([0.4, 0.5]), jnp.array([1., 2.])
    singular = OptimalControlProblem(
        system, lambda q, y, u, args: 0.5 * (u[0] + u[1]) ** 2, quadratic=True)
    with pytest.raises(ValueError, match="regularity check failed at q = .*ydot = "):
        singular.check_regularity(q, y, ydot)
    concave = OptimalControlProblem(
        system, lambda q, y, u, args: u[0] ** 2 - u[1] ** 2 - u[1] ** 4)
    with pytest.raises(ValueError, match="convexity check failed"):
        concave.check_regularity(q, y, ydot)
    not_quadratic = OptimalControlProblem(system, cosh_cost, quadratic=True)
    with pytest.raises(ValueError, match="quadratic-cost check failed"):
        not_quadratic.check_regularity(q, y, ydot)
    ok = OptimalControlProblem(system, cosh_cost)
    det = ok.check_regularity(q, y, ydot)
    # d^2 L / dydot^2 = G^D diag(cosh u) G^D, u = G^D ydot, G^D = diag(b/J, 1/m).
    m, J, b = SLEIGH_P["m"], SLEIGH_P["J"], SLEIGH_P["b"]
    u = np.array([b / J * 1.0, 2.0 / m])
    expected = (b / J) ** 2 * np.cosh(u[0]) * (1 / m) ** 2 * np.cosh(u[1])
    assert abs(float(det) - expected) <= 1e-12 * expected


def test_trace_time_errors():
    good_metric = lambda q, args: jnp.eye(3)  # noqa: E731
    good_basis = lambda q, args: jnp.eye(3)[:, :2]  # noqa: E731
    q, y = jnp.zeros(3), jnp.zeros(2)
    with pytest.raises(ValueError, match="`metric` must return .* shape \\(3, 3\\)"):
        NonholonomicSystem(lambda q, a: jnp.eye(2), good_basis, nq=3,
                           ny=2).restricted_metric(q)
    with pytest.raises(ValueError, match="`basis` must return .* shape \\(3, 2\\)"):
        NonholonomicSystem(good_metric, lambda q, a: jnp.eye(3), nq=3,
                           ny=2).restricted_metric(q)
    with pytest.raises(ValueError, match="`potential` must return a scalar"):
        NonholonomicSystem(good_metric, good_basis, lambda q, a: q, nq=3,
                           ny=2).potential_force(q)
    system = NonholonomicSystem(good_metric, good_basis, nq=3, ny=2)
    with pytest.raises(ValueError, match="`cost` must return a scalar"):
        OptimalControlProblem(system, lambda q, y, u, a: u).lagrangian(q, y, y)
    with pytest.raises(ValueError, match="`controls` must be 'force' or"):
        OptimalControlProblem(system, quadratic_cost, controls="torque")
    with pytest.raises(ValueError, match="`ny` .* cannot exceed `nq`"):
        NonholonomicSystem(good_metric, good_basis, nq=2, ny=3)
    with pytest.raises(ValueError, match="`q` must have shape \\(3,\\)"):
        system.projector(jnp.zeros(4))
    with pytest.raises(ValueError, match="must be a concrete array"):
        jax.jit(system.check)(q)
