"""Sweeps and continuation over kappa on the paper's obstacle problem (section 3.3):
agreement with independent `tdstar.solve` calls, sub-stepping, isolation of failing
points, sensitivities against finite differences and the envelope theorem, sharding.

Every expected value comes from an independent computation: `tdstar.solve` (optimistix
Newton, no continuation machinery), central finite differences of `solve`'s cost, or
the envelope theorem's integral along the optimal path. One batch size (12 values) and
one chunk size are used throughout, so that each compiled function is reused.
"""

import json
import os
import re
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import lower_right_path, OBSTACLE_CENTRE as CENTRE, obstacle_problem

import tdstar


TESTS = os.path.dirname(os.path.abspath(__file__))

KAPPAS = np.linspace(1.0, 0.8, 12)
# The two that cannot converge: kappa < 0 makes the potential attractive, the cost
# unbounded below and the extremal run into the singularity r = 0 of 1/r^2; nan has
# no vector field at all.
SINGULAR = {4: -2.0, 8: np.nan}
# The sweep's tolerance (ContinuationNewton: the next correction is below
# 1e-12 (1 + |u|), |u| <= 25 here) and the reference Newton's (~1e-15 after its last
# quadratic step) both sit well inside this.
AGREE = 1e-10


def kappa_args(values):
    return {"kappa": jnp.asarray(values, dtype=float)}


@pytest.fixture(scope="module")
def problem():
    """The obstacle BVP and its kappa = 1 extremal on the lower-right branch.

    At kappa = 1 plain Newton converges from the bent path (at 0.5 it needs a
    trust-region method), so one compiled solver serves every reference below.
    """
    bvp = obstacle_problem()
    start = tdstar.solve(bvp, {"kappa": 1.0}, guess=lambda t: lower_right_path(t, 0.3))
    return bvp, start


@pytest.fixture(scope="module")
def references(problem):
    """Independent solves along KAPPAS: `tdstar.solve`, each warm-started from the
    previous reference (no sweep code involved)."""
    bvp, start = problem
    sols, previous = [], start
    for kappa in KAPPAS:
        previous = tdstar.solve(bvp, {"kappa": kappa}, guess=previous)
        sols.append(previous)
    return sols


@pytest.fixture(scope="module")
def continuation(problem, sharded_run):
    # (Requesting `sharded_run` here starts the 4-device subprocess first.)
    bvp, start = problem
    return tdstar.sweep(bvp, kappa_args(KAPPAS), guess=start)


def point(sol, i):
    return jax.tree.map(lambda x: x[i], sol)


def assert_matches(sweep, references, indices=None):
    indices = range(len(references)) if indices is None else indices
    for i in indices:
        ref = references[i]
        np.testing.assert_allclose(sweep.cost[i], ref.cost, rtol=0, atol=AGREE)
        np.testing.assert_allclose(sweep.zs[i], ref.zs, rtol=0, atol=AGREE)


# ---------------------------------------------------------------------------------
# Agreement with independent solves.
# ---------------------------------------------------------------------------------


def test_continuation_equals_independent_solves(continuation, references):
    sol = continuation
    assert sol.cost.shape == (12,) and sol.zs.shape == (12, 9, 10)
    assert np.all(np.asarray(sol.converged))
    assert np.all(np.asarray(sol.residual) < 1e-9)
    np.testing.assert_array_equal(sol.args["kappa"], KAPPAS)
    assert_matches(sol, references)
    # Point i, split off the batch, is an ordinary Solution (dense output works).
    one = point(sol, 5)
    q, _, _, _ = one.evaluate(jnp.asarray([0.0, 1.0]))
    np.testing.assert_allclose(q, [[0, 0, 0], [1, 1, 0]], atol=1e-9)


def test_continuation_inside_jit_equals_outside(problem, continuation):
    """A continuation sweep traced into a user's `jax.jit` (the parameter values
    traced): the same path as outside, point for point. (The default progress meter
    was once asked, inside the trace, how many points had failed.)"""
    bvp, start = problem
    jitted = jax.jit(lambda k: tdstar.sweep(bvp, {"kappa": k}, guess=start))
    sol = jitted(jnp.asarray(KAPPAS))
    assert np.all(np.asarray(sol.converged))
    np.testing.assert_array_equal(sol.iterations, continuation.iterations)
    # The same arithmetic compiled into another program: round-off apart.
    np.testing.assert_allclose(sol.cost, continuation.cost, rtol=1e-12)
    np.testing.assert_allclose(sol.zs, continuation.zs, rtol=0, atol=1e-10)


