"""`tdstar.direct`: the paper's discrete variational problem on D_d^(2) (section 6).

Expected values come from closed forms derived in the comments (the double
integrator's continuous and discrete solutions), from scipy's `solve_bvp` on the
hand-written equations (tests/scipy_references.py: the obstacle problem at the
README table's kappa values) or from shooting, never from `direct` itself; where
`direct`'s O(h^2) error is asserted, its size is a Richardson estimate (the comment
says which pair). Float64 (conftest.py).
Compilation dominates: each configuration (problem, node count) is solved once, in a
module-scoped fixture, and shared.
"""

import functools as ft

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy_references

import tdstar
from tdstar import NonholonomicSystem, OptimalControlProblem


NEWTON = optx.Newton(rtol=1e-8, atol=1e-8)


# ---------------------------------------------------------------------------------
# Problems, built here from their mechanics (as tests/test_nonholonomic.py does).
# ---------------------------------------------------------------------------------


class Diagonal(eqx.Module):
    entries: jax.Array

    def __call__(self, q, args):
        return jnp.diag(self.entries)


class SleighBasis(eqx.Module):
    """Section 3.2: X1 = (1/J) d/dtheta, X2 = (cos/m) d/dx + (sin/m) d/dy."""

    m: jax.Array
    J: jax.Array

    def __call__(self, q, args):
        th = q[2]
        zero = jnp.zeros_like(th)
        X1 = jnp.stack([zero, zero, 1 / self.J + zero])
        X2 = jnp.stack([jnp.cos(th) / self.m, jnp.sin(th) / self.m, zero])
        return jnp.stack([X1, X2], axis=1)


class CVTBasis(eqx.Module):
    """Section 3.1: X1 = (1/m) d/dx, X2 = (1 - x) d/dtheta1 + x d/dtheta2."""

    m: jax.Array

    def __call__(self, q, args):
        x = q[2]
        zero = jnp.zeros_like(x)
        return jnp.stack([jnp.stack([zero, zero, 1 / self.m + zero]),
                          jnp.stack([1 - x, x, zero])], axis=1)


class ObstacleCost(eqx.Module):
    """Section 3.3: (u1^2 + u2^2) / 2 + kappa / (2 r^2)."""

    centre: jax.Array

    def __call__(self, q, y, u, args):
        r2 = (q[0] - self.centre[0]) ** 2 + (q[1] - self.centre[1]) ** 2
        return 0.5 * jnp.sum(u**2) + args["kappa"] / (2 * r2)


def quadratic_cost(q, y, u, args):
    return 0.5 * jnp.sum(u**2)


def double_integrator():
    # q in R, D = TQ with rho = 1 (y = qdot), metric 1: the force control is u = ydot.
    system = NonholonomicSystem(lambda q, a: jnp.eye(1), lambda q, a: jnp.eye(1),
                                nq=1, ny=1)
    return OptimalControlProblem(system, quadratic_cost, quadratic=True)


def obstacle_problem(m=1.0, J=1.0, b=0.1, centre=(0.5, 0.5)):
    # The sleigh metric diag(m, m, b J) (the reading of tests/test_nonholonomic.py).
    system = NonholonomicSystem(Diagonal(jnp.array([m, m, b * J])),
                                SleighBasis(jnp.asarray(m), jnp.asarray(J)),
                                nq=3, ny=2)
    return OptimalControlProblem(system, ObstacleCost(jnp.array(centre)),
                                 quadratic=True)


def cvt_problem(J1=1.0, J2=1.0, m=1.0):
    system = NonholonomicSystem(Diagonal(jnp.array([J1, J2, m])),
                                CVTBasis(jnp.asarray(m)), nq=3, ny=2)
    return OptimalControlProblem(system, quadratic_cost, quadratic=True)


def rolling_disk_problem():
    """examples/rolling_disk.py: a disk rolling on an incline, q = (x, y, theta,
    phi)."""

    def metric(q, args):
        return jnp.diag(jnp.stack([args["m"], args["m"], args["I"], args["K"]]))

    def basis(q, args):
        phi, R = q[3], args["R"]
        roll = jnp.stack([R * jnp.cos(phi), R * jnp.sin(phi), jnp.ones_like(phi),
                          jnp.zeros_like(phi)])
        return jnp.stack([roll, jnp.array([0.0, 0.0, 0.0, 1.0])], axis=1)

    def potential(q, args):
        return args["m"] * args["g"] * jnp.sin(args["alpha"]) * q[0]

    system = NonholonomicSystem(metric, basis, potential, nq=4, ny=2)
    return OptimalControlProblem(system, quadratic_cost, quadratic=True)


DISK_ARGS = dict(m=1.0, R=0.5, I=0.125, K=0.0625, g=9.81, alpha=0.1)


