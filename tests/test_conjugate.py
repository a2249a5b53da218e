"""Second-order conditions: Jacobi fields against finite differences and the
symplectic form, conjugate and focal times of a closed form, the obstacle's two
branches, the Legendre condition, and bad input."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.optimize
from helpers import lower_right_path, obstacle_problem

import tdstar
from tdstar._shooting.conjugate import _jacobi_grid


DOGLEG = optx.Dogleg(rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------------------------
# The closed form: qddot = u, cost int (u^2 - omega^4 q^2) / 2.
#
# With q' = y, y' = u, the maximum condition gives u = py and
# H = pq y + py^2 / 2 + omega^4 q^2 / 2 (then pq qdot + py ydot - H =
# (u^2 - omega^4 q^2) / 2, the cost). Hamilton's equations q' = y, y' = py,
# pq' = -omega^4 q, py' = -pq give q'''' = omega^4 q for the extremals and for the
# Jacobi fields alike (the problem is linear). `s = -1` flips the sign of the py^2
# term: d^2H/dpy^2 = -1, the Legendre condition fails.
# ---------------------------------------------------------------------------------


def _closed_form_H(q, y, pq, py, args):
    return (jnp.sum(pq * y) + args["s"] * jnp.sum(py**2) / 2
            + args["omega"] ** 4 * jnp.sum(q**2) / 2)


CLOSED_FORM = tdstar.Hamiltonian(_closed_form_H, nq=1, ny=1)
STEPS = 32  # GL3, 8 segments: h <= 6/256, so the discrete flow is exact to ~1e-13


def _clamped_root():
    # Fixed q, q' at 0 and T: the Jacobi fields with q(0) = q'(0) = 0 are
    # a (cosh - cos) + b (sinh - sin) (in omega t), and q(T) = q'(T) = 0 has a
    # non-zero solution iff (cosh - cos)^2 - (sinh^2 - sin^2) = 2 - 2 cosh cos = 0.
    return scipy.optimize.brentq(lambda x: np.cosh(x) * np.cos(x) - 1, 4.0, 5.0,
                                 xtol=1e-15, rtol=4 * np.finfo(float).eps)


def _focal_root():
    # y(0) free: py(0) = 0, so the fields have q(0) = 0 and q''(0) = py(0) = 0,
    # q = a sinh + b sin, and q(T) = q'(T) = 0 is singular iff
    # sinh cos - sin cosh = 0, i.e. tanh(omega T) = tan(omega T).
    return scipy.optimize.brentq(lambda x: np.tanh(x) - np.tan(x), 3.5, 4.5,
                                 xtol=1e-15, rtol=4 * np.finfo(float).eps)


def test_independent_roots():
    # The value of the first clamped conjugate time, omega T.
    assert abs(_clamped_root() - 4.730040744862704) < 1e-14
    assert abs(_focal_root() - 3.926602312047919) < 1e-14


def _closed_form_bvp(T, start=None):
    start = tdstar.Fixed(q=[0.0], y=[0.0]) if start is None else start
    return tdstar.BVP(CLOSED_FORM, 0.0, T, start, tdstar.Fixed(q=[1.0], y=[0.0]))


def _closed_form(T, omega=1.0, s=1.0, start=None):
    bvp = _closed_form_bvp(T, start)
    args = {"omega": omega, "s": s}
    sol = tdstar.solve(bvp, args, steps=STEPS)
    return bvp, sol, tdstar.conjugate_points(bvp, sol)


@pytest.mark.parametrize("omega", [1.0, 1.5])
def test_clamped_conjugate_time(omega):
    # A horizon past the first conjugate time (and short of the second,
    # omega T = 7.853): exactly one, located to 1e-9 (measured ~5e-13).
    T = 6.0 / omega
    _, _, cp = _closed_form(T, omega)
    expected = _clamped_root() / omega
    assert cp.conjugate_times.shape == (1,)
    assert abs(float(cp.conjugate_times[0]) - expected) < 1e-9
    assert bool(cp.legendre) and float(cp.legendre_min_eigenvalue) == 1.0
    assert not bool(cp.locally_optimal)
    # The determinant changes sign there, once.
    sign = np.asarray(cp.det_sign[1:])
    assert np.count_nonzero(np.diff(sign)) == 1
    assert sign[np.asarray(cp.ts[1:]) < expected].min() == 1.0


@pytest.mark.parametrize("integrator", [tdstar.RungeKutta(),
                                        tdstar.Adaptive(diffrax.Dopri8())],
                         ids=["DOP853", "diffrax"])
def test_clamped_conjugate_time_with_other_integrators(integrator):
    # The same conjugate time from the fields of an explicit method with fixed steps
    # (the fundamental matrices of all segments stepped together, then chained) and
    # of a diffrax solver (pieces of a segment flowed one after another, each with
    # its derivative, the path an adaptive integrator takes; here with constant
    # steps, which compile faster), each solve's own discrete flow: to 1e-9 as with
    # Gauss-Legendre. (Through `solve`, whose final pass computes the fields;
    # `conjugate_points` computes them with the same function, `_jacobi_grid`.)
    bvp = _closed_form_bvp(6.0)
    sol = tdstar.solve(bvp, {"omega": 1.0, "s": 1.0}, integrator=integrator,
                       steps=STEPS, check_second_order=True)
    assert sol.conjugate_times.shape == (1,)
    assert abs(float(sol.conjugate_times[0]) - _clamped_root()) < 1e-9
    assert not bool(sol.locally_optimal)


def test_no_conjugate_time_before_the_first():
    bvp, sol, cp = _closed_form(4.0)
    assert cp.conjugate_times.shape == (0,)
    assert bool(cp.locally_optimal)
    assert np.all(np.asarray(cp.sigma_min[1:]) > 0)
    # The verdict on the Solution from `solve` itself, whose final pass computes the
    # fields along with the flows and the cost: the same extremal and cost as without
    # the check (to round-off: one pass differentiates the steps, the other not).
    checked = tdstar.solve(bvp, sol.args, steps=STEPS, check_second_order=True)
    assert checked.conjugate_times.shape == (0,) and bool(checked.locally_optimal)
    assert abs(float(checked.cost) - float(sol.cost)) < 1e-14 * abs(float(sol.cost))
    np.testing.assert_allclose(np.asarray(checked.zs), np.asarray(sol.zs), rtol=0,
                               atol=1e-13)
    assert float(checked.residual) < 1e-12
    past = _closed_form_bvp(6.0)
    checked = tdstar.solve(past, sol.args, steps=STEPS, check_second_order=True)
    assert abs(float(checked.conjugate_times[0]) - _clamped_root()) < 1e-9
    assert not bool(checked.locally_optimal)
    # The same time as the test on the solution afterwards, to the root finder's
    # round-off.
    after = tdstar.conjugate_points(past, checked).conjugate_times
    assert abs(float(after[0]) - float(checked.conjugate_times[0])) < 1e-12
    unchecked = tdstar.solve(bvp, sol.args, steps=STEPS)
    assert unchecked.conjugate_times is None and unchecked.locally_optimal is None


def test_focal_time_of_a_free_start():
    # The start's velocity free: the fields are d z / d pq(0) and d z / d y(0) with
    # py(0) = 0, and the first zero is the focal time tanh(T) = tan(T).
    start = tdstar.Fixed(q=[0.0], y=[0.0], free_y=[0])
    _, sol, cp = _closed_form(6.0, start=start)
    assert abs(float(sol.zs[0, 3])) < 1e-12  # transversality py(0) = 0
    np.testing.assert_array_equal(np.asarray(cp.jacobi[0]),
                                  [[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    assert cp.conjugate_times.shape == (1,)
    assert abs(float(cp.conjugate_times[0]) - _focal_root()) < 1e-9


def test_legendre_condition_fails_for_the_concave_hamiltonian():
    # d^2H/dpy^2 = s = -1: the extremal maximises; no conjugate time before 4.73 is
    # then no verdict of optimality.
    bvp, sol, cp = _closed_form(4.0, s=-1.0)
    assert not bool(cp.legendre)
    assert float(cp.legendre_min_eigenvalue) == -1.0
    assert not bool(cp.locally_optimal)
    # On the Solution: no conjugate time, and still no minimum.
    checked = tdstar.solve(bvp, sol.args, steps=STEPS, check_second_order=True)
    assert checked.conjugate_times.shape == (0,)
    assert not bool(checked.locally_optimal)


@pytest.mark.slow  # the built Hamiltonian's solve compiles for ~30 s here
def test_double_conjugate_point_of_a_problem_built_from_its_cost():
    # Two uncoupled copies of the closed form, built as an OptimalControlProblem:
    # Q = R^2, D = TQ, controls as accelerations (u = ydot),
    # C = (|u|^2 - omega^4 |q|^2) / 2. The Legendre condition is read from the cost's
    # Hessian in u, the identity. Every conjugate point has multiplicity two: det is
    # the square of one copy's, so it touches zero at 4.73 without changing sign, and
    # sigma_min finds it.
    system = tdstar.NonholonomicSystem(lambda q, a: jnp.eye(2), lambda q, a: jnp.eye(2),
                                       nq=2, ny=2)
    problem = tdstar.OptimalControlProblem(
        system,
        lambda q, y, u, a: (jnp.sum(u**2) - a["omega"] ** 4 * jnp.sum(q**2)) / 2,
        controls="acceleration", quadratic=True,
    )
    bvp = tdstar.BVP(problem, 0.0, 6.0, tdstar.Fixed(q=[0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 0.5], y=[0.0, 0.0]))
    sol = tdstar.solve(bvp, {"omega": 1.0}, guess="linear", steps=STEPS)
    cp = tdstar.conjugate_points(bvp, sol)
    assert float(cp.legendre_min_eigenvalue) == 1.0
    assert np.all(np.asarray(cp.det_sign[1:]) == 1.0)
    assert cp.conjugate_times.shape == (1,)
    assert abs(float(cp.conjugate_times[0]) - _clamped_root()) < 1e-9


# ---------------------------------------------------------------------------------
# The obstacle problem, kappa = 0.25: its two mirror-image branches.
# ---------------------------------------------------------------------------------


def upper_left_path(t):
    # The problem is symmetric under the point reflection (x, y) -> (1 - x, 1 - y)
    # about the obstacle centre together with time reversal t -> 1 - t: heading and
    # speed are kept, the turning rate y1 flips. It maps the lower-right branch onto
    # the upper-left one, of equal cost.
    q, y = lower_right_path(1.0 - t)
    return jnp.array([1.0 - q[0], 1.0 - q[1], q[2]]), jnp.array([-y[0], y[1]])


@pytest.fixture(scope="module")
def branches():
    bvp = obstacle_problem()
    sols = [tdstar.solve(bvp, {"kappa": 0.25}, guess=path, root_finder=DOGLEG)
            for path in (lower_right_path, upper_left_path)]
    return bvp, sols, [tdstar.conjugate_points(bvp, sol) for sol in sols]


def test_obstacle_branches_are_locally_optimal(branches):
    bvp, sols, cps = branches
    lower, upper = sols
    # The two branches: mirror images of equal cost, on either side of the diagonal.
    # Equal to the discretisation error: the default Tsit5 is not symmetric under
    # time reversal (the mirror map reverses time), so the discrete branches are
    # not exact mirror images; each cost is within 1e-9 of the exact one (measured
    # 1.0e-9 against scipy, tests/test_cost_error.py), so within 2e-9 of each other
    # (measured 1.2e-10; GL3, symmetric, within 1e-10).
    assert abs(float(lower.cost) - float(upper.cost)) < 2e-9
    mid = len(lower.ts) // 2
    assert lower.zs[mid, 0] > lower.zs[mid, 1] and upper.zs[mid, 0] < upper.zs[mid, 1]
    for cp in cps:
        assert cp.conjugate_times.shape == (0,)
        assert bool(cp.legendre) and bool(cp.locally_optimal)
        # d^2H/dpy^2 = diag(J^2 / b^2, m^2) = diag(100, 1).
        assert float(cp.legendre_min_eigenvalue) == 1.0
        # Positive along (0, 1], with det > 0 throughout. Near t0 it is small (below
        # 1e-11 at the first step, h = 1/64): the sleigh reaches its positions only
        # through brackets of the frame, so the fields' (q, y) block grows like a high
        # power of t - t0.
        assert np.all(np.asarray(cp.sigma_min[1:]) > 0)
        assert np.all(np.asarray(cp.det_sign[1:]) == 1.0)
        assert float(cp.sigma_min[0]) == 0.0  # fixed start: no (q, y) part at t0
    # (`solve(..., check_second_order=True)` on this extremal: in
    # benchmarks/bench_conjugate.py, which asserts the same verdict; its own test is
    # on the closed form, with one conjugate time and with none.)


def test_jacobi_fields_are_central_differences_of_the_flow(branches):
    # d z(t) / d p(t0) by fourth-order central differences of `tdstar.flow` on the
    # same steps (one GL3 step per output interval of the default grid), against the
    # forward-mode fields: agreement to 1e-7 relative to the fields' size.
    bvp, sols, cps = branches
    sol, cp = sols[0], cps[0]
    ham, n = bvp.hamiltonian, bvp.n
    grid = cp.ts[1:]
    eps = 1e-4
    shifts = np.array([-2, -1, 1, 2]) * eps
    weights = np.array([1, -8, 8, -1]) / (12 * eps)
    z0s = np.stack([np.asarray(sol.zs[0]) + h * np.eye(2 * n)[n + j]
                    for j in range(n) for h in shifts])
    flows = jax.vmap(lambda z0: tdstar.flow(ham, z0, 0.0, grid, sol.args,
                                            steps=1))(z0s)
    flows = np.asarray(flows).reshape(n, 4, len(grid), 2 * n)
    fd = np.einsum("h,jhtk->tkj", weights, flows)
    J = np.asarray(cp.jacobi[1:])
    assert np.max(np.abs(fd - J)) < 1e-7 * np.max(np.abs(J))


def test_wronskian_is_constant(branches):
    # Omega = [[0, I], [-I, 0]] on z = (Q, P). For any two Jacobi fields,
    # J1^T Omega J2 is constant along t (the flow is symplectic, and so is the
    # Gauss-Legendre discrete flow, exactly). The fields of a fixed start span a
    # Lagrangian subspace: all pairs give 0. Over the full basis of fields (E = I)
    # all pairs give Omega itself.
    bvp, sols, cps = branches
    n = bvp.n
    omega = np.block([[np.zeros((n, n)), np.eye(n)], [-np.eye(n), np.zeros((n, n))]])
    J = np.asarray(cps[0].jacobi)
    W = np.einsum("tki,kl,tlj->tij", J, omega, J)
    assert np.max(np.abs(W)) < 1e-12 * np.max(np.abs(J)) ** 2
    sol = sols[0]
    _, _, full, _, _ = eqx.filter_jit(_jacobi_grid)(
        sol.hamiltonian, sol.integrator, sol.ts, sol.zs[:-1], sol.args,
        jnp.eye(2 * n), sol.steps, 1)
    full = np.asarray(full)
    W = np.einsum("tki,kl,tlj->tij", full, omega, full)
    assert np.max(np.abs(W - omega)) < 1e-12 * np.max(np.abs(full)) ** 2


def test_fields_at_given_times(branches):
    # At given times the fields continue the grid's (one partial step from the step
    # point on the left); at the step points they are the grid's.
    bvp, sols, cps = branches
    sol, cp = sols[0], cps[0]
    ts = jnp.concatenate([cp.ts[::16], jnp.array([0.3, 0.77])])
    ts = jnp.sort(ts)
    at = tdstar.conjugate_points(bvp, sol, ts=ts)
    on_grid = np.isin(np.asarray(ts), np.asarray(cp.ts))
    np.testing.assert_allclose(np.asarray(at.jacobi)[on_grid],
                               np.asarray(cp.jacobi[::16]), rtol=0, atol=1e-12 * float(
                                   jnp.max(jnp.abs(cp.jacobi))))
    # (t1 is the end of a step from the last step point but one: equal to round-off.)
    np.testing.assert_allclose(np.asarray(at.zs)[on_grid], np.asarray(cp.zs[::16]),
                               rtol=0, atol=1e-13)
    assert at.conjugate_times.shape == (0,)


# ---------------------------------------------------------------------------------
# Bad input.
# ---------------------------------------------------------------------------------


def test_bad_input(branches):
    bvp, sols, _ = branches
    # The straight line through the obstacle centre: a non-finite failure.
    failed = tdstar.solve(bvp, {"kappa": 0.25}, root_finder=DOGLEG, throw=False)
    assert not bool(failed.converged)
    with pytest.raises(ValueError,
                       match="conjugate points of a non-converged Solution"):
        tdstar.conjugate_points(bvp, failed)
    closed_bvp = _closed_form_bvp(4.0)
    closed = tdstar.solve(closed_bvp, {"omega": 1.0, "s": 1.0}, steps=STEPS)
    with pytest.raises(ValueError, match="its states have size 4"):
        tdstar.conjugate_points(bvp, closed)
    with pytest.raises(ValueError, match="another Hamiltonian"):
        tdstar.conjugate_points(bvp, eqx.tree_at(
            lambda s: s.hamiltonian, sols[0], tdstar.chaplygin_obstacle(b=0.2)))
    with pytest.raises(ValueError, match=r"runs over \[0.0, 4.0\]"):
        tdstar.conjugate_points(_closed_form_bvp(6.0), closed)
    moved = tdstar.BVP(CLOSED_FORM, 0.0, 4.0, tdstar.Fixed(q=[0.5], y=[0.0]),
                       tdstar.Fixed(q=[1.0], y=[0.0]))
    with pytest.raises(ValueError, match="does not satisfy `bvp.start`"):
        tdstar.conjugate_points(moved, closed)
    with pytest.raises(ValueError, match="`ts` must be finite, non-decreasing"):
        tdstar.conjugate_points(bvp, sols[0], ts=jnp.array([0.5, 0.2]))
    with pytest.raises(ValueError, match="`ts` must be finite, non-decreasing"):
        tdstar.conjugate_points(bvp, sols[0], ts=jnp.array([0.5, 1.5]))
    with pytest.raises(ValueError, match="must be a `tdstar.Solution`"):
        tdstar.conjugate_points(bvp, sols[0].zs)
    with pytest.raises(ValueError, match="`check_second_order` must be a bool"):
        tdstar.solve(bvp, {"kappa": 0.25}, check_second_order="yes")
    # A free final time: the test here is the fixed horizon's, which the error
    # names; both refuse before anything is compiled.
    free = tdstar.BVP(CLOSED_FORM, 0.0, tdstar.FreeTime(4.0),
                      tdstar.Fixed(q=[0.0], y=[0.0]), tdstar.Fixed(q=[1.0], y=[0.0]))
    with pytest.raises(ValueError, match="free final time.*fixed-horizon BVP"):
        tdstar.conjugate_points(free, closed)
    with pytest.raises(ValueError, match="with a free final time"):
        tdstar.solve(free, {"omega": 1.0, "s": 1.0}, check_second_order=True)
    with pytest.raises(ValueError, match="call it outside `jax.jit`"):
        jax.jit(lambda s: tdstar.conjugate_points(bvp, s).det)(sols[0])