# The vmapped sweeps: 64 points (with 50 or more lanes XLA:CPU hung, idle, on the
# batched `lax.cond` of ContinuationNewton's Jacobian refresh, while 12 lanes ran; the
# vmapped solves now select instead, `branchless`), on the default steps: the
# default Tsit5 has no stage solver whose `cond` every lane runs (with GL3 this was
# the slowest configuration here, on 2 steps per segment); on 2 Tsit5 steps kappa =
# -2 has a discrete root, so the disturbed point would not fail. One compiled
# program for the clean and the disturbed values.
VMAP_KAPPAS = np.linspace(1.0, 0.8, 64)
VMAP_STEPS = None


@pytest.fixture(scope="module")
def vmapped(problem):
    bvp, start = problem
    return tdstar.sweep(bvp, kappa_args(VMAP_KAPPAS), guess=start,
                        mode=tdstar.Independent(vmap=True), steps=VMAP_STEPS)


@pytest.mark.parametrize("mode", [tdstar.Independent(), tdstar.Independent(vmap=True)])
def test_independent_modes_equal_solve_from_the_same_guess(problem, vmapped, mode):
    bvp, start = problem
    kappas = VMAP_KAPPAS if mode.vmap else KAPPAS
    steps = VMAP_STEPS if mode.vmap else None
    sol = (vmapped if mode.vmap else
           tdstar.sweep(bvp, kappa_args(kappas), guess=start, mode=mode))
    assert np.all(np.asarray(sol.converged))
    # Each against `solve` from the same guess (not warm-started along the sweep).
    for i in (0, 5, 11) if not mode.vmap else (0, 37, 63):
        ref = tdstar.solve(bvp, {"kappa": kappas[i]}, guess=start, steps=steps)
        np.testing.assert_allclose(sol.cost[i], ref.cost, rtol=0, atol=AGREE)
        np.testing.assert_allclose(sol.zs[i], ref.zs, rtol=0, atol=AGREE)


def test_batch_of_guesses(problem, continuation, references):
    # An earlier sweep as the guesses: every point starts at its own solution.
    bvp, _ = problem
    sol = tdstar.sweep(bvp, kappa_args(KAPPAS), guess=continuation, mode="map")
    assert np.all(np.asarray(sol.converged))
    assert np.all(np.asarray(sol.iterations) <= 1)
    assert_matches(sol, references)


def test_halving_reaches_what_a_direct_step_cannot(problem, continuation):
    # From kappa = 1 straight to 0.01 (then on down): the direct step fails Newton's
    # monotonicity test, the halved steps get there, on the same (lower-right) branch
    # as a slow path of independent solves.
    bvp, start = problem
    values = np.concatenate([[1.0], np.linspace(0.01, 0.008, 11)])
    no_halving = tdstar.sweep(bvp, kappa_args(values), guess=start,
                              mode=tdstar.Continuation(max_halvings=0))
    assert not bool(no_halving.converged[1])
    # Rejected by the monotonicity test, and said so (not "diverged").
    assert bool(point(no_halving, 1).result
                == tdstar.RESULTS.continuation_step_rejected)
    halved = tdstar.sweep(bvp, kappa_args(values), guess=start)
    assert np.all(np.asarray(halved.converged))
    # The halving's rejected attempts count in the point's iterations.
    assert int(halved.iterations[1]) > int(halved.iterations[2])
    reference = start
    for kappa in np.geomspace(1.0, 0.01, 40):
        reference = tdstar.solve(bvp, {"kappa": kappa}, guess=reference)
    np.testing.assert_allclose(halved.cost[1], reference.cost, rtol=0, atol=AGREE)
    np.testing.assert_allclose(halved.zs[1], reference.zs, rtol=0, atol=AGREE)