def rest_to_rest(problem, q0, q1, T=1.0, **end):
    ny = problem.ny
    return tdstar.BVP(problem, 0.0, T, tdstar.Fixed(q=q0, y=np.zeros(ny)),
                      tdstar.Fixed(q=q1, y=np.zeros(ny), **end))


def slope(hs, errors):
    """The least-squares slope of log(error) against log(h)."""
    return float(np.polyfit(np.log(hs), np.log(errors), 1)[0])


# ---------------------------------------------------------------------------------
# The double integrator: closed forms of the continuous and the discrete problem.
# ---------------------------------------------------------------------------------
#
# Continuous: minimise int_0^1 u^2/2 with qdot = y, ydot = u, from rest at 0 to rest
# at 1. H = pq y + py u - u^2/2, so u = py, pqdot = 0, pydot = -pq: u is linear,
# u = a - pq t. Rest to rest (int_0^1 u = 0) gives a = pq/2, so y = pq (t - t^2)/2 and
# q(1) = pq (1/2 - 1/3)/2 = pq/12 = 1: pq = 12, u = py = 6 - 12 t, py(0) = 6, cost
# int_0^1 (6 - 12 t)^2 / 2 dt = 18 int_0^1 (1 - 2t)^2 dt = 6.
#
# Discrete (the midpoint transcription, h = 1/N): l_k = h u_k^2/2 + mu_k (q_{k+1} -
# q_k - h (y_k + y_{k+1})/2) with u_k = (y_{k+1} - y_k)/h. Stationarity in an interior
#   q_k:  mu_{k-1} - mu_k = 0                       (mu constant),
#   y_k:  u_{k-1} - u_k - h mu = 0                  (u_k = a - h mu k).
# The costates (discrete Legendre transforms p_k = -D_1 l_k): pq_k = mu, py_k = u_k +
# h mu / 2 (= u_{k-1} - h mu / 2 by the y-condition). Solving: u_k = mu (1/2 -
# t_{k+1/2}) (rest to rest: sum_k u_k = 0); y_k = h sum_{j<k} u_j = mu (t_k - t_k^2)/2
# exactly (the midpoint rule is exact on linear u); q_N = the trapezoidal rule on y =
# mu (1/12 - h^2/12) (its error (h^2/12)(y'(1) - y'(0)) = -mu h^2 / 12) = 1, so
# mu = 12 / (1 - h^2); the cost is the midpoint rule on mu^2 (1/2 - t)^2 / 2, i.e.
# (mu^2/2)(1/12 - h^2/12) = 6 / (1 - h^2). So py_0 = u_0 + h mu/2 = mu/2 = 6/(1 - h^2),
# and the cost converges to 6 at order 2 (error 6 h^2 + O(h^4)).

# Three node counts (each compiles `direct` once): the closed form is checked exactly at
# each, and the order fitted over them.
DI_NODES = (16, 32, 64)


@pytest.fixture(scope="module")
def di_solutions():
    bvp = rest_to_rest(double_integrator(), [0.0], [1.0])
    return {N: tdstar.direct(bvp, nodes=N) for N in DI_NODES}


@pytest.mark.parametrize("N", DI_NODES)
def test_double_integrator_discrete_conditions(di_solutions, N):
    sol = di_solutions[N]
    h = 1.0 / N
    q, y, pq, py = (np.asarray(sol.zs[:, i]) for i in range(4))
    u = np.diff(y) / h
    mu = 12 / (1 - h**2)
    tol = 1e-10
    assert bool(sol.converged)
    # Boundary conditions and the midpoint constraint.
    np.testing.assert_allclose([q[0], y[0], q[-1], y[-1]], [0, 0, 1, 0], atol=tol)
    np.testing.assert_allclose(np.diff(q), h * (y[:-1] + y[1:]) / 2, atol=tol)
    # Stationarity: pq constant (= mu), u_k - u_{k-1} = -h mu.
    np.testing.assert_allclose(pq, mu, atol=tol * mu)
    np.testing.assert_allclose(np.diff(u), -h * pq[1:-1], atol=tol * mu)
    # The costate map: py_k = u_k + h mu/2 and, at the last node, u_{N-1} - h mu/2.
    np.testing.assert_allclose(py[:-1], u + h * pq[:-1] / 2, atol=tol * mu)
    np.testing.assert_allclose(py[-1], u[-1] - h * pq[-1] / 2, atol=tol * mu)
    # The discrete closed form.
    np.testing.assert_allclose(float(sol.cost), 6 / (1 - h**2), rtol=tol)
    np.testing.assert_allclose(py[0], 6 / (1 - h**2), rtol=tol)


def test_double_integrator_cost_order_two(di_solutions):
    hs = np.array([1.0 / N for N in DI_NODES])
    errors = np.array([abs(float(di_solutions[N].cost) - 6.0) for N in DI_NODES])
    assert abs(slope(hs, errors) - 2) < 0.2, errors


