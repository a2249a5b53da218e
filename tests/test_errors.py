"""No silent wrong answers (issue 9): every bad input is refused early with a message
naming it, every failure reports its first cause, and a solve compiles once per
configuration.

Compiled configurations are shared through module-scoped fixtures: the double
integrator on 2 segments (GL3, 8 steps) and the sleigh on 2 segments.
"""

import os
import subprocess
import sys
import textwrap

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import optimistix as optx
import pytest
import scipy_references
from helpers import CountingH, sleigh_closed_form_bvp

import tdstar
from tdstar._core.checks import traced_args
from tdstar._integrators.integrate import check_integrator


# The double integrator with a control weight: H = pq v + kappa py^2 / 2, so that
# u = v' = kappa py and the running cost is L = u^2 / (2 kappa). Rest at 0 to rest
# at 1 in unit time: u = 6 - 12 t (x = 3 t^2 - 2 t^3), cost int (6 - 12 t)^2 / (2
# kappa) = 6 / kappa, py = u / kappa (py(0) = 6 / kappa) and pq = -py' = 12 / kappa.
# Counts its calls from Python: only tracing calls it (compiled programs do not).
WEIGHTED_H = CountingH(
    lambda q, y, pq, py, args: jnp.sum(pq * y) + args["kappa"] * jnp.sum(py**2) / 2
)
WEIGHTED = tdstar.Hamiltonian(WEIGHTED_H, nq=1, ny=1)
SEGMENTS = 2


def rest_to_rest(t0=0.0, t1=1.0):
    return tdstar.BVP(WEIGHTED, t0, t1, tdstar.Fixed(q=[0.0], y=[0.0]),
                      tdstar.Fixed(q=[1.0], y=[0.0]))


def closed_form_path(t):
    return jnp.array([3 * t**2 - 2 * t**3]), jnp.array([6 * t - 6 * t**2])


@pytest.fixture(scope="module")
def weighted():
    bvp = rest_to_rest()
    sol = tdstar.solve(bvp, {"kappa": 1.0}, segments=SEGMENTS)
    return bvp, sol


SLEIGH_H = CountingH(tdstar.chaplygin_sleigh().H)
SLEIGH = tdstar.Hamiltonian(SLEIGH_H, nq=3, ny=2)


# optimistix's Newton, tdstar's default before it was globalised (issue 32).
NEWTON = optx.Newton(rtol=1e-8, atol=1e-8)


def sleigh_rest_to_rest():
    return tdstar.BVP(SLEIGH, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                      tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))


def test_double_integrator_closed_form(weighted):
    _, sol = weighted
    assert bool(sol.converged)
    np.testing.assert_allclose(sol.cost, 6.0, rtol=0, atol=1e-10)
    np.testing.assert_allclose(sol.zs[0, 2:], [12.0, 6.0], rtol=0, atol=1e-10)


# ---------------------------------------------------------------------------------
# Item 1: the number of boundary conditions, with `bc`.
# ---------------------------------------------------------------------------------


def test_bc_count_is_checked_at_trace_time():
    # The case: the sleigh with its start fixed (5 conditions) and a `bc`
    # giving 4: before, a least-squares step "converged" to cost 6.65 (the optimum is
    # 14.548608, tests/scipy_references.py).
    bvp = tdstar.BVP(
        SLEIGH, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]), None,
        bc=lambda z0, z1, args: z1[:4] - jnp.array([1.0, 1.0, 0.0, 0.0]),
    )
    with pytest.raises(ValueError, match=r"give 9 conditions \(start 5, end 0, bc 4\) "
                                         r"but 2 \(nq \+ ny\) = 10 are needed"):
        tdstar.solve(bvp, segments=SEGMENTS)
    too_many = tdstar.BVP(WEIGHTED, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0]),
                          tdstar.Fixed(q=[1.0], y=[0.0]),
                          bc=lambda z0, z1, args: z1[0] - 1.0)
    with pytest.raises(ValueError, match=r"\(start 2, end 2, bc 1\)"):
        tdstar.solve(too_many, {"kappa": 1.0}, segments=SEGMENTS)