def test_chunks_progress_and_turning_back(problem, continuation, references, capsys):
    # Down the 12 values and back up, in two chunks of 12 (the compiled chunk of the
    # one-call sweep is reused), with a progress line.
    bvp, start = problem
    values = np.concatenate([KAPPAS, KAPPAS[::-1]])
    sol = tdstar.sweep(bvp, kappa_args(values), guess=start, chunk_size=12,
                       progress_meter=tdstar.TextProgressMeter())
    # The whole of stderr: one line, rewritten after each chunk of 12, then closed.
    assert re.fullmatch(r"\rtdstar\.sweep: 12/24 points, 0 failed, \d+\.\d s"
                        r"\rtdstar\.sweep: 24/24 points, 0 failed, \d+\.\d s\n",
                        capsys.readouterr().err)
    assert np.all(np.asarray(sol.converged))
    # The first chunk is the one-call sweep, bit for bit.
    np.testing.assert_array_equal(sol.zs[:12], continuation.zs)
    # Where the sweep turns back, the extrapolation restarts and still lands on the
    # same solutions.
    reversed_refs = references[::-1]
    for i in range(12):
        np.testing.assert_allclose(sol.zs[12 + i], reversed_refs[i].zs, rtol=0,
                                   atol=AGREE)


# ---------------------------------------------------------------------------------
# Failing points.
# ---------------------------------------------------------------------------------


def disturbed_kappas(values=KAPPAS):
    values = values.copy()
    for i, v in SINGULAR.items():
        values[i] = v
    return values


@pytest.mark.parametrize("mode", ["continuation", "map", "vmap"])
def test_failing_points_leave_the_others_untouched(problem, continuation, vmapped,
                                                   mode):
    bvp, start = problem
    if mode == "vmap":  # the 64-lane configuration above, and its clean sweep
        clean = vmapped
        sol = tdstar.sweep(bvp, kappa_args(disturbed_kappas(VMAP_KAPPAS)),
                           guess=start, mode=mode, steps=VMAP_STEPS)
    else:
        clean = (continuation if mode == "continuation" else
                 tdstar.sweep(bvp, kappa_args(KAPPAS), guess=start, mode=mode))
        sol = tdstar.sweep(bvp, kappa_args(disturbed_kappas()), guess=start,
                           mode=mode)
    converged = np.asarray(sol.converged)
    expected = np.ones(len(converged), bool)
    expected[list(SINGULAR)] = False
    np.testing.assert_array_equal(converged, expected)
    for i in SINGULAR:
        assert not bool(point(sol, i).result == tdstar.RESULTS.successful)
    if mode == "continuation":
        # The path steps over the failed values (from the last value reached before
        # them), so its neighbours are found from other predictors: the same
        # solutions to the solver's tolerance.
        np.testing.assert_allclose(np.asarray(sol.zs)[expected],
                                   np.asarray(clean.zs)[expected], rtol=0, atol=AGREE)
    else:
        # Independent lanes: bit for bit.
        np.testing.assert_array_equal(np.asarray(sol.zs)[expected],
                                      np.asarray(clean.zs)[expected])
        np.testing.assert_array_equal(np.asarray(sol.cost)[expected],
                                      np.asarray(clean.cost)[expected])


def test_throw_raises_with_the_partial_results_attached(problem):
    bvp, start = problem
    with pytest.raises(tdstar.ShootingError, match=r"2 of 12 points failed") as info:
        tdstar.sweep(bvp, kappa_args(disturbed_kappas()), guess=start, throw=True)
    sol = info.value.solution
    assert int(np.sum(np.asarray(sol.converged))) == 10


# ---------------------------------------------------------------------------------
# Sensitivities.
# ---------------------------------------------------------------------------------


def envelope_dcost_dkappa(sol):
    """The envelope theorem's dJ*/dkappa along each extremal of a sweep.

    J*(kappa) = min over controls of int_0^T L dt, L = (u1^2 + u2^2)/2 + kappa/(2 r^2),
    subject to the nonholonomic dynamics and fixed end states. At the optimum the
    augmented functional int [L + lambda.(f(x, u) - xdot)] dt equals J*, and its first
    variations in x, u and lambda vanish (Pontryagin's conditions; the variation of x
    vanishes at both fixed ends). So differentiating J*(kappa) = that functional at
    the optimum leaves only the explicit dependence:

        dJ*/dkappa = int_0^T dL/dkappa dt = int_0^T 1 / (2 r(t)^2) dt.

    The same holds for the discrete problem: Gauss-Legendre collocation of the
    state-costate system is the optimality system of the collocation-discretised
    control problem whose cost is the collocation quadrature of L (Hager 2000;
    Sanz-Serna 2016: the costate scheme of a Runge-Kutta discretisation with b_i > 0
    is the symplectic partner of the state's, which for Gauss is Gauss itself), and
    that is how `Solution.cost` is integrated. So the integral is taken with the same
    quadrature along the same stages: integrated from each node with the solution's
    integrator and steps. Nothing here uses the implicit differentiation under test.
    """
    ham = obstacle_problem().hamiltonian

    def inverse_square(t, z):
        return 0.5 / ((z[0] - CENTRE[0]) ** 2 + (z[1] - CENTRE[1]) ** 2)

    @jax.jit
    def integral(zs, ts, kappa):
        def segment(z, a, b):
            _, _, quad = sol.integrator.segment(ham, z, a, b, {"kappa": kappa},
                                                sol.steps, inverse_square)
            return quad

        return jnp.sum(jax.vmap(segment)(zs[:-1], ts[:-1], ts[1:]))

    return np.array([float(integral(sol.zs[i], sol.ts[i], sol.args["kappa"][i]))
                     for i in range(sol.zs.shape[0])])