def test_double_integrator_seeds_shooting(di_solutions):
    """The nodal costates tend to the closed form (12, 6), and seed shooting."""
    sol = di_solutions[64]
    bvp = rest_to_rest(double_integrator(), [0.0], [1.0])
    shot = tdstar.solve(bvp, guess=sol, root_finder=NEWTON)
    np.testing.assert_allclose(np.asarray(shot.zs[0, 2:]), [12.0, 6.0], rtol=1e-10)
    np.testing.assert_allclose(float(shot.cost), 6.0, rtol=1e-10)
    assert int(shot.iterations) <= 2  # linear problem: the guess is O(h^2) off


def test_solve_without_guess_seeds_itself_with_direct():
    """Issue 12, item 4: on a problem-built BVP, `solve` without a guess starts from
    `direct`. The Chaplygin sleigh rest to rest: its linear guess is at rest, where
    the shooting Jacobian is singular (RESULTS.singular_jacobian, tests/test_errors.py),
    while the direct seed converges to the extremal that a guess with consistent
    velocities reaches (an independent start, same 8 segments x 8 steps)."""
    bvp = rest_to_rest(tdstar.chaplygin_sleigh_problem(m=1.0, J=1.0, b=0.1),
                       [0.0, 0.0, 0.0], [1.0, 1.0, 0.0])

    def diagonal(t):  # heading pi/4, speed along the diagonal 6 t (1 - t) sqrt(2)
        s = 3 * t**2 - 2 * t**3
        return (jnp.array([s, s, jnp.pi / 4]),
                jnp.array([0.0, 6 * t * (1 - t) * jnp.sqrt(2.0)]))

    seeded = tdstar.solve(bvp, root_finder=NEWTON)
    reference = tdstar.solve(bvp, guess=diagonal, root_finder=NEWTON)
    np.testing.assert_allclose(float(seeded.cost), float(reference.cost), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(seeded.zs), np.asarray(reference.zs),
                               rtol=0, atol=1e-8)
    linear = tdstar.solve(bvp, guess="linear", root_finder=NEWTON, throw=False)
    assert linear.result == tdstar.RESULTS.singular_jacobian
    with pytest.raises(ValueError, match="must be 'linear'"):
        tdstar.solve(bvp, guess="straight")


# ---------------------------------------------------------------------------------
# Bad input.
# ---------------------------------------------------------------------------------


def test_a_written_out_lagrangian_is_used_as_written():
    """`direct` differentiates the entry-wise form of `OptimalControlProblem.
    lagrangian`, except where a subclass overrides the method: then the override."""
    from tdstar._model.problem import _BuiltLagrangian, built_lagrangian

    class Written(tdstar.OptimalControlProblem):
        def lagrangian(self, q, y, ydot, args=None):
            return 0.5 * jnp.sum(ydot**2)

    plain = double_integrator()
    written = Written(plain.system, quadratic_cost, quadratic=True)
    assert isinstance(built_lagrangian(plain, plain.hamiltonian()), _BuiltLagrangian)
    chosen = built_lagrangian(written, written.hamiltonian())
    assert float(chosen(jnp.zeros(1), jnp.zeros(1), jnp.ones(1), None)) == 0.5
    assert not isinstance(chosen, _BuiltLagrangian)


def test_bare_hamiltonian_refused():
    H = tdstar.chaplygin_obstacle(m=1.0, J=1.0, b=0.1, x_C=0.5, y_C=0.5)
    bvp = tdstar.BVP(H, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0, 0], y=[0.0, 0]),
                     tdstar.Fixed(q=[1.0, 1, 0], y=[0.0, 0]))
    with pytest.raises(ValueError, match="direct needs the Lagrangian"):
        tdstar.direct(bvp, {"kappa": 0.25})


def test_too_few_nodes():
    bvp = rest_to_rest(double_integrator(), [0.0], [1.0])
    with pytest.raises(ValueError, match="`nodes` must be an int >= 4"):
        tdstar.direct(bvp, nodes=2)


@pytest.mark.parametrize("integrator", [tdstar.SymplecticEuler(), "GaussLegendre"])
def test_integrator_must_be_gauss_legendre(integrator):
    bvp = rest_to_rest(double_integrator(), [0.0], [1.0])
    with pytest.raises(ValueError, match="`integrator` must be a `tdstar.Gauss"):
        tdstar.direct(bvp, integrator=integrator)


@pytest.mark.parametrize(
    "guess, match",
    [
        (lambda t: jnp.stack([t, t]), r"configuration q of shape \(3,\)"),
        (lambda t: (jnp.stack([t, t, t]), jnp.stack([t])), r"y of shape \(2,\)"),
        (np.zeros((65, 3)), "must be None, a callable"),
    ],
)
def test_guess_of_the_wrong_shape(guess, match):
    bvp = rest_to_rest(obstacle_problem(), [0.0, 0, 0], [1.0, 1, 0])
    with pytest.raises(ValueError, match=match):
        tdstar.direct(bvp, {"kappa": 0.25}, guess=guess)


