"""Neighbouring-extremal feedback and closed-loop simulation (issue 37): the gain
against central differences of re-solved problems (an independent method: the
solver itself, not the fields), the conjugate time of a closed form, the closed loop
of the paper's sleigh from perturbed starts, and bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import tdstar


# The paper's sleigh (section 3.2), rest to rest in unit time.
START = np.zeros(5)
END = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
# A start 0.01-0.03 off the rest state in every component.
PERTURBED = np.array([0.02, -0.01, 0.03, 0.01, -0.02])


def _bvp(problem, t0, x0):
    return tdstar.BVP(problem, t0, 1.0, tdstar.Fixed(q=x0[:3], y=x0[3:]),
                      tdstar.Fixed(q=END[:3], y=END[3:]))


@pytest.fixture(scope="module")
def sleigh():
    problem = tdstar.chaplygin_sleigh_problem()
    sol = tdstar.solve(_bvp(problem, 0.0, START))
    return problem, sol, tdstar.feedback(sol)


_gains = eqx.filter_jit(lambda fb, ts: jax.vmap(fb.gain)(ts))
_states = eqx.filter_jit(lambda fb, ts: jax.vmap(fb.state)(ts))


def test_gain_is_the_derivative_of_the_resolved_control(sleigh):
    # K(t) against central differences of u*(t) over the problem re-solved from
    # (q*(t), y*(t)) + h e_i on [t, t1], at t0 and at an interior time off the
    # grid (0.4 is not one of its step points, 1/64 apart). All 20 re-solves in one
    # compiled vmap, warm-started from the extremal.
    problem, sol, fb = sleigh
    times = np.array([0.0, 0.4])
    q, y = _states(fb, jnp.asarray(times))
    centre = np.concatenate([np.asarray(q), np.asarray(y)], axis=1)
    h = 1e-4  # truncation ~h^2 K''' and round-off ~1e-14 / h: both ~1e-9 here
    E = np.eye(5)
    starts = np.concatenate([c + s * h * E for c in centre for s in (1, -1)])
    t0s = np.repeat(times, 10)

    @jax.jit
    @jax.vmap
    def resolved_control(x0, t0):
        s = tdstar.solve(_bvp(problem, t0, x0), guess=sol, throw=False)
        z = s.zs[0]
        return problem.optimal_controls(z[:3], z[3:5], z[8:]), s.converged

    us, ok = resolved_control(jnp.asarray(starts), jnp.asarray(t0s))
    assert np.all(np.asarray(ok))
    us = np.asarray(us).reshape(2, 2, 5, 2)  # time, sign, direction, control
    K_fd = (us[:, 0] - us[:, 1]).transpose(0, 2, 1) / (2 * h)
    K = np.asarray(_gains(fb, jnp.asarray(times)))
    for k, k_fd in zip(K, K_fd):
        # Relative to the gain's size (measured: 1.2e-9 at t0, 5.5e-9 at 0.4).
        assert np.max(np.abs(k - k_fd)) <= 1e-4 * np.max(np.abs(k_fd))
    # The feedback's nominal is the extremal's (flowed backwards from the nodes
    # rather than forwards: 1.1e-11 apart, the nodes' own mismatch).
    np.testing.assert_allclose(np.asarray(fb.control(0.4)),
                               np.asarray(sol.controls(0.4)), rtol=0, atol=1e-9)


def test_feedback_reaches_the_target_from_a_perturbed_start(sleigh):
    problem, sol, fb = sleigh
    run = lambda x0, controller: tdstar.simulate(  # noqa: E731
        problem, 0.0, 1.0, x0[:3], x0[3:], controller)
    nominal = run(START, fb.open_loop())
    open_loop = run(PERTURBED, fb.open_loop())
    closed = run(PERTURBED, fb)
    error = lambda r: np.linalg.norm(  # noqa: E731
        np.concatenate([r.q[-1], r.y[-1]]) - END)
    # The extremal's own control from its own start lands on the target.
    assert error(nominal) < 1e-8
    # The order of magnitude for the open loop (0.055 there).
    print(f"open loop {error(open_loop):.3e}, feedback {error(closed):.3e}")
    assert 0.02 < error(open_loop) < 0.2
    # Measured: 0.0566 open loop, 6.4e-5 closed (0.11%).
    assert error(closed) <= 0.01 * error(open_loop)
    # The output's layout and the controller's values at the saved times.
    assert closed.q.shape == (1, 3) and closed.y.shape == (1, 2)
    assert closed.u.shape == (1, 2)
    np.testing.assert_allclose(closed.u[0], fb(1.0, closed.q[0], closed.y[0]),
                               rtol=1e-12, atol=1e-12)


# q'''' = omega^4 q (test_conjugate.py's closed form): u = py, with the controls
# given, so that the feedback applies. Clamped ends at 0 and T: t is conjugate to
# T where omega (T - t) is a root of cosh x cos x = 1, the first 4.7300...
def _closed_form_H(q, y, pq, py, args):
    return jnp.sum(pq * y) + jnp.sum(py**2) / 2 + jnp.sum(q**2) / 2


def test_gain_stops_at_the_conjugate_time():
    H = tdstar.Hamiltonian(_closed_form_H, nq=1, ny=1,
                           optimal_controls_fn=lambda q, y, pq, py, args: py)
    T = 6.0
    bvp = tdstar.BVP(H, 0.0, T, tdstar.Fixed(q=[0.0], y=[0.0]),
                     tdstar.Fixed(q=[1.0], y=[0.0]))
    sol = tdstar.solve(bvp, steps=32)
    with pytest.warns(RuntimeWarning, match="conjugate to its end"):
        fb = tdstar.feedback(sol, bvp)
    root = scipy.optimize.brentq(lambda x: np.cosh(x) * np.cos(x) - 1, 4.0, 5.0,
                                 xtol=1e-15)
    assert abs(float(fb.valid_from) - (T - root)) < 1e-8
    K = np.asarray(_gains(fb, jnp.asarray([0.5, 3.0])))
    assert np.all(np.isnan(K[0])) and np.all(np.isfinite(K[1]))


def test_bad_input(sleigh):
    problem, sol, fb = sleigh
    # A solution whose Hamiltonian is a bare one (no `optimal_controls_fn`), as a
    # solve of a BVP built from it returns: the extremal's own, swapped (a solve of
    # its own would be one more program to compile, for a check that reads
    # `sol.hamiltonian` only).
    bare = tdstar.Hamiltonian(lambda q, y, pq, py, args: sol.hamiltonian(
        jnp.concatenate([q, y, pq, py]), args), nq=3, ny=2)
    assert bare.optimal_controls_fn is None
    with pytest.raises(ValueError, match="has no controls"):
        tdstar.feedback(eqx.tree_at(lambda s: s.hamiltonian, sol, bare))
    general = tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=START[:3], y=START[3:]),
                         None, bc=lambda z0, z1, args: z1[:5] - END)
    with pytest.raises(ValueError, match="`bvp` has general boundary conditions"):
        tdstar.feedback(sol, general)
    bounded = tdstar.OptimalControlProblem(problem.system, problem.cost,
                                           quadratic=True, bounds=(-20.0, 20.0))
    with pytest.raises(ValueError, match="`bvp`'s problem has control `bounds`"):
        tdstar.feedback(sol, _bvp(bounded, 0.0, START))
    with pytest.raises(ValueError, match="`sol` solves a problem with control"):
        tdstar.feedback(eqx.tree_at(lambda s: s.hamiltonian, sol,
                                    bounded.hamiltonian()))
    with pytest.raises(ValueError, match="`hold`"):
        tdstar.feedback(sol, hold=2.0)
    with pytest.raises(ValueError, match="did not converge"):
        tdstar.feedback(eqx.tree_at(lambda s: s.converged, sol, jnp.asarray(False)))
    with pytest.raises(ValueError, match="`controller"):
        tdstar.simulate(problem, 0.0, 1.0, START[:3], START[3:],
                        lambda t, q, y: jnp.zeros(3))
    with pytest.raises(ValueError, match="`problem`"):
        tdstar.simulate(sol.hamiltonian, 0.0, 1.0, START[:3], START[3:], fb)
    with pytest.raises(ValueError, match="`q0`"):
        tdstar.simulate(problem, 0.0, 1.0, START[:2], START[3:], fb)


def test_gain_with_a_free_end_component():
    # The closed form with y free at T (its costate zero there, `Fixed(q=[1.0])`):
    # the gain from the end's fields that keep py(T) = 0, against central
    # differences of u* = py at t over the problem re-solved on [t, T].
    H = tdstar.Hamiltonian(_closed_form_H, nq=1, ny=1,
                           optimal_controls_fn=lambda q, y, pq, py, args: py)
    T = 2.0

    def bvp(t0, x0):
        return tdstar.BVP(H, t0, T, tdstar.Fixed(q=x0[:1], y=x0[1:]),
                          tdstar.Fixed(q=[1.0]))

    sol = tdstar.solve(bvp(0.0, np.zeros(2)), steps=32)
    fb = tdstar.feedback(sol, bvp(0.0, np.zeros(2)))
    times = np.array([0.0, 0.7])
    q, y = _states(fb, jnp.asarray(times))
    centre = np.concatenate([np.asarray(q), np.asarray(y)], axis=1)
    h = 1e-4
    starts = np.concatenate([c + s * h * np.eye(2) for c in centre for s in (1, -1)])

    @jax.jit
    @jax.vmap
    def resolved_control(x0, t0):
        s = tdstar.solve(bvp(t0, x0), guess=sol, steps=32, throw=False)
        return s.zs[0][3:], s.converged

    us, ok = resolved_control(jnp.asarray(starts), jnp.asarray(np.repeat(times, 4)))
    assert np.all(np.asarray(ok))
    us = np.asarray(us).reshape(2, 2, 2, 1)
    K_fd = (us[:, 0] - us[:, 1]).transpose(0, 2, 1) / (2 * h)
    K = np.asarray(_gains(fb, jnp.asarray(times)))
    # Measured: 7e-12 relative at worst (a linear problem: no truncation error).
    np.testing.assert_allclose(K, K_fd, rtol=1e-6, atol=0)


def test_simulate_a_kinematic_system():
    # The unicycle qdot = (v cos th, v sin th, w) at constant (v, w): the circle
    # x = (v/w) sin(w t), y = (v/w) (1 - cos(w t)), th = w t.
    system = tdstar.KinematicSystem(
        lambda q, args: jnp.array([[jnp.cos(q[2]), 0.0], [jnp.sin(q[2]), 0.0],
                                   [0.0, 1.0]]), nq=3, nu=2)
    v, w = 1.5, 0.7
    ts = np.linspace(0.0, 2.0, 5)
    r = tdstar.simulate(system, 0.0, 2.0, np.zeros(3), None,
                        lambda t, q, y: jnp.array([v, w]), ts=ts)
    exact = np.stack([v / w * np.sin(w * ts), v / w * (1 - np.cos(w * ts)), w * ts],
                     axis=1)
    np.testing.assert_allclose(r.q, exact, rtol=0, atol=1e-9)
    assert r.y.shape == (5, 0) and r.u.shape == (5, 2)


def test_gain_of_a_kinematic_problem():
    # The Heisenberg geodesic over half a circle (test_kinematic.py's): the gain
    # du*/dq (nu = 2, nq = 3, no y) against central differences of u*(0) over
    # re-solves from perturbed starts (each the first solve's compiled program).
    problem = tdstar.OptimalControlProblem(
        tdstar.KinematicSystem(lambda q, args: jnp.array(
            [[1.0, 0.0], [0.0, 1.0], [-q[1] / 2, q[0] / 2]]), nq=3, nu=2),
        lambda q, u, args: 0.5 * u @ u, quadratic=True)
    c, omega = 0.8 + 0.6j, np.pi
    xy = c * (np.exp(1j * omega) - 1) / (1j * omega)
    end = np.array([xy.real, xy.imag, abs(c) ** 2 * omega / (2 * omega**2)])

    def bvp(x0):
        return tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=x0), tdstar.Fixed(q=end))

    def guess(t):  # the geodesic itself
        e = jnp.exp(1j * omega * t)
        xy = c * (e - 1) / (1j * omega)
        z = abs(c) ** 2 * (omega * t - jnp.sin(omega * t)) / (2 * omega**2)
        return (jnp.stack([xy.real, xy.imag, z]), jnp.zeros(0),
                jnp.array([c.real, c.imag, omega]), jnp.zeros(0))

    sol = tdstar.solve(bvp(np.zeros(3)), guess=guess)
    fb = tdstar.feedback(sol)
    h = 1e-5
    K_fd = np.stack([
        (np.asarray(tdstar.solve(bvp(h * e), guess=sol).controls(0.0))
         - np.asarray(tdstar.solve(bvp(-h * e), guess=sol).controls(0.0))) / (2 * h)
        for e in np.eye(3)], axis=1)
    K = np.asarray(_gains(fb, jnp.zeros(1)))[0]
    # Measured: 6.5e-10 relative to the gain's size.
    assert K.shape == (2, 3)
    assert np.max(np.abs(K - K_fd)) <= 1e-4 * np.max(np.abs(K_fd))


def test_gain_with_a_free_final_time():
    # The double integrator q'' = u with cost int (c + u^2 / 2), T free (README,
    # "Free final time": H = pq y + py^2 / 2 - c, T* = (18 d^2 / c)^(1/4)). The
    # gain keeps H = 0 at the moved end; against central differences of u* = py
    # at t over the free-time problem re-solved from perturbed states on [t, T'].
    H = tdstar.Hamiltonian(
        lambda q, y, pq, py, args: jnp.sum(pq * y) + jnp.sum(py**2) / 2 - args["c"],
        nq=1, ny=1, optimal_controls_fn=lambda q, y, pq, py, args: py)
    args = {"c": 1.0}

    def bvp(t0, x0, horizon):
        return tdstar.BVP(H, t0, tdstar.FreeTime(horizon),
                          tdstar.Fixed(q=x0[:1], y=x0[1:]),
                          tdstar.Fixed(q=[1.0], y=[0.0]))

    sol = tdstar.solve(bvp(0.0, np.zeros(2), 2.0), args, steps=32)
    assert abs(float(sol.t1) - 18**0.25) < 1e-10
    fb = tdstar.feedback(sol, bvp(0.0, np.zeros(2), 2.0))
    times = np.array([0.0, 0.8])
    q, y = _states(fb, jnp.asarray(times))
    h = 1e-5
    K_fd = np.zeros((2, 1, 2))
    for k, t in enumerate(times):
        centre = np.array([float(q[k][0]), float(y[k][0])])
        for i, e in enumerate(np.eye(2)):
            u = [float(tdstar.solve(bvp(t, centre + s * h * e, float(sol.t1) - t),
                                    args, guess=sol, steps=32).zs[0][3])
                 for s in (1, -1)]
            K_fd[k, 0, i] = (u[0] - u[1]) / (2 * h)
    K = np.asarray(_gains(fb, jnp.asarray(times)))
    # Measured: 1.3e-11 and 2.5e-11 relative to the gain's size.
    for k, k_fd in zip(K, K_fd):
        assert np.max(np.abs(k - k_fd)) <= 1e-6 * np.max(np.abs(k_fd))
    # The fixed horizon's gain differs: the free time matters.
    fixed = np.asarray(_gains(tdstar.feedback(sol), jnp.asarray(times)))
    assert np.max(np.abs(fixed - K)) > 0.1