# ---------------------------------------------------------------------------------
# Item 2: a bare diffrax solver means Adaptive(solver).
# ---------------------------------------------------------------------------------


def test_bare_diffrax_solver_means_adaptive():
    adaptive = tdstar.Adaptive(dfx.Tsit5())
    assert check_integrator(dfx.Tsit5(), None, 8) == (adaptive, None)
    assert check_integrator(tdstar.Adaptive(dfx.Tsit5()), 8, 8)[1] == 8
    assert check_integrator(tdstar.GaussLegendre(3), None, 8)[1] == 8


@pytest.fixture(scope="module")
def sleigh_closed_form():
    # The closed form of section 3.2, shared with test_shooting.py.
    return sleigh_closed_form_bvp()


def test_bare_solver_solve_equals_adaptive_and_adapts(sleigh_closed_form):
    bvp, costates = sleigh_closed_form
    bare = tdstar.solve(bvp, segments=SEGMENTS, integrator=dfx.Tsit5())
    adaptive = tdstar.solve(bvp, segments=SEGMENTS,
                            integrator=tdstar.Adaptive(dfx.Tsit5()))
    assert bool(bare.converged)
    # Bit for bit the adaptive solve (the same compiled program). Any other
    # configuration gives other digits: 8 constant Tsit5 steps per segment, for one,
    # were measured 2.7e-9 apart in the node states (an error of 3.8e-9 against the
    # closed form, where adaptive has 1.5e-9).
    assert float(bare.cost) == float(adaptive.cost)
    np.testing.assert_array_equal(np.asarray(bare.zs), np.asarray(adaptive.zs))
    np.testing.assert_allclose(bare.zs[0, 5:], costates, rtol=0, atol=3e-9)


# ---------------------------------------------------------------------------------
# Item 3: times and boundary values.
# ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "t0, t1, match",
    [
        (1.0, 0.0, r"must run forward: `t1 > t0`; got t0=1.0, t1=0.0"),
        (0.0, 0.0, r"`t1 > t0`; got t0=0.0, t1=0.0"),
        (np.zeros(2), 1.0, r"`t0` must be a scalar; got shape \(2,\)"),
        (0.0, np.nan, r"`t1` must be finite"),
        (-np.inf, 1.0, r"`t0` must be finite"),
    ],
)
def test_bad_times_are_refused_at_construction(t0, t1, match):
    with pytest.raises(ValueError, match=match):
        rest_to_rest(t0, t1)


def test_nonfinite_boundary_values_are_refused():
    with pytest.raises(ValueError, match=r"`q` must be finite"):
        tdstar.Fixed(q=[np.nan], y=[0.0])
    with pytest.raises(ValueError, match=r"`y` must be finite"):
        tdstar.Fixed(q=[0.0], y=[np.inf])


def test_traced_interval_inside_jit(weighted):
    # A BVP built inside a user's jit (traced times, kappa and guess): a valid
    # interval solves as outside; t1 < t0 gets its own result code.
    @jax.jit
    def run(t1, kappa, speed):
        bvp = rest_to_rest(0.0, t1)
        guess = lambda t: (t / t1 * jnp.ones(1), speed * jnp.ones(1))  # noqa: E731
        sol = tdstar.solve(bvp, {"kappa": kappa}, guess=guess, segments=SEGMENTS,
                           throw=False)
        return sol.cost, sol.result

    cost, result = run(1.0, 2.0, 1.0)
    assert result == tdstar.RESULTS.successful
    np.testing.assert_allclose(cost, 3.0, rtol=0, atol=1e-10)
    _, result = run(-1.0, 2.0, 1.0)
    assert result == tdstar.RESULTS.invalid_interval


# ---------------------------------------------------------------------------------
# Item 4 (and the tampered file of item 7): save and load.
# ---------------------------------------------------------------------------------


NESTED_ARGS = {
    "kappa": np.asarray(1.0),
    "weights": [np.arange(3.0), np.array([[1, 2], [3, 4]], dtype=np.int32)],
    "pair": (None, {"inner": np.array([True, False])}),
    "empty": {},
}