def test_singular_legendre_map():
    # The cost ignores u2: d^2C/du^2 = diag(1, 0) is singular, and so is d^2L/dydot^2.
    problem = OptimalControlProblem(obstacle_problem().system,
                                    lambda q, y, u, a: 0.5 * u[0] ** 2,
                                    quadratic=True)
    bvp = rest_to_rest(problem, [0.0, 0, 0], [1.0, 1, 0])
    with pytest.raises(ValueError, match="Legendre map"):
        tdstar.direct(bvp, nodes=8)


# ---------------------------------------------------------------------------------
# The block factorisation of the KKT matrix, against dense linear algebra.
# ---------------------------------------------------------------------------------


def _kkt_like_blocks(seed, blocks=6, nq=3, n=5, hessian_shift=2.0):
    """A block-tridiagonal symmetric matrix shaped like `direct`'s KKT matrix
    (`tdstar._direct.direct._kkt_blocks`): node blocks `(mu_{k-1}, x_k)`, no multiplier
    block on the diagonal (the dummy `mu_{-1}` has -1), couplings from `x_{k-1}` to
    block `k` only, `x_0` fixed (identity rows, no coupling: block 1's multiplier
    part of the Schur complement starts at zero)."""
    rng = np.random.default_rng(seed)
    m = nq + n
    D = np.zeros((blocks, m, m))
    B = np.zeros((blocks, m, m))
    for k in range(blocks):
        H = rng.normal(size=(n, n))
        D[k, nq:, nq:] = (H + H.T) / 2 + hessian_shift * np.eye(n)
        if k > 0:
            # c_{k-1} depends on x_k (here) and on x_{k-1} (the coupling).
            C = rng.normal(size=(nq, n))
            D[k, :nq, nq:], D[k, nq:, :nq] = C, C.T
            B[k, nq:, :] = rng.normal(size=(n, m))
    D[0, :nq, :nq] = -np.eye(nq)
    D[0, nq:, nq:] = np.eye(n)  # x_0 fixed
    B[1, nq:, :] = 0.0
    return D, B


def _dense(D, B):
    blocks, m, _ = D.shape
    A = np.zeros((blocks * m, blocks * m))
    for k in range(blocks):
        A[k * m:(k + 1) * m, k * m:(k + 1) * m] = D[k]
        if k > 0:
            A[(k - 1) * m:k * m, k * m:(k + 1) * m] = B[k]
            A[k * m:(k + 1) * m, (k - 1) * m:k * m] = B[k].T
    return A


@ft.partial(jax.jit, static_argnums=(3, 4))
def _factor_solve(D, B, r, plan, robust):
    # One program per block count and variant, shared by the cases (run op by op,
    # every case traced and compiled its scans again: 10 s for the eight).
    from tdstar._direct.linalg import _factor

    factors, neg, weak = _factor(D, B, plan, robust)
    return factors.solve(r), neg, weak


@pytest.mark.parametrize("blocks", [6, 7])
@pytest.mark.parametrize("case", ["definite", "indefinite", "no q curvature",
                                  "weak pivot"])
def test_block_factorisation_against_dense(case, blocks):
    # `_factor` (in chunks, the separators last) with its blocks inverted by
    # Gauss-Jordan in a fixed pivot order, and with its fallback (eigendecompositions,
    # which `direct` takes when a pivot is weak), gives the solve and the count of
    # negative eigenvalues of the dense matrix (numpy's solve and eigvalsh). Six
    # blocks (3 chunks of 2) and seven (4 chunks of 2, one identity block in front).
    from tdstar._direct.linalg import _gauss_jordan, _pivot_plan

    nq = 3
    D, B = _kkt_like_blocks(1, blocks=blocks,
                            hessian_shift=-1.0 if case == "indefinite" else 4.0)
    if case == "no q curvature":
        # The sleigh's structure: the cost does not depend on q (a zero q block in
        # the Hessian), the constraint couples mu_{k-1,i} and q_{k,i} by about 1.
        # No 1 x 1 pivot order works here (zero diagonals); the plan's pairs do, and
        # need no fallback (block 1 alone, as at the first level with seven).
        for k in range(1, D.shape[0]):
            D[k, nq:2 * nq, :] = D[k, :, nq:2 * nq] = 0.0
            C = np.eye(nq) + 0.1 * np.random.default_rng(k).normal(size=(nq, nq))
            D[k, :nq, nq:2 * nq], D[k, nq:2 * nq, :nq] = C, C.T
        _, _, weak = _gauss_jordan(jnp.asarray(D[1]), _pivot_plan(nq, 8))
        assert not bool(weak)
    if case == "weak pivot":
        # The first pivot of the static order (block 0's first x component) is zero
        # (Gauss-Jordan alone would divide by it); the matrix is not singular (its
        # eigenvalues checked below), and has one more negative eigenvalue.
        D[0, nq:, nq:] = np.eye(5)
        D[0, nq, nq] = 0.0
        D[0, nq, nq + 1] = D[0, nq + 1, nq] = 1.0
    A = _dense(D, B)
    eigenvalues = np.linalg.eigvalsh(A)
    assert np.min(np.abs(eigenvalues)) > 1e-6
    r = np.random.default_rng(2).normal(size=D.shape[:2])
    expected = np.linalg.solve(A, r.reshape(-1)).reshape(r.shape)
    for robust in (False, True):
        w, neg, weak = _factor_solve(jnp.asarray(D), jnp.asarray(B), jnp.asarray(r),
                                     None if robust else _pivot_plan(nq, 8), robust)
        # A weak static pivot sends `direct` to the robust inversions, which must
        # not have one; with six blocks, block 0 (the zero pivot of the "weak
        # pivot" case) is inverted alone at the first level, so that the weak pivot
        # is seen there. Where none is reported, the solve must be right.
        if robust or case != "weak pivot":
            assert not bool(weak)
        elif blocks == 6:
            assert bool(weak)
        if bool(weak):
            continue
        w = np.asarray(w)
        assert int(neg) == int(np.sum(eigenvalues < 0))
        np.testing.assert_allclose(w, expected, rtol=0,
                                   atol=1e-10 * np.max(np.abs(expected)))
    if case == "definite":
        # The KKT shape of the matrix: one negative eigenvalue per multiplier.
        assert int(neg) == D.shape[0] * nq