def central_difference(bvp, sol, kappa, h, what):
    plus = tdstar.solve(bvp, {"kappa": kappa + h}, guess=sol)
    minus = tdstar.solve(bvp, {"kappa": kappa - h}, guess=sol)
    return (np.asarray(what(plus)) - np.asarray(what(minus))) / (2 * h)


def test_dcost_dkappa_against_finite_differences_and_the_envelope(problem,
                                                                   continuation):
    bvp, _ = problem
    derivative = np.asarray(tdstar.sensitivity(bvp, continuation).cost["kappa"])
    assert derivative.shape == (12,)
    # (a) Central differences of solve's cost, h = 1e-4: truncation h^2 J'''/6 and
    # round-off 1e-14 / h are both ~1e-9 relative here.
    for i in (0, 6, 11):
        fd = central_difference(bvp, point(continuation, i), KAPPAS[i], 1e-4,
                                lambda s: s.cost)
        np.testing.assert_allclose(derivative[i], fd, rtol=1e-6)
    # (b) The envelope theorem (independent of implicit differentiation). The issue
    # asks for 1e-8; being an identity of the discrete problem, it holds to round-off
    # (measured <= 1e-12).
    np.testing.assert_allclose(derivative, envelope_dcost_dkappa(continuation),
                               rtol=1e-10)


def test_grad_and_jacfwd_through_solve(problem, continuation):
    bvp, _ = problem
    i = 3
    guess, kappa = point(continuation, i), KAPPAS[i]

    # From its own solution: converged at once, within the two Newton steps of
    # test_derivatives_of_a_failed_solve's solves, whose compiled programs (`grad`,
    # `jacfwd`; `max_steps` is static) these are then (that test 10 s -> 1 s). The
    # solve's own output (`converged`) is read off `jacfwd`'s program (`has_aux`):
    # no third program for the plain solve.
    def solve(k):
        return tdstar.solve(bvp, {"kappa": k}, guess=guess, max_steps=2, throw=False)

    def costates(k):
        s = solve(k)
        return s.zs[0, 5:], s.converged

    jac, converged = jax.jacfwd(costates, has_aux=True)(jnp.asarray(kappa))
    assert bool(converged)
    grad = jax.grad(lambda k: solve(k).cost)(jnp.asarray(kappa))
    fd = central_difference(bvp, guess, kappa, 1e-4, lambda s: s.cost)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)
    sens = tdstar.sensitivity(bvp, continuation)
    np.testing.assert_allclose(grad, sens.cost["kappa"][i], rtol=1e-10)
    # The initial costates (pq, py at t = 0), `jac` above.
    fd = central_difference(bvp, guess, kappa, 1e-4, lambda s: s.zs[0, 5:])
    np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)))
    np.testing.assert_allclose(jac, sens.zs["kappa"][i, 0, 5:], rtol=1e-10)


def test_derivatives_of_a_failed_solve(problem):
    """Through a solve that did not converge (two Newton steps from the kappa = 1
    extremal to kappa = 0.4): `jax.grad` and `jax.jacfwd` give NaN with
    `throw=False` (they gave a finite number of nothing: 12.87), and with
    `throw=True` the `ShootingError` (it was a `TracerArrayConversionError`)."""
    bvp, start = problem

    def cost(k, throw):
        return tdstar.solve(bvp, {"kappa": k}, guess=start, max_steps=2,
                            throw=throw).cost

    def cost_and_converged(k):
        # The solve's own `converged` from `jacfwd`'s program (`has_aux`): the plain
        # solve would be a program of its own to compile.
        s = tdstar.solve(bvp, {"kappa": k}, guess=start, max_steps=2, throw=False)
        return s.cost, s.converged

    derivative, converged = jax.jacfwd(cost_and_converged, has_aux=True)(0.4)
    assert not bool(converged)
    assert np.isnan(float(jax.grad(cost)(0.4, False)))
    assert np.isnan(float(derivative))
    with pytest.raises(tdstar.ShootingError, match="after 2 iterations"):
        jax.grad(cost)(0.4, True)