def test_nested_args_save_and_load_exactly(weighted, tmp_path):
    _, sol = weighted
    sol = eqx.tree_at(lambda s: s.args, sol, NESTED_ARGS)
    sol.save(tmp_path / "nested.npz")
    loaded = tdstar.load(tmp_path / "nested.npz", WEIGHTED)
    assert jtu.tree_structure(loaded.args) == jtu.tree_structure(NESTED_ARGS)
    for a, b in zip(jtu.tree_leaves(loaded.args), jtu.tree_leaves(NESTED_ARGS)):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a), b)
    assert list(loaded.args) == list(sol.args)  # key order too
    assert loaded.result == sol.result
    assert np.array_equal(np.asarray(loaded.zs), np.asarray(sol.zs))


@pytest.mark.parametrize(
    "args, match",
    [
        ({"kappa": 1.0, "name": "sleigh"}, r"`args\['name'\]` is str"),
        ({"f": [np.zeros(2), jnp.sin]}, r"`args\['f'\]\[1\]` is"),
        ({"obj": object()}, r"`args\['obj'\]` is object"),
        ({1: np.zeros(2)}, r"dicts with string keys; `args` has the key 1"),
    ],
)
def test_unsaveable_args_are_refused_at_save(weighted, tmp_path, args, match):
    _, sol = weighted
    sol = eqx.tree_at(lambda s: s.args, sol, args)
    with pytest.raises(ValueError, match=match):
        sol.save(tmp_path / "bad.npz")
    assert not (tmp_path / "bad.npz").exists()


def test_save_and_load_without_extension(weighted, tmp_path):
    _, sol = weighted
    sol.save(tmp_path / "name")
    assert (tmp_path / "name.npz").exists()
    loaded = tdstar.load(tmp_path / "name")
    assert np.array_equal(np.asarray(loaded.zs), np.asarray(sol.zs))
    assert np.array_equal(np.asarray(loaded.args["kappa"]), np.asarray(1.0))


def test_foreign_files_are_not_tdstar_solutions(tmp_path):
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a tdstar solution file"):
        tdstar.load(tmp_path / "other.npz")
    np.save(tmp_path / "array.npy", np.zeros(3))
    with pytest.raises(ValueError, match=r"not a tdstar solution file.*\.npy"):
        tdstar.load(tmp_path / "array.npy")


@pytest.mark.parametrize("code", [len(tdstar.RESULTS), -1, 2.5])
def test_tampered_result_code_is_refused(weighted, tmp_path, code):
    _, sol = weighted
    sol.save(tmp_path / "sol.npz")
    with np.load(tmp_path / "sol.npz") as data:
        arrays = dict(data)
    arrays["result"] = np.asarray(code)
    np.savez(tmp_path / "tampered.npz", **arrays)
    with pytest.raises(ValueError, match="not one of `tdstar.RESULTS`"):
        tdstar.load(tmp_path / "tampered.npz")


# ---------------------------------------------------------------------------------
# Item 5: the first cause wins.
# ---------------------------------------------------------------------------------


def test_adaptive_max_steps_is_reported_as_such(weighted):
    bvp, _ = weighted
    sol = tdstar.solve(bvp, {"kappa": 1.0}, segments=SEGMENTS, throw=False,
                       integrator=tdstar.Adaptive(dfx.Tsit5(), max_steps=1))
    assert sol.result == tdstar.RESULTS.max_steps_reached
    with pytest.raises(tdstar.ShootingError, match="maximum number of solver steps"):
        tdstar.solve(bvp, {"kappa": 1.0}, segments=SEGMENTS,
                     integrator=tdstar.Adaptive(dfx.Tsit5(), max_steps=1))


def sleigh_path(t):
    # Straight along the diagonal with heading pi/4 and forward speed sqrt 2 (m = 1):
    # velocities consistent with the path and the constraint (the ends' heading 0 is
    # the problem's to impose, not the guess's).
    return jnp.array([t, t, jnp.pi / 4]), jnp.array([0.0, jnp.sqrt(2.0)])