def test_condensed_gauss_factorisation_against_dense():
    # Gauss collocation's KKT matrix (the obstacle problem, s = 2, N = 4, at a
    # random point with random multipliers: indefinite), solved with the stage
    # unknowns eliminated first (`_condense`): the solution and the count of negative
    # eigenvalues of numpy's dense solve and eigvalsh. The end is partly free (the
    # last node's heading and first velocity are unknowns too), so that the fixed
    # components' identity rows meet the free ones in the last block.
    from tdstar._direct.discrete import _Discrete, _kkt_blocks
    from tdstar._direct.linalg import _condense

    problem = obstacle_problem()
    fixed = (True,) * 5
    disc = _Discrete(problem=problem, lagrangian=problem.lagrangian,
                     t0=jnp.asarray(0.0), t1=jnp.asarray(1.0),
                     values0=jnp.zeros(5), values1=jnp.array([1.0, 1, 0, 0, 0]),
                     fixed0=fixed, fixed1=(True, True, False, False, True), N=4,
                     stages=2)
    rng = np.random.default_rng(3)
    X = jnp.asarray(np.linspace(0, 1, 5)[:, None] * np.array([1, 1, 0, 0, 0])
                    + 0.1 * rng.normal(size=(5, 5)))
    M = jnp.asarray(rng.normal(size=(4, disc.ni)))
    # (Jitted: op by op, the vmapped Hessian and the scans took 10 s.)
    D, B = jax.jit(lambda X, M: _kkt_blocks(disc, X, M, {"kappa": 0.25}))(X, M)
    A = _dense(np.asarray(D), np.asarray(B))
    eigenvalues = np.linalg.eigvalsh(A)
    assert np.min(np.abs(eigenvalues)) > 1e-8
    r = rng.normal(size=D.shape[:2])
    @jax.jit
    def condensed(D, B, r):
        factors, neg, weak = _condense(D, B, jnp.zeros(D.shape[:2]),
                                       *disc.condensed_plans())
        return factors.solve(r), neg, weak

    w, neg, weak = condensed(D, B, jnp.asarray(r))
    w = np.asarray(w)
    expected = np.linalg.solve(A, r.reshape(-1)).reshape(r.shape)
    assert not bool(weak)
    assert int(neg) == int(np.sum(eigenvalues < 0))
    np.testing.assert_allclose(w, expected, rtol=0,
                               atol=1e-9 * np.max(np.abs(expected)))


# ---------------------------------------------------------------------------------
# The paper's obstacle problem (b = 0.1, m = J = 1, obstacle at (0.5, 0.5)).
# ---------------------------------------------------------------------------------

# The kappa values of README.md's table ("The paper's experiment, reproduced").
KAPPAS = (0.01, 0.1, 0.25, 0.5)
OBSTACLE_START, OBSTACLE_END = [0.0, 0.0, 0.0], [1.0, 1.0, 0.0]
# GL3 shooting on 8 segments x 16 steps (`obstacle_direct`) against scipy
# (tests/scipy_references.py): the relative cost error and the absolute
# initial-costate error allowed. Measured: 4.8e-10 in the cost and 2.3e-6 in the
# costates at kappa = 0.01 (the path passes closest to the obstacle there), below
# 3.4e-13 and 7.3e-11 at the others; on 32 steps, 9.5e-13 in the cost at all four
# (scipy's own error, about 1e-12: GL3 is of order 6, 64x less error). Tolerances:
# 4-10x the measured differences, and at least 4x scipy's error.
SHOT_ERROR = {0.01: (3e-9, 1e-5), 0.1: (5e-12, 5e-10), 0.25: (5e-12, 5e-10),
              0.5: (5e-12, 5e-10)}