def test_sensitivity_of_a_sweep_with_failed_points(problem, continuation):
    """A sweep with a NaN and an unreachable kappa (`disturbed_kappas`): the failed
    points' derivatives are NaN and the others' those of the clean sweep (they
    were all lost to lineax's error on the NaN point's linear solve)."""
    bvp, start = problem
    sol = tdstar.sweep(bvp, kappa_args(disturbed_kappas()), guess=start)
    got = np.asarray(tdstar.sensitivity(bvp, sol).cost["kappa"])
    clean = np.asarray(tdstar.sensitivity(bvp, continuation).cost["kappa"])
    failed = np.zeros(len(KAPPAS), bool)
    failed[list(SINGULAR)] = True
    assert np.all(np.isnan(got[failed]))
    # The solutions agree to AGREE (the path steps over the failed values), their
    # derivatives to about the same relative size.
    np.testing.assert_allclose(got[~failed], clean[~failed], rtol=1e-8)


def test_sensitivity_refuses_another_problems_solution(problem, continuation):
    """`sensitivity(bvp, sol)` with `sol` from a BVP of the same sizes but another
    end point returned the other root's derivative: now a ValueError."""
    bvp, _ = problem
    other = tdstar.BVP(bvp.hamiltonian, 0.0, 1.0, bvp.start,
                       tdstar.Fixed(q=[1.0, 0.5, 0.0], y=[0.0, 0.0]))
    with pytest.raises(ValueError, match="does not solve `bvp`"):
        tdstar.sensitivity(other, continuation)


# ---------------------------------------------------------------------------------
# Sharding over devices.
# ---------------------------------------------------------------------------------