def test_stage_solve_failure_is_reported_as_such():
    # One GL3 step per segment with a single Newton iteration: the stage equations
    # cannot reach round-off.
    sol = tdstar.solve(sleigh_rest_to_rest(), segments=SEGMENTS, steps=1,
                       integrator=tdstar.GaussLegendre(3, max_newton=1),
                       guess=sleigh_path, throw=False)
    assert sol.result == tdstar.RESULTS.stage_solve_failed


@pytest.fixture(scope="module")
def sleigh_from_rest():
    # The default 8 segments: on 2, GL3 with 8 steps per segment is too coarse for
    # the sleigh's b = 0.1 from the guess below. Plain Newton: the default root
    # finder, globalised, converges from rest (tests/test_globalised.py).
    return tdstar.solve(sleigh_rest_to_rest(), throw=False, root_finder=NEWTON)


@pytest.mark.user_xla
def test_at_rest_guess_gives_singular_jacobian(sleigh_from_rest):
    # From rest with zero costates the sleigh's shooting Jacobian is singular: the
    # nonholonomic constraint leaves the lateral direction unreachable to first order.
    sol = sleigh_from_rest
    assert sol.result == tdstar.RESULTS.singular_jacobian
    assert "velocities consistent with the path" in tdstar.RESULTS[sol.result]
    # The residual and nodes reported are those where the linear solve failed: the
    # first iterate, the straight-line guess at rest with zero costates, along which
    # the flow stays put (every right-hand side vanishes), so each of the 8 segments
    # ends 1/8 short in x and y of the next node (the end's conditions likewise).
    np.testing.assert_allclose(float(sol.residual), 0.125, rtol=0, atol=1e-15)
    nodes = np.linspace(0.0, 1.0, 9)[:8, None]
    np.testing.assert_allclose(np.asarray(sol.zs[:8, :2]), np.hstack([nodes, nodes]),
                               rtol=0, atol=1e-15)
    with pytest.raises(tdstar.ShootingError, match="shooting Jacobian is singular"):
        tdstar.solve(sleigh_rest_to_rest(), root_finder=NEWTON)


@pytest.mark.user_xla
def test_guess_with_velocities_follows_the_advice(sleigh_from_rest):
    # The same compiled solve (the guess is an array by the time it is compiled).
    calls = SLEIGH_H.calls
    sol = tdstar.solve(sleigh_rest_to_rest(), guess=sleigh_path, throw=False,
                       root_finder=NEWTON)
    assert SLEIGH_H.calls == calls
    assert bool(sol.converged), tdstar.RESULTS[sol.result]
    # The optimum against scipy's solve_bvp on the hand-written equations from the
    # same diagonal path (tests/scipy_references.py: cost 14.548607921975, error about
    # 1e-12). GL3 on 8 x 8 steps is off by its discretisation error: 1.0e-11 relative
    # in the cost and 4.5e-10 in the initial costates (8 x 16 steps: 8e-13 and 1e-11;
    # the 8-step cost error is 64/63 of the difference of the pair, order 6).
    # Tolerances: about 5x those.
    cost, p0 = scipy_references.sleigh()
    np.testing.assert_allclose(float(sol.cost), cost, rtol=5e-11)
    np.testing.assert_allclose(np.asarray(sol.zs[0, 5:]), p0, rtol=0, atol=2e-9)


# ---------------------------------------------------------------------------------
# Items 6, 7 and 9: dtypes, bad arguments, the x64 flag.
# ---------------------------------------------------------------------------------


def test_float32_state_is_refused():
    z0 = jnp.zeros(10)
    with pytest.raises(ValueError, match=r"`z0` has dtype float32"):
        tdstar.flow(SLEIGH, z0.astype(jnp.float32), 0.0, 1.0, steps=2)


def test_negative_max_steps_is_refused(weighted):
    bvp, _ = weighted
    with pytest.raises(ValueError, match=r"`max_steps` must be a positive int; got -1"):
        tdstar.solve(bvp, {"kappa": 1.0}, max_steps=-1)


def test_guess_solution_of_another_system_is_refused(weighted):
    _, sol = weighted
    with pytest.raises(ValueError, match=r"states have size 2 \(nq \+ ny\) = 10 .*"
                                         r"solved for another system"):
        tdstar.solve(sleigh_rest_to_rest(), guess=sol)