# `direct`'s discretisation error in the cost at 64 intervals, estimated by
# Richardson extrapolation from direct's own pair at 64 and 128 intervals (order 2:
# the 64-interval error is 4/3 of the difference; 2026-12 code). The errors against
# scipy are 1.024, 1.000, 1.000 and 1.000 times these.
DIRECT_ERROR_64 = {0.01: 6.2459e-3, 0.1: 8.5039e-3, 0.25: 1.02475e-2, 0.5: 1.24543e-2}


def bent_path(t):
    """A configuration path only, bent below-right of the obstacle; heading 0."""
    d = 0.2 * jnp.sin(jnp.pi * t)
    return jnp.stack([t + d, t - d, 0.0 * t])


@pytest.fixture(scope="module")
def scipy_obstacle():
    """scipy's `solve_bvp` on the hand-written equations, along the README's
    continuation in kappa (tests/scipy_references.py; about 3 s):
    `{kappa: (cost, p0)}`."""
    return scipy_references.obstacle()


@pytest.fixture(scope="module")
def obstacle_bvp():
    return rest_to_rest(obstacle_problem(), OBSTACLE_START, OBSTACLE_END)


@pytest.fixture(scope="module")
def obstacle_direct(obstacle_bvp):
    """`direct` (64 intervals) from the bent configuration path, and shooting seeded
    by it with plain Newton, for each kappa."""
    out = {}
    for kappa in KAPPAS:
        args = {"kappa": kappa}
        sol = tdstar.direct(obstacle_bvp, args, guess=bent_path, throw=False)
        # GL3, named: SHOT_ERROR was measured with it (the default is Tsit5).
        shot = tdstar.solve(obstacle_bvp, args, guess=sol, steps=16,
                            integrator=tdstar.GaussLegendre(3), root_finder=NEWTON,
                            throw=False)
        out[kappa] = sol, shot
    return out


@pytest.fixture(scope="module")
def obstacle_at_nodes(obstacle_bvp, obstacle_direct):
    """`direct` at kappa = 0.25 from the bent path on `N` intervals, each `N` solved
    once for the tests that share it (64: `obstacle_direct`'s)."""
    cache = {64: obstacle_direct[0.25][0]}

    def at(N):
        if N not in cache:
            cache[N] = tdstar.direct(obstacle_bvp, {"kappa": 0.25}, nodes=N,
                                     guess=bent_path)
        return cache[N]

    return at


@pytest.mark.parametrize("kappa", KAPPAS)
def test_obstacle_direct_seeds_newton(obstacle_direct, scipy_obstacle, kappa):
    sol, shot = obstacle_direct[kappa]
    cost, _ = scipy_obstacle[kappa]
    assert bool(sol.converged), tdstar.RESULTS[sol.result]
    assert float(sol.residual) < 1e-10
    assert bool(shot.converged), tdstar.RESULTS[shot.result]
    assert int(shot.iterations) <= 6
    np.testing.assert_allclose(float(shot.cost), cost, rtol=SHOT_ERROR[kappa][0])
    # The direct cost is the O(h^2) discretisation of the same optimum: its error is
    # the Richardson estimate's, to 5% (measured: within 2.4%).
    np.testing.assert_allclose(float(sol.cost) - cost, DIRECT_ERROR_64[kappa],
                               rtol=0.05)


@pytest.mark.parametrize("kappa", KAPPAS)
def test_obstacle_branch_is_the_readme_one(obstacle_direct, scipy_obstacle, kappa):
    """The kappa > 0 optima come in pairs of equal cost (docs/direct.md: the point
    reflection through the obstacle's centre with time reversed): the seeded solve
    must be the README's, the one scipy reaches by continuation in kappa from the
    path below-right of the obstacle, with the same initial costates to GL3's
    discretisation error (`SHOT_ERROR`). (Before direct's step limit, kappa = 0.01
    landed on the mirror optimum at 64 intervals.)"""
    _, shot = obstacle_direct[kappa]
    _, p0 = scipy_obstacle[kappa]
    np.testing.assert_allclose(np.asarray(shot.zs[0, 5:]), p0, rtol=0,
                               atol=SHOT_ERROR[kappa][1])


# Three node counts in the asymptotic range (fitted slopes 2.00 in the cost and 2.02 in
# the costates; with 16 nodes too, 1.92 and 1.84: h = 1/16 is not yet asymptotic).
CONVERGENCE_NODES = (32, 64, 128)