SHARDED_SCRIPT = textwrap.dedent("""
    import json, os, sys
    # The suite's compile settings (tests/conftest.py), and four host devices.
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4")
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    import tdstar
    sys.path.insert(0, {tests!r})
    from helpers import obstacle_problem
    data = np.load({inputs!r})
    bvp = obstacle_problem()
    guess = jnp.asarray(data["guess"])
    out = {{"devices": len(jax.devices())}}
    arrays = {{}}

    def run(mode, kappas, devices=None):
        mode = tdstar.Independent(vmap=mode == "vmap", devices=devices)
        return tdstar.sweep(bvp, {{"kappa": jnp.asarray(kappas)}}, guess=guess,
                            mode=mode)

    # map: 12 points, 3 per device. vmap: 3 points padded to 4, one per device (with
    # more lanes per device, 4 host devices on 2 cores were seen to deadlock XLA:CPU).
    # The single-device reference: map on one device (`devices=`), whose first three
    # points serve the vmapped sweep too.
    single = run("map", data["kappas"], jax.devices()[:1])
    out["single_devices"] = len(single.cost.sharding.device_set)
    for name in ("zs", "cost", "converged", "iterations"):
        arrays[f"single_{{name}}"] = np.asarray(getattr(single, name))
    for mode, kappas in (("map", data["kappas"]), ("vmap", data["kappas"][:3])):
        sharded = run(mode, kappas)
        out[mode] = dict(
            devices=len(sharded.cost.sharding.device_set),
            spec=str(getattr(sharded.zs.sharding, "spec", "")),
            shape=list(sharded.zs.shape),
        )
        for name in ("zs", "cost", "converged", "iterations"):
            arrays[f"{{mode}}_sharded_{{name}}"] = np.asarray(getattr(sharded, name))
    np.savez({outputs!r}, **arrays)
    out["max_difference"] = {{
        m: float(np.max(np.abs(z - arrays["single_zs"][:len(z)])))
        for m, z in ((m, arrays[m + "_sharded_zs"]) for m in ("map", "vmap"))}}
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def sharded_run(problem, tmp_path_factory):
    """Start the 4-device subprocess early, so that it compiles on the other core
    while the tests below run; `test_sharded_sweep_equals_single_device` collects it."""
    _, start = problem
    folder = tmp_path_factory.mktemp("sharded")
    inputs, outputs = folder / "in.npz", folder / "out.npz"
    np.savez(inputs, kappas=KAPPAS, guess=np.asarray(start.zs))
    script = SHARDED_SCRIPT.format(tests=TESTS, inputs=str(inputs),
                                   outputs=str(outputs))
    env = dict(os.environ)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=env)
    yield process, outputs
    if process.poll() is None:
        process.kill()
        process.communicate()


def test_sharded_sweep_equals_single_device(sharded_run):
    process, outputs = sharded_run
    stdout, stderr = process.communicate(timeout=600)
    assert process.returncode == 0, stderr[-3000:]
    info = json.loads(stdout.strip().splitlines()[-1])
    print(info)
    data = np.load(outputs)
    assert info["devices"] == 4 and info["single_devices"] == 1
    for mode, batch in (("map", 12), ("vmap", 3)):
        # The output lives on the four devices, split along the batch axis, and the
        # padding (vmap: 3 points on 4 devices) is dropped.
        assert info[mode]["shape"] == [batch, 9, 10]
        if mode == "map":
            assert info[mode]["devices"] == 4 and "batch" in info[mode]["spec"]
        assert np.all(data[f"{mode}_sharded_converged"])
        # The same iterations point by point as the single-device map; the same
        # values to round-off (measured <= 1.1e-14 on |z| <= 25, not always bit for
        # bit: XLA compiles the per-device program of `shard_map` separately and
        # fuses it differently, and vmap is another program).
        for name in ("converged", "iterations"):
            np.testing.assert_array_equal(data[f"{mode}_sharded_{name}"],
                                          data[f"single_{name}"][:batch])
        for name in ("zs", "cost"):
            np.testing.assert_allclose(data[f"{mode}_sharded_{name}"],
                                       data[f"single_{name}"][:batch], rtol=0,
                                       atol=1e-13)


# ---------------------------------------------------------------------------------
# Argument errors.
# ---------------------------------------------------------------------------------


def test_bad_arguments(problem, monkeypatch):
    bvp, start = problem
    args = kappa_args(KAPPAS)
    with pytest.raises(ValueError, match="`mode`"):
        tdstar.sweep(bvp, args, mode="pmap")
    with pytest.raises(ValueError, match="share their leading axis"):
        tdstar.sweep(bvp, {"kappa": jnp.ones(3), "other": jnp.ones(4)})
    with pytest.raises(ValueError, match=r"`args\['kappa'\]` is swept"):
        tdstar.sweep(bvp, {"kappa": 0.5})
    with pytest.raises(ValueError, match="nothing to sweep"):
        tdstar.sweep(bvp, {"kappa": 0.5}, in_axes=None)
    with pytest.raises(ValueError, match="`in_axes` leaves"):
        tdstar.sweep(bvp, args, in_axes={"kappa": 1})
    with pytest.raises(ValueError, match="a batch of guesses"):
        tdstar.sweep(bvp, args, guess=np.zeros((12, 9, 10)))
    with pytest.raises(ValueError, match="holds 2 guesses"):
        tdstar.sweep(bvp, args, guess=np.zeros((2, 9, 10)), mode="map")
    with pytest.raises(ValueError, match="'tangent'"):
        tdstar.sweep(bvp, args, mode=tdstar.Continuation(predictor="tangent"),
                     root_finder=optx.Newton(rtol=1e-8, atol=1e-8))
    with pytest.raises(ValueError, match="`root_finder` Newton"):
        # Checked before anything is traced: two devices named, one available.
        devices = jax.devices() * 2
        tdstar.sweep(bvp, args, mode=tdstar.Independent(devices=devices),
                     root_finder=optx.Newton(rtol=1e-8, atol=1e-8))
    with pytest.raises(ValueError, match="`progress_meter`"):
        jax.jit(lambda k: tdstar.sweep(
            bvp, {"kappa": k}, progress_meter=tdstar.TextProgressMeter()).cost)(
            jnp.asarray(KAPPAS)
        )
    with pytest.raises(ValueError, match="`progress_meter` must be"):
        tdstar.sweep(bvp, args, progress_meter=True)
    # Under `jax.distributed` a process holds only its own devices' shards, and the
    # progress meter would read them all (faked here: one process cannot start two).
    with monkeypatch.context() as patch:
        patch.setattr(jax, "process_count", lambda: 2)
        with pytest.raises(ValueError, match="2 processes"):
            tdstar.sweep(bvp, args, mode="map",
                         progress_meter=tdstar.TextProgressMeter())
    with pytest.raises(ValueError, match="refresh"):
        tdstar.ContinuationNewton(refresh=0.9, max_contraction=0.5)
    with pytest.raises(ValueError, match="`sol`"):
        tdstar.sensitivity(bvp, "not a solution")
    del start



def test_continuation_newton_is_an_optimistix_root_finder():
    # On its own, through `optimistix.root_find` (no carried Jacobian: it computes one
    # at the guess): the same root as optimistix's Newton, the regular root x = (1, 2)
    # of x0^2 + x1^2 = 5, x0 x1 = 2 near (1.2, 1.7).
    def fn(x, args):
        return jnp.stack([x[0] ** 2 + x[1] ** 2 - 5.0, x[0] * x[1] - 2.0])

    x0 = jnp.asarray([1.2, 1.7])
    ours = optx.root_find(fn, tdstar.ContinuationNewton(), x0, throw=False)
    ref = optx.root_find(fn, optx.Newton(rtol=1e-12, atol=1e-12), x0)
    assert ours.result == optx.RESULTS.successful
    np.testing.assert_allclose(ours.value, [1.0, 2.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours.value, ref.value, rtol=0, atol=1e-12)
    # The factorisation it ends with is the Jacobian's at the iterate where it was
    # last refreshed: the documented rule (a fresh Jacobian at the guess, then chord
    # steps, refreshed at the current iterate when the scaled max-norm correction
    # shrinks by less than `refresh` = 0.1; accepted once it is <= 1), run here in
    # numpy, refreshes last at (0.997625, 2.002375), near the root.
    def jac(x):
        return np.array([[2 * x[0], 2 * x[1]], [x[1], x[0]]])

    def scaled(du, x):
        return np.max(np.abs(du / (1e-12 + 1e-12 * np.abs(x))))

    x, J, previous, k = np.array([1.2, 1.7]), None, np.inf, 0
    while True:
        R = np.asarray(fn(x, None))
        du = R if J is None else np.linalg.solve(J, R)
        norm = scaled(du, x)
        small = J is not None and norm <= 1
        refresh = not small and (J is None or (k >= 1 and norm > 0.1 * previous))
        if refresh:
            J = jac(x)
            du = np.linalg.solve(J, R)
            norm = scaled(du, x)
        if small or (refresh and norm <= 1):
            break
        x, previous, k = x - du, norm, k + 1
    lu, piv = np.asarray(ours.state.lu), np.asarray(ours.state.piv)
    rows = np.arange(2)
    for i, j in enumerate(piv):  # LAPACK's row swaps, in order
        rows[[i, j]] = rows[[j, i]]
    PLU = np.empty((2, 2))
    PLU[rows] = (np.tril(lu, -1) + np.eye(2)) @ np.triu(lu)
    np.testing.assert_allclose(PLU, J, rtol=0, atol=1e-14)

def test_mode_objects_validate_themselves():
    with pytest.raises(ValueError, match="`predictor`"):
        tdstar.Continuation(predictor="cubic spline")
    with pytest.raises(ValueError, match="`max_halvings`"):
        tdstar.Continuation(max_halvings=-1)
    with pytest.raises(ValueError, match="`max_halvings`"):
        tdstar.Continuation(max_halvings=2.5)
    with pytest.raises(ValueError, match="`vmap`"):
        tdstar.Independent(vmap="yes")
    with pytest.raises(ValueError, match="`devices` is empty"):
        tdstar.Independent(devices=[])
    with pytest.raises(ValueError, match="`devices` must hold"):
        tdstar.Independent(devices=["cpu:0"])
    # Lists of devices are kept as tuples (a mode object is immutable).
    assert tdstar.Independent(devices=jax.devices()).devices == tuple(jax.devices())


def test_tqdm_meter_without_tqdm(problem, monkeypatch):
    # Refused before anything is compiled (a `None` module makes the import fail).
    bvp, start = problem
    monkeypatch.setitem(sys.modules, "tqdm", None)
    monkeypatch.setitem(sys.modules, "tqdm.auto", None)
    with pytest.raises(ValueError, match="needs tqdm"):
        tdstar.sweep(bvp, kappa_args(KAPPAS), guess=start,
                     progress_meter=tdstar.TqdmProgressMeter())
