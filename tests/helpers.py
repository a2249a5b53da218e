"""Shared test helpers: tree comparison, random points, finite differences."""

import jax
import jax.numpy as jnp
import numpy as np


def max_abs_diff(a, b) -> float:
    """The largest absolute difference between two pytrees of arrays."""
    # On the host, in numpy: the same numbers, and no small program compiled per
    # leaf shape.
    leaves = jax.tree_util.tree_leaves(jax.tree_util.tree_map(
        lambda x, y: np.max(np.abs(np.asarray(x) - np.asarray(y))), a, b))
    return float(max(leaves)) if leaves else 0.0


def random_states(key, n: int, size: int, scale: float = 1.0) -> np.ndarray:
    """`n` random flat states of the given size, normal with the given scale."""
    return np.asarray(scale * jax.random.normal(key, (n, size)))


def central_difference_gradient(fn, x: np.ndarray, step: float = 1e-5) -> np.ndarray:
    """The gradient of a scalar function by fourth-order central differences."""
    x = np.asarray(x, dtype=float)
    grad = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = step
        grad[i] = (
            -fn(x + 2 * e) + 8 * fn(x + e) - 8 * fn(x - e) + fn(x - 2 * e)
        ) / (12 * step)
    return grad


# ---------------------------------------------------------------------------------
# The obstacle problem for scipy.integrate.solve_bvp: an independent formulation.
# Hamilton's equations written out by hand in numpy (end of section 4.6, with the
# sign of pdot_x, pdot_y derived from the printed H; see test_hamiltonians.py), no
# JAX, no autodiff.
# ---------------------------------------------------------------------------------

OBSTACLE_START = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
OBSTACLE_END = np.array([1.0, 1.0, 0.0, 0.0, 0.0])


def obstacle_rhs(m=1.0, J=1.0, b=0.1, kappa=0.25, xc=0.5, yc=0.5):
    def rhs(t, z):
        x, y, th, y1, y2, px, py, pth, p1, p2 = z
        r2 = (x - xc) ** 2 + (y - yc) ** 2
        c, s = np.cos(th), np.sin(th)
        return np.vstack(
            [
                c * y2 / m,
                s * y2 / m,
                y1 / J,
                J**2 * p1 / b**2,
                m**2 * p2,
                -kappa * (x - xc) / r2**2,
                -kappa * (y - yc) / r2**2,
                (px * s - py * c) * y2 / m,
                -pth / J,
                -(px * c + py * s) / m,
            ]
        )

    return rhs


def obstacle_running_cost(z, m=1.0, J=1.0, b=0.1, kappa=0.25, xc=0.5, yc=0.5):
    """(u1^2 + u2^2)/2 + kappa/(2 r^2) with u1 = m p2, u2 = J p1 / b (section 3.2)."""
    x, y, p1, p2 = z[0], z[1], z[8], z[9]
    r2 = (x - xc) ** 2 + (y - yc) ** 2
    return ((m * p2) ** 2 + (J * p1 / b) ** 2) / 2 + kappa / (2 * r2)


def obstacle_scipy(kappa, guess_t, guess_z, tol=1e-9, max_nodes=100000,
                   with_cost=True, **params):
    """Solve the obstacle BVP with scipy's collocation solver; returns (sol, cost).

    The cost is integrated from scipy's own C1 cubic interpolant with adaptive
    quadrature (tolerance well below `tol`); `None` if `with_cost=False`.
    """
    import scipy.integrate

    def bc(za, zb):
        return np.concatenate([za[:5] - OBSTACLE_START, zb[:5] - OBSTACLE_END])

    sol = scipy.integrate.solve_bvp(
        obstacle_rhs(kappa=kappa, **params), bc, guess_t, guess_z, tol=tol,
        max_nodes=max_nodes,
    )
    if not with_cost:
        return sol, None
    cost = scipy.integrate.quad(
        lambda t: obstacle_running_cost(sol.sol(t), kappa=kappa, **params),
        0.0, 1.0, epsabs=1e-13, epsrel=1e-13, limit=500, points=list(sol.x[1:-1])[:400],
    )[0]
    return sol, cost


# The sleigh without obstacle, for scipy: Hamilton's equations and H by hand.


def sleigh_rhs(z, m=1.0, J=1.0, b=0.1):
    """Hamilton's equations of the sleigh (section 4.6, kappa = 0), written out by
    hand in numpy (as `obstacle_rhs`, without its 1/r^2, undefined at the centre).
    A constant -c in H (a free final time's cost of time) changes none of them."""
    x, y, th, y1, y2, px, py, pth, p1, p2 = z
    c, s = np.cos(th), np.sin(th)
    return np.vstack([c * y2 / m, s * y2 / m, y1 / J, J**2 * p1 / b**2, m**2 * p2,
                      0 * x, 0 * x, (px * s - py * c) * y2 / m, -pth / J,
                      -(px * c + py * s) / m])