@pytest.mark.slow
def test_obstacle_direct_converges_at_order_two(obstacle_direct, obstacle_at_nodes):
    """kappa = 0.25: the direct cost and initial costates tend to the shooting ones
    at order 2 in h."""
    _, shot = obstacle_direct[0.25]
    errors_cost, errors_p = [], []
    for N in CONVERGENCE_NODES:
        sol = obstacle_at_nodes(N)
        errors_cost.append(abs(float(sol.cost) - float(shot.cost)))
        errors_p.append(float(jnp.max(jnp.abs(sol.zs[0, 5:] - shot.zs[0, 5:]))))
    hs = 1.0 / np.array(CONVERGENCE_NODES)
    assert abs(slope(hs, errors_cost) - 2) < 0.1, errors_cost
    assert abs(slope(hs, errors_p) - 2) < 0.1, errors_p


# ---------------------------------------------------------------------------------
# The CVT and the rolling disk from nothing (guess=None: the straight line).
# ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_cvt_from_nothing():
    """examples/cvt.py's transfer: rest at (0, 0, 0.3) to rest at (1, 0.5, 0.6)."""
    bvp = rest_to_rest(cvt_problem(), [0.0, 0.0, 0.3], [1.0, 0.5, 0.6])
    sol = tdstar.direct(bvp)
    assert bool(sol.converged) and float(sol.residual) < 1e-10
    shot = tdstar.solve(bvp, guess=sol, root_finder=NEWTON)
    assert bool(shot.converged) and float(shot.residual) < 1e-10
    assert int(shot.iterations) <= 6
    # direct's O(h^2) error at 64 intervals: 6.1830e-3 against shooting (whose own
    # error, 8 x 8 GL3 steps against 8 x 16, is 6e-12), the Richardson estimate from
    # direct at 64 and 128 intervals 6.1847e-3 (4/3 of their difference).
    np.testing.assert_allclose(float(sol.cost) - float(shot.cost), 6.1847e-3,
                               rtol=0.05)
    # p_theta1, p_theta2 are constant along the extremal (theta1, theta2 cyclic):
    # at the direct nodes, exactly (the q-stationarity of a cyclic coordinate).
    pq = np.asarray(sol.zs[:, 5:7])
    np.testing.assert_allclose(pq, np.broadcast_to(pq[0], pq.shape),
                               atol=1e-10 * np.abs(pq).max())


@pytest.mark.slow
def test_rolling_disk_from_nothing():
    """examples/rolling_disk.py: rest at the origin to rest at (2, 1) facing uphill,
    the rolling angle free at the end (p_theta = 0 there), T = 3."""
    bvp = tdstar.BVP(rolling_disk_problem(), 0.0, 3.0,
                     tdstar.Fixed(q=np.zeros(4), y=np.zeros(2)),
                     tdstar.Fixed(q=[2.0, 1.0, 0.0, 0.0], y=[0.0, 0.0], free_q=[2]))
    args = {k: jnp.asarray(v) for k, v in DISK_ARGS.items()}
    sol = tdstar.direct(bvp, args)
    assert bool(sol.converged) and float(sol.residual) < 1e-10
    assert abs(float(sol.zs[-1, 6 + 2])) < 1e-10  # transversality at the free end
    shot = tdstar.solve(bvp, args, guess=sol, segments=6, steps=10, root_finder=NEWTON)
    assert bool(shot.converged) and float(shot.residual) < 1e-10
    # direct's O(h^2) error at 64 intervals: 2.7805e-4 against shooting (whose own
    # error, 6 x 10 GL3 steps against 6 x 20, is 4e-11), the Richardson estimate from
    # direct at 64 and 128 intervals 2.7796e-4 (4/3 of their difference).
    np.testing.assert_allclose(float(sol.cost) - float(shot.cost), 2.7796e-4,
                               rtol=0.05)


# ---------------------------------------------------------------------------------
# Item 5: discretise-then-optimise against optimise-then-discretise.
# ---------------------------------------------------------------------------------
#
# The transcription is the implicit midpoint rule applied to the control system
# (q, y)' = (rho(q) y, v) with v = ydot constant on each interval, the cost by the
# midpoint quadrature. The midpoint rule is a symplectic Runge-Kutta method, so
# (Hager 2000; Sanz-Serna 2016) the KKT conditions of the discrete problem, with the
# multipliers read as the discrete costates of `tdstar.direct`, are the same midpoint
# rule on Hamilton's equations: direct and shooting with GaussLegendre(1), one step
# per segment and one segment per interval, must agree to round-off. The double
# integrator shows it by hand: from py_k = u_k + h mu/2, py_{k+1} = u_k - h mu/2
# (test above), u_k = (py_k + py_{k+1})/2, so y_{k+1} - y_k = h (py_k + py_{k+1})/2 and
# py_{k+1} - py_k = -h pq, with q_{k+1} - q_k = h (y_k + y_{k+1})/2: the midpoint step
# of H = pq y + py^2/2; GL1's quadrature of L = u^2/2 at the midpoint stage is
# h u_k^2/2, the discrete action.