def test_batched_guess_solution_is_refused_by_solve(weighted):
    bvp, sol = weighted
    batch = jtu.tree_map(lambda x: jnp.stack([x, x]) if eqx.is_array(x) else x, sol)
    with pytest.raises(ValueError, match=r"a batch of Solutions .* takes one"):
        tdstar.solve(bvp, {"kappa": 1.0}, guess=batch, segments=SEGMENTS)


def test_bc_must_be_callable():
    with pytest.raises(ValueError, match=r"`bc` must be a function .* got int"):
        tdstar.BVP(WEIGHTED, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0]), None, bc=3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(q=[0.0, 1.0], free_q=[1.7]), r"`free_q` must hold integer indices"),
        (dict(q=[0.0, 1.0], free_q=[True]), r"`free_q` must hold integer indices"),
        (dict(q=[0.0, 1.0], free_q=[2]), r"`free_q` has index 2, outside 0..1"),
        (dict(q=[0.0, 1.0], free_q=[-1]), r"`free_q` has index -1"),
        (dict(y=[0.0], free_y=[0, 0]), r"`free_y` repeats an index"),
    ],
)
def test_bad_free_indices_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tdstar.Fixed(**kwargs)


def test_free_index_out_of_range_without_values_is_refused_by_bvp():
    with pytest.raises(ValueError, match=r"`end.free_q` has index 1, outside 0..0"):
        tdstar.BVP(WEIGHTED, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0]),
                   tdstar.Fixed(y=[0.0], free_q=[1]))


def test_python_ints_in_args_are_traced():
    args = traced_args({"kappa": 1, "on": True, "nested": [2]})
    for leaf in jtu.tree_leaves(args):
        assert isinstance(leaf, np.ndarray) and leaf.dtype == np.float64


