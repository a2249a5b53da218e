"""The default root finder, globalised (issue 32, goal 2).

Closed forms: the double integrator x'' = u with cost int (1 + u^2 / 2) from rest
at 0 to rest at 1 in free time: the minimum-energy cost for a horizon T is
6 / T^3 (u = 6/T^2 - 12 t/T^3), so the total T + 6/T^3 is least at T = 18^(1/4).
The Heisenberg integrator (X1 = (1, 0, -y/2), X2 = (0, 1, x/2), cost |u|^2 / 2 on
[0, 1]) from the origin to (0, 0, z): the geodesics are circles of area z traced
once, a family rotated about the z axis (not isolated: the shooting Jacobian is
singular along it), cost 2 pi z.
"""

import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy_references
from helpers import lower_right_path, obstacle_problem

import tdstar
from tdstar._shooting.defaults import default_root_finder
from tdstar._shooting.globalised import GlobalNewton


def _double_integrator_free_time():
    ham = tdstar.Hamiltonian(
        lambda q, y, pq, py, args: pq[0] * y[0] + 0.5 * py[0] ** 2 - 1.0,
        nq=1, ny=1)
    return tdstar.BVP(ham, 0.0, tdstar.FreeTime(1.0), tdstar.Fixed([0.0], [0.0]),
                      tdstar.Fixed([1.0], [0.0]))


def test_bare_hamiltonian_free_time_from_default_guess():
    # Failed with `singular_jacobian` from the default guess (at rest, zero
    # costates) under optimistix's Newton.
    bvp = _double_integrator_free_time()
    sol = tdstar.solve(bvp)
    T = 18**0.25
    # The default Tsit5 (order 5) integrates the cubic x(t) exactly, as GL3 did:
    # round-off only.
    assert abs(float(sol.t1) - T) < 1e-12
    assert abs(float(sol.cost) - (T + 6 / T**3)) < 1e-12
    assert float(sol.residual) < 1e-12
    old = tdstar.solve(bvp, root_finder=optx.Newton(rtol=1e-8, atol=1e-8),
                       throw=False)
    assert not bool(old.converged)


def _heisenberg(z):
    def H(q, y, pq, py, args):
        # A dummy velocity y (its momentum's py^2 / 2, fixed at 0 at both ends).
        X1 = jnp.array([1.0, 0.0, -q[1] / 2])
        X2 = jnp.array([0.0, 1.0, q[0] / 2])
        return 0.5 * (pq @ X1) ** 2 + 0.5 * (pq @ X2) ** 2 + 0.5 * py[0] ** 2

    return tdstar.BVP(tdstar.Hamiltonian(H, nq=3, ny=1), 0.0, 1.0,
                      tdstar.Fixed([0.0, 0.0, 0.0], [0.0]),
                      tdstar.Fixed([0.0, 0.0, z], [0.0]))


def _circle(z):
    """The geodesic to (0, 0, z) with costates: u = v (cos wt, sin wt), w = 2 pi,
    radius r = sqrt(z / pi), pz = w, (px, py) = u + w (y, -x) / 2."""
    r, w = np.sqrt(z / np.pi), 2 * np.pi
    v = w * r

    def guess(t):
        th = w * t
        x, y = r * jnp.sin(th), r * (1 - jnp.cos(th))
        u1, u2 = v * jnp.cos(th), v * jnp.sin(th)
        return (jnp.array([x, y, r**2 * (th - jnp.sin(th)) / 2]), jnp.zeros(1),
                jnp.array([u1 + w * y / 2, u2 - w * x / 2, w]), jnp.zeros(1))

    return guess


def test_degenerate_family_warm_starts():
    # optimistix's Newton stopped at max_steps with residuals 4e-3 to 2e-4.
    sol = tdstar.solve(_heisenberg(1.0), guess=_circle(1.0))
    for z in (1.1, 1.2, 1.3):
        sol = tdstar.solve(_heisenberg(z), guess=sol)
        assert float(sol.residual) < 1e-8
        # The family's cost 2 pi z, to the discretisation error (measured 3.4e-12
        # relative with the default 8 x 16 Tsit5 steps, 1.1e-11 with 8 x 8 GL3).
        # Tsit5's discrete circles close only to 1.0e-11 in the residual (its
        # least-squares minimum: no exact root), where the damped mode ends on a
        # step within round-off (it ran to `max_steps` before).
        assert abs(float(sol.cost) / (2 * np.pi * z) - 1) < 1e-9
    old = tdstar.solve(_heisenberg(1.1), guess=tdstar.solve(_heisenberg(1.0),
                                                            guess=_circle(1.0)),
                       root_finder=optx.Newton(rtol=1e-8, atol=1e-8), throw=False)
    assert not bool(old.converged)