def sleigh_H(z, m=1.0, J=1.0, b=0.1):
    """The printed H of section 4.6 (kappa = 0), without the -c."""
    x, y, th, y1, y2, px, py, pth, p1, p2 = z
    return (J**2 * p1**2 / (2 * b**2) + m**2 * p2**2 / 2 + px * np.cos(th) * y2 / m
            + py * np.sin(th) * y2 / m + pth * y1 / J)


# ---------------------------------------------------------------------------------
# Counting compilations without reading JAX's or equinox's caches.
# ---------------------------------------------------------------------------------


class CountingH:
    """A Hamiltonian function that counts how often it is called from Python.

    JAX calls it while tracing a program; running an already compiled program does
    not call it at all. So an unchanged count across a call means nothing was traced
    or compiled anew.
    """

    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args):
        self.calls += 1
        return self.fn(*args)


# ---------------------------------------------------------------------------------
# The paper's obstacle problem (section 3.3) and a guess for it, for the tests. (The
# example examples/chaplygin_obstacle.py has its own: the tests do not import it.)
# ---------------------------------------------------------------------------------

OBSTACLE_CENTRE = (0.5, 0.5)


def obstacle_problem():
    """The sleigh (m = J = 1, b = 0.1) from rest at the origin to rest at (1, 1, 0) in
    unit time, with the obstacle at (0.5, 0.5); kappa in `args`."""
    import tdstar

    hamiltonian = tdstar.chaplygin_obstacle(m=1.0, J=1.0, b=0.1,
                                            x_C=OBSTACLE_CENTRE[0],
                                            y_C=OBSTACLE_CENTRE[1])
    return tdstar.BVP(hamiltonian, 0.0, 1.0,
                      tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                      tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))


def _unit(q, args):
    return jnp.eye(1)


def double_integrator_system():
    """`x' = v, v' = u`: q = x with D = TQ (rho = 1, y = v) and metric 1, so that a
    force control is `u = ydot` (the constraint, bound and multi-arc tests)."""
    import tdstar

    return tdstar.NonholonomicSystem(_unit, _unit, nq=1, ny=1)


def effort(q, y, u, args):
    """The running cost `|u|^2 / 2`."""
    return 0.5 * jnp.sum(u**2)


def lower_right_path(t, offset=0.3):
    """A path below and to the right of the obstacle with consistent kinematics:
    position (t + d, t - d), d = offset sin(pi t), heading along the velocity,
    y1 = J theta', y2 = m |velocity| (J = m = 1). (At rest, y = 0, the shooting
    Jacobian of a nonholonomic system is singular.)"""

    def position(t):
        d = offset * jnp.sin(jnp.pi * t)
        return jnp.array([t + d, t - d])

    def heading(t):
        v = jax.jacfwd(position)(t)
        return jnp.arctan2(v[1], v[0])

    p, v = position(t), jax.jacfwd(position)(t)
    return (jnp.array([p[0], p[1], heading(t)]),
            jnp.array([jax.grad(heading)(t), jnp.linalg.norm(v)]))


def sleigh_closed_form_bvp():
    """The sleigh's extremals in closed form (section 3.2): with p_x = p_y = 0, theta
    is a cubic in t and the end state follows by quadrature. Returns the BVP between
    the closed form's end states and the costates (0, 0, a, p10, p2) that generated
    it, which `solve` must recover."""
    import scipy.integrate

    import tdstar

    m, J, b = 1.2, 0.8, 0.5
    a, p10, p2 = 0.7, -0.3, 0.6
    start = np.array([0.1, -0.2, 0.3, 0.4, 0.5])
    c3, c4, c5, c6 = -J * a / b**2, J**2 * p10 / b**2, start[3], J * start[2]
    c7, c8 = m**2 * p2, start[4]

    def theta(t):
        return c3 * t**3 / (6 * J) + c4 * t**2 / (2 * J) + (c5 * t + c6) / J

    def quad(f):
        return scipy.integrate.quad(f, 0, 1, epsabs=1e-14, epsrel=1e-14)[0]

    end = np.array([
        start[0] + quad(lambda s: np.cos(theta(s)) * (c7 * s + c8)) / m,
        start[1] + quad(lambda s: np.sin(theta(s)) * (c7 * s + c8)) / m,
        theta(1.0), c3 / 2 + c4 + c5, c7 + c8,
    ])
    bvp = tdstar.BVP(tdstar.chaplygin_sleigh(m, J, b), 0.0, 1.0,
                     tdstar.Fixed(q=start[:3], y=start[3:]),
                     tdstar.Fixed(q=end[:3], y=end[3:]))
    return bvp, np.array([0.0, 0.0, a, p10, p2])