def test_x64_off_is_refused_and_not_switched_on():
    script = textwrap.dedent(
        """
        import jax
        import tdstar
        assert not jax.config.read("jax_enable_x64"), "tdstar switched x64 on"
        try:
            tdstar.chaplygin_sleigh()
        except ValueError as e:
            print(e)
        else:
            print("no error")
        """
    )
    env = dict(os.environ, JAX_ENABLE_X64="0", JAX_PLATFORMS="cpu")
    src = os.path.join(os.path.dirname(__file__), "..", "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "needs float64" in out.stdout
    assert 'jax.config.update("jax_enable_x64", True)' in out.stdout


# ---------------------------------------------------------------------------------
# Item 8: one compilation per configuration.
# ---------------------------------------------------------------------------------


def test_new_lambdas_and_python_ints_do_not_recompile(weighted):
    bvp, _ = weighted
    sizes = []
    for kappa in (1, 2, 3):
        # A new lambda each time (and a Python int kappa), as a user writes them.
        guess = lambda t, k=kappa: (jnp.array([t]), jnp.ones(1) + 0 * k)  # noqa: E731
        sol = tdstar.solve(bvp, {"kappa": kappa}, guess=guess, segments=SEGMENTS)
        np.testing.assert_allclose(sol.cost, 6.0 / kappa, rtol=0, atol=1e-10)
        sizes.append(WEIGHTED_H.calls)
    # The fixture compiled this configuration already (float kappa, default guess):
    # neither the guesses nor the ints added a compilation.
    assert sizes[0] == sizes[1] == sizes[2]
    # And Solutions and arrays as guesses reuse it too.
    tdstar.solve(bvp, {"kappa": 2}, guess=sol, segments=SEGMENTS)
    tdstar.solve(bvp, {"kappa": 2}, guess=np.asarray(sol.zs), segments=SEGMENTS)
    assert WEIGHTED_H.calls == sizes[0]
    # The counter does count: a new static setting traces (and compiles) once more.
    tdstar.solve(bvp, {"kappa": 2}, guess=sol, segments=SEGMENTS, max_steps=63)
    assert WEIGHTED_H.calls > sizes[0]


def test_kernel_order_is_per_program_and_only_at_the_top_level(monkeypatch):
    """`_tracing.scheduled_jit` (XLA:CPU's sequential kernel order, for `direct`'s
    midpoint program): the option only where JAX takes it, a top-level
    program on the CPU, on a machine of at most two usable cores unless
    TDSTAR_CPU_SCHEDULE says otherwise, and never over a scheduler the user named in
    XLA_FLAGS; under a transformation the plain program, with the same numbers."""
    from tdstar._core import tracing as _tracing

    def options(cores=None, schedule=None, one_thread=False):
        with monkeypatch.context() as m:
            if cores is not None:
                m.setattr(_tracing, "_usable_cores", lambda: cores)
            if schedule is None:
                m.delenv(_tracing.SCHEDULE_VARIABLE, raising=False)
            else:
                m.setenv(_tracing.SCHEDULE_VARIABLE, schedule)
            _tracing.cpu_compiler_options.cache_clear()
            try:
                return _tracing.cpu_compiler_options(one_thread)
            finally:
                _tracing.cpu_compiler_options.cache_clear()

    assert options(cores=2) == _tracing.SEQUENTIAL  # this jax, a CPU
    assert options(cores=1) == _tracing.SEQUENTIAL
    assert options(cores=16) == {}  # XLA's own order where more cores are free
    assert options(cores=16, schedule="sequential") == _tracing.SEQUENTIAL
    assert options(cores=2, schedule="default") == {}
    with pytest.raises(ValueError, match="TDSTAR_CPU_SCHEDULE must be one of"):
        options(schedule="fast")
    # `tdstar.direct`'s midpoint program: Eigen's own threads off as well.
    assert options(cores=2, one_thread=True) == {**_tracing.SEQUENTIAL,
                                                 **_tracing.ONE_THREAD}

    def make():
        @_tracing.scheduled_jit(lambda x, use: use)
        def f(x, use):
            return jnp.sin(x) * jnp.cos(x) + x**2
        return f

    x = jnp.linspace(0.0, 1.0, 7)
    f = make()
    top = f(x, True)
    np.testing.assert_array_equal(f(x, False), top)  # the plain program
    # Which program gets the options: an option XLA refuses shows it.
    monkeypatch.setattr(_tracing, "cpu_compiler_options",
                        lambda one_thread=False: {
                            "xla_cpu_scheduler_type": "NOT_A_SCHEDULER"})
    f = make()
    with pytest.raises(jax.errors.JaxRuntimeError, match="xla_cpu_scheduler_type"):
        f(x, True)
    np.testing.assert_array_equal(f(x, False), top)  # `applies` says no
    # Under jit, grad and vmap (JAX refuses options there): the plain program.
    np.testing.assert_array_equal(jax.jit(lambda x: f(x, True))(x), top)
    jax.grad(lambda x: jnp.sum(f(x, True)))(x)
    np.testing.assert_array_equal(jax.vmap(lambda x: f(x, True))(x), top)
    # Under vmap with constant arguments the call is a program of its own, which
    # JAX compiles at the top level: the refused option shows that it is given.
    with pytest.raises(jax.errors.JaxRuntimeError, match="xla_cpu_scheduler_type"):
        jax.vmap(lambda y: f(x, True) * y)(x)
    monkeypatch.undo()
    # A scheduler in the user's XLA_FLAGS wins: no option of tdstar's.
    monkeypatch.setenv("XLA_FLAGS",
                       "--xla_cpu_enable_concurrency_optimized_scheduler=true")
    _tracing.cpu_compiler_options.cache_clear()
    try:
        assert _tracing.cpu_compiler_options() == {}
    finally:
        monkeypatch.undo()
        _tracing.cpu_compiler_options.cache_clear()


def _unit_frame(q, args):
    # The sleigh's frame with m = J = 1.
    th = q[2]
    z = jnp.zeros_like(th)
    return jnp.stack([jnp.stack([z, z, 1.0 + z]),
                      jnp.stack([jnp.cos(th), jnp.sin(th), z])], axis=1)


@pytest.mark.parametrize("metric, check", [
    (lambda q, a: jnp.array([[1.0, 0.5, 0], [0.0, 1, 0], [0, 0, 1]]), "symmetry"),
    (lambda q, a: jnp.diag(jnp.array([1.0, -1.0, 1.0])), "positive-definiteness"),
    (lambda q, a: jnp.zeros((3, 3)), "positive-definiteness"),
    (lambda q, a: jnp.diag(jnp.array([1.0, 1.0, 0.0])), "positive-definiteness"),
], ids=["asymmetric", "indefinite", "zero", "singular"])
def test_invalid_metrics_are_refused(metric, check):
    """A metric that is not symmetric (it converged, to the Hamiltonian of one
    triangle of G^D: cost 140.07), indefinite (a stage-solve failure), zero or
    singular (a TypeError from inside, with a path guess): refused by solve and
    direct at the boundary configuration, naming the check."""
    system = tdstar.NonholonomicSystem(metric, _unit_frame, nq=3, ny=2)
    problem = tdstar.OptimalControlProblem(
        system, lambda q, y, u, args: 0.5 * jnp.sum(u**2), quadratic=True)
    bvp = tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
    path = lambda t: (jnp.array([t, t, 0.0]), jnp.array([0.0, 1.0]))  # noqa: E731
    with pytest.raises(ValueError, match=f"metric {check} check failed at the "
                                         r"boundary configuration q\(t0\)"):
        tdstar.solve(bvp, guess=path)
    with pytest.raises(ValueError, match=f"metric {check} check failed"):
        tdstar.direct(bvp)


def test_metric_zero_on_D_is_named_at_trace_time():
    """Without the boundary check (the Hamiltonian evaluated on its own), a metric
    whose restricted metric has a pivot that is zero for every q is named, not a
    TypeError from the entry-wise factorisation."""
    singular = lambda q, a: jnp.diag(jnp.array([1.0, 1.0, 0.0]))  # noqa: E731
    system = tdstar.NonholonomicSystem(singular, _unit_frame, nq=3, ny=2)
    problem = tdstar.OptimalControlProblem(
        system, lambda q, y, u, args: 0.5 * jnp.sum(u**2), quadratic=True)
    with pytest.raises(ValueError, match="singular on D"):
        problem.hamiltonian()(jnp.full(10, 0.3), None)


def test_jitted_solve_seeds_itself_like_the_eager_one():
    """`solve(bvp, args)` on a problem-built BVP seeds itself with `tdstar.direct`;
    under `jax.jit` it skipped the seed (the args are traced) and returned
    `singular_jacobian` from the guess at rest. Now the seed is computed in the
    jitted program too: the sleigh's optimum, scipy's 14.548607921975
    (tests/scipy_references.py) to GL3's discretisation error at 8 x 8 steps
    (1.0e-11 relative, the test above)."""
    bvp = tdstar.BVP(tdstar.chaplygin_sleigh_problem(), 0.0, 1.0,
                     tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
    sol = eqx.filter_jit(lambda a: tdstar.solve(bvp, a, throw=False))(
        {"unused": jnp.asarray(1.0)})
    assert bool(sol.converged), tdstar.RESULTS[sol.result]
    cost, _ = scipy_references.sleigh()
    np.testing.assert_allclose(float(sol.cost), cost, rtol=5e-11)


def test_a_nan_start_is_reported_as_such():
    """A NaN initial state read as a failed stage solve with the advice that the
    step was too large; a NaN guess as `nonfinite_state` with a made-up cost
    (1.0000163) from the root finder's last finite point. Both now say that the
    state is non-finite, and the solve's cost is NaN."""
    z0 = jnp.zeros(10).at[0].set(jnp.nan)  # x = NaN: H does not depend on x
    traj = tdstar.integrate(SLEIGH, z0, 0.0, 1.0, steps=4, throw=False)
    assert bool(traj.result == tdstar.RESULTS.nonfinite_state)
    with pytest.raises(tdstar.IntegrationError, match="non-finite"):
        tdstar.flow(SLEIGH, z0, 0.0, 1.0, steps=4)
    guess = np.zeros((9, 10))
    guess[3, 5] = np.nan
    sol = tdstar.solve(sleigh_rest_to_rest(), guess=guess, throw=False)
    assert bool(sol.result == tdstar.RESULTS.nonfinite_state)
    assert np.isnan(float(sol.cost))