@pytest.mark.parametrize("kappa", [0.25])
def test_regular_problem_is_newton(kappa):
    # On a regular warm start the iterations and the answer are Newton's, bit for
    # bit in the residual (measured: 4 iterations each, warm obstacle).
    bvp = obstacle_problem()
    seed = tdstar.solve(bvp, {"kappa": 0.24}, guess=lower_right_path,
                        root_finder=optx.Dogleg(rtol=1e-10, atol=1e-10))
    new = tdstar.solve(bvp, {"kappa": kappa}, guess=seed,
                       root_finder=GlobalNewton(rtol=1e-8, atol=1e-8))
    old = tdstar.solve(bvp, {"kappa": kappa}, guess=seed,
                       root_finder=optx.Newton(rtol=1e-8, atol=1e-8))
    assert int(new.iterations) == int(old.iterations)
    assert float(new.residual) == float(old.residual)
    assert float(new.cost) == float(old.cost)
    # The default for the default explicit integrator: chord steps while each
    # reduces the residual 10-fold (measured: 1 Jacobian and 8 chord steps, the
    # residual 3.8e-1, 5.3e-3, 1.5e-4, ..., 9.3e-14), then stopped at the
    # residual's round-off: the same root to round-off (the costs measured 7e-15
    # apart).
    chord = tdstar.solve(bvp, {"kappa": kappa}, guess=seed)
    assert bool(chord.converged) and int(chord.iterations) > int(old.iterations)
    assert float(chord.residual) < 1e-12
    assert abs(float(chord.cost) - float(old.cost)) < 1e-13 * float(old.cost)


def test_chord_is_the_default_for_explicit_integrators_only():
    # GaussLegendre's residual (its stage solves) costs nearly its Jacobian: chord
    # steps were 1.2-1.3x slower warm there (src/tdstar/_shooting/defaults.py).
    assert default_root_finder(tdstar.RungeKutta()).core.chord == 10.0
    assert default_root_finder(tdstar.GaussLegendre(3)).core.chord is None
    for bad in (1.0, 0.5, -2.0):
        with pytest.raises(ValueError, match="`chord`"):
            GlobalNewton(rtol=1e-8, atol=1e-8, chord=bad)


def test_sleigh_from_rest():
    # At rest with zero costates the sleigh's shooting Jacobian is singular, where
    # optimistix's Newton stops at once (`singular_jacobian`, tests/test_errors.py);
    # Levenberg-Marquardt converges (measured 28 iterations), and so does the
    # default now. Against scipy's solve_bvp (tests/scipy_references.py: cost
    # 14.548607921975); the default 8 x 16 Tsit5 steps are 2.1e-11 relative off
    # (8 x 8 GL3 steps 1.0e-11).
    bvp = tdstar.BVP(tdstar.chaplygin_sleigh(), 0.0, 1.0,
                     tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
    cost, _ = scipy_references.sleigh()
    sol = tdstar.solve(bvp)
    assert float(sol.residual) < 1e-12
    np.testing.assert_allclose(float(sol.cost), cost, rtol=5e-11)


def test_advice_names_the_problem():
    # The advice for a Hamiltonian given directly, with a free final time: its
    # default guess and its horizon, not the nonholonomic "give the guess
    # velocities" alone.
    with pytest.raises(tdstar.ShootingError) as info:
        tdstar.solve(_double_integrator_free_time(), max_steps=1)
    message = str(info.value)
    assert "given a Hamiltonian, not an OptimalControlProblem" in message
    assert "The final time is free" in message
    with pytest.raises(tdstar.ShootingError) as info:
        tdstar.solve(_heisenberg(1.0), max_steps=1)
    assert "The final time is free" not in str(info.value)