def test_direct_equals_midpoint_shooting_on_the_double_integrator(di_solutions):
    N = 16
    sol = di_solutions[N]
    bvp = rest_to_rest(double_integrator(), [0.0], [1.0])
    shot = tdstar.solve(bvp, guess=sol, segments=N, steps=1,
                        integrator=tdstar.GaussLegendre(1), root_finder=NEWTON)
    np.testing.assert_allclose(np.asarray(shot.zs), np.asarray(sol.zs), atol=1e-10)
    assert abs(float(shot.cost) - float(sol.cost)) < 1e-10


@pytest.mark.slow
def test_direct_equals_midpoint_shooting_on_the_obstacle(obstacle_bvp,
                                                        obstacle_at_nodes):
    """Obstacle, kappa = 0.25, 32 intervals (the convergence test's direct
    solution): the same extremal to 1e-10 in cost and in the states and costates at
    every node. (The double integrator checks it on 16.)"""
    N = 32
    sol = obstacle_at_nodes(N)
    shot = tdstar.solve(obstacle_bvp, {"kappa": 0.25}, guess=sol, segments=N, steps=1,
                        integrator=tdstar.GaussLegendre(1), root_finder=NEWTON)
    assert bool(shot.converged)
    assert abs(float(shot.cost) - float(sol.cost)) < 1e-10
    np.testing.assert_allclose(np.asarray(shot.zs), np.asarray(sol.zs), atol=1e-10)


# s-stage Gauss collocation (`integrator=tdstar.GaussLegendre(s)`): the same argument
# for any symplectic Runge-Kutta method. With the stage slopes K_i, W_i of (q, y) as
# unknowns, the constraint at the Gauss points and the cost by Gauss quadrature, the
# transcription is GaussLegendre(s) applied to the control system; Gauss's tableau
# satisfies b_i a_ij + b_j a_ji = b_i b_j, so Hager's adjoint scheme is Gauss again,
# and the KKT conditions are GaussLegendre(s) on Hamilton's equations, the nodal
# costates being the continuity multipliers (= the discrete Legendre transforms of
# tdstar._direct.direct).


def test_gauss_collocation_is_exact_on_the_double_integrator():
    # The closed form: q = 3t^2 - 2t^3, y = 6t - 6t^2, pq = 12, py = u = 6 - 12t,
    # cost 6. Hamilton's equations of H = pq y + py^2/2 are linear, z' = A z with A
    # nilpotent (A^4 = 0), and a GaussLegendre(s) step is the (s, s) Pade
    # approximant of exp(h A), which agrees with the exponential series through
    # (h A)^(2s): for s >= 2, exactly. The stage values of the linear py are exact
    # too (collocation polynomials of degree s), and so is the Gauss quadrature of
    # u^2/2 (degree 2 <= 2s - 1). So on 4 intervals the direct solution must be the
    # continuous one to round-off: states, costates (from the multipliers) and cost.
    # (s = 3 here; s = 2 is checked against shooting on the obstacle below and with
    # a free final time in tests/test_free_time.py, each its own compiled program.)
    bvp = rest_to_rest(double_integrator(), [0.0], [1.0])
    sol = tdstar.direct(bvp, nodes=4, integrator=tdstar.GaussLegendre(3))
    t = np.asarray(sol.ts)
    exact = np.stack([3 * t**2 - 2 * t**3, 6 * t - 6 * t**2, 12 + 0 * t, 6 - 12 * t],
                     axis=1)
    assert bool(sol.converged)
    np.testing.assert_allclose(np.asarray(sol.zs), exact, rtol=0, atol=1e-12)
    assert abs(float(sol.cost) - 6.0) < 1e-12


@pytest.mark.slow
def test_direct_equals_gauss_shooting_on_the_obstacle(obstacle_bvp):
    """Obstacle, kappa = 0.25, 16 intervals of GaussLegendre(2) from the bent
    configuration path: direct and shooting on 16 segments x 1 GaussLegendre(2)
    step give the same extremal to 1e-10 in cost and in the states and costates at
    every node (measured: 4e-14 and 3e-12), a nonlinear check of the argument
    above. (Its cost, 16.985488, is 5.6e-3 above the README's 16.979868, the
    midpoint rule's at 64 intervals 1.0e-2.)"""
    N, gauss = 16, tdstar.GaussLegendre(2)
    sol = tdstar.direct(obstacle_bvp, {"kappa": 0.25}, nodes=N, guess=bent_path,
                        integrator=gauss)
    shot = tdstar.solve(obstacle_bvp, {"kappa": 0.25}, guess=sol, segments=N,
                        steps=1, integrator=gauss, root_finder=NEWTON)
    assert bool(shot.converged)
    assert abs(float(shot.cost) - float(sol.cost)) < 1e-10
    np.testing.assert_allclose(np.asarray(shot.zs), np.asarray(sol.zs), rtol=0,
                               atol=1e-10)
