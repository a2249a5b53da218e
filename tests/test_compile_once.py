"""Compile once (issue 31, goal 2): what is only data reuses the compiled programs.

After a first solve, new boundary values (ends, a fixed horizon's times), a BVP
rebuilt from the same problem, the same library problem built again, a weakly typed
parameter and dense output on a new number of times compile nothing, for
`tdstar.solve` (with its default seed, `tdstar.direct`) and `tdstar.direct` alike.
Compilations are counted from JAX's log (`jax.log_compiles`). Values are checked
against the programs compiled for the first call (a new compile would give the same
numbers, so the counts are the test) and, for dense output, against the one vmap over
all times that `Solution.evaluate` was before.
"""

import logging

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tdstar
from tdstar._bvp.solution import BATCH, CHUNK


# NODES: the default seed's, so that `direct` shares its program.
SEGMENTS, STEPS, NODES = 4, 4, 64
ARGS = {"kappa": 0.25}
START = tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0])
END = tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0])


def compilations(caplog, fn):
    """`fn()` and the names of the programs JAX compiled while it ran."""
    caplog.clear()
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        out = fn()
        jax.block_until_ready(jax.tree_util.tree_leaves(eqx.filter(out, eqx.is_array)))
    return out, [r.getMessage().split(" with ")[0] for r in caplog.records
                 if r.getMessage().startswith("Compiling")]


def solve(bvp, args=ARGS, **kwargs):
    # The default seed: `tdstar.direct` on 64 nodes, then shooting.
    return tdstar.solve(bvp, args, segments=SEGMENTS, steps=STEPS, **kwargs)


def direct(bvp, args=ARGS):
    return tdstar.direct(bvp, args, nodes=NODES)


@pytest.fixture(scope="module")
def first():
    """The first solves, which compile: the solve seeded by direct, and direct."""
    problem = tdstar.chaplygin_obstacle_problem()
    bvp = tdstar.BVP(problem, 0.0, 1.0, START, END)
    return problem, bvp, solve(bvp), direct(bvp)


@pytest.mark.parametrize("change", ["end", "start", "t1", "t0 and t1"])
def test_new_boundary_values_compile_nothing(first, caplog, change):
    problem, _, _, _ = first
    start, end, t0, t1 = START, END, 0.0, 1.0
    if change == "end":
        end = tdstar.Fixed(q=[1.1, 0.9, 0.1], y=[0.0, 0.0])
    elif change == "start":
        start = tdstar.Fixed(q=[0.1, -0.1, 0.05], y=[0.0, 0.0])
    elif change == "t1":
        t1 = 1.2
    else:
        t0, t1 = 0.5, 1.6
    bvp = tdstar.BVP(problem, t0, t1, start, end)
    sol, compiled = compilations(caplog, lambda: solve(bvp))
    assert compiled == []
    assert bool(sol.converged) and float(sol.residual) < 1e-10
    np.testing.assert_allclose(np.asarray(sol.ts)[[0, -1]], [t0, t1], rtol=0,
                               atol=1e-15)
    np.testing.assert_allclose(np.asarray(sol.zs)[-1, :5], np.r_[end.q, end.y],
                               rtol=0, atol=1e-10)
    seed, compiled = compilations(caplog, lambda: direct(bvp))
    assert compiled == []
    assert bool(seed.converged)
    np.testing.assert_array_equal(np.asarray(seed.zs)[0, :5], np.r_[start.q, start.y])


def test_a_rebuilt_bvp_and_problem_compile_nothing(first, caplog):
    # `tdstar.BVP(problem, ...)` calls `problem.hamiltonian()` each time, and the
    # library builds its problem anew on each call: equal problems, equal programs
    # (the built Hamiltonian's static part compared by identity compiled again).
    problem, _, sol0, seed0 = first
    for p in (problem, tdstar.chaplygin_obstacle_problem()):
        bvp = tdstar.BVP(p, 0.0, 1.0, START, END)
        sol, compiled = compilations(caplog, lambda: solve(bvp))
        assert compiled == []
        np.testing.assert_array_equal(np.asarray(sol.zs), np.asarray(sol0.zs))
        seed, compiled = compilations(caplog, lambda: direct(bvp))
        assert compiled == []
        np.testing.assert_array_equal(np.asarray(seed.zs), np.asarray(seed0.zs))


def test_another_problem_is_another_program():
    # Equal by value only: other parameter values are another problem (its
    # structure is read with them as numbers), and so is another cost.
    a = tdstar.chaplygin_obstacle_problem().hamiltonian()
    b = tdstar.chaplygin_obstacle_problem().hamiltonian()
    c = tdstar.chaplygin_obstacle_problem(m=2.0).hamiltonian()
    d = tdstar.chaplygin_sleigh_problem().hamiltonian()
    static = lambda h: eqx.partition(h, eqx.is_array)[1]  # noqa: E731
    assert static(a) == static(b) and hash(static(a)) == hash(static(b))
    assert static(a) != static(c)
    assert static(a) != static(d)


def test_a_weakly_typed_parameter_compiles_nothing(first, caplog):
    _, bvp, sol0, seed0 = first
    weak = {"kappa": jnp.asarray(0.25)}  # weak_type=True, made outside the count
    weak_t1 = jnp.asarray(1.0)
    sol, compiled = compilations(caplog, lambda: solve(bvp, weak))
    assert compiled == []
    np.testing.assert_array_equal(np.asarray(sol.zs), np.asarray(sol0.zs))
    seed, compiled = compilations(caplog, lambda: direct(bvp, weak))
    assert compiled == []
    np.testing.assert_array_equal(np.asarray(seed.zs), np.asarray(seed0.zs))
    # A weakly typed time too.
    bvp_weak = tdstar.BVP(bvp.problem, 0.0, weak_t1, START, END)
    sol, compiled = compilations(caplog, lambda: solve(bvp_weak, weak))
    assert compiled == []
    np.testing.assert_array_equal(np.asarray(sol.zs), np.asarray(sol0.zs))


def test_weak_args_become_float64():
    # As Python numbers do: a weakly typed int is a Python int's JAX form.
    from tdstar._core.checks import traced_args

    out = traced_args({"a": jnp.asarray(0.5), "b": jnp.asarray(2), "c": 3,
                       "d": jnp.ones(2, dtype=jnp.int32)})
    for k in "abc":
        assert out[k].dtype == np.float64 and not jax.typeof(out[k]).weak_type
    assert float(out["a"]) == 0.5 and float(out["b"]) == 2.0
    assert out["d"].dtype == jnp.int32  # a strong array is left as it is


def _one_vmap(sol, t):
    # `Solution.evaluate` before issue 31: one vmap over all the times.
    ts = sol.ts
    k = jnp.clip(jnp.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)

    def one(k, t):
        z, _, _ = sol.integrator.segment(sol.hamiltonian, sol.zs[k], ts[k], t,
                                         sol.args, sol.steps)
        return z

    return jax.vmap(one)(k, t)


def test_dense_output_compiles_once(first, caplog):
    _, _, sol, _ = first
    sol.evaluate(np.linspace(0.0, 1.0, 7)), sol.controls(0.5)  # the first: compile
    # Each test grid a prefix of one, so that the reference compiles once: the one
    # vmap over all times that `evaluate` was, with the controls at its states.
    grid = np.sort(np.r_[np.linspace(0.0, 1.0, 149), 0.3])

    @jax.jit
    def reference(sol, t):
        z = _one_vmap(sol, t)
        return z, jax.vmap(lambda z_: sol.hamiltonian.optimal_controls(z_, sol.args))(z)

    z_ref, u_ref = (np.asarray(x) for x in reference(sol, grid))
    for n in (0, 1, BATCH + 1, CHUNK - 1, CHUNK, CHUNK + 1, 150):
        t = grid[:n] if n != 1 else grid[0]
        (z, parts, u), compiled = compilations(
            caplog, lambda: (sol.states(t), sol.evaluate(t), sol.controls(t)))
        assert compiled == []
        assert all(isinstance(x, jax.Array) for x in (z, u, *parts))
        assert z.shape == np.shape(t) + (10,) and u.shape == np.shape(t) + (2,)
        # The same values: bit for bit, as measured (to 1e-14 asked: each time is
        # computed alone, but XLA may vectorise a batch of another size otherwise;
        # over 1000 times it did, 1.2e-14 off).
        expected = z_ref[0] if n == 1 else z_ref[:n]
        np.testing.assert_allclose(np.asarray(z), expected, rtol=0, atol=1e-14)
        np.testing.assert_array_equal(np.concatenate(parts, axis=-1), np.asarray(z))
        expected = u_ref[0] if n == 1 else u_ref[:n]
        np.testing.assert_allclose(np.asarray(u), expected, rtol=0, atol=1e-14)


def test_dense_output_under_jit_is_the_same(first):
    # Inside a transformation, one vmap over all the times in the caller's
    # program, as before: the same values as the chunks'.
    _, _, sol, _ = first
    t = np.linspace(0.0, 1.0, CHUNK + 5)
    # The same values to round-off: bit for bit with GL3 (the default before issue
    # 32); with the default Tsit5, whose explicit stages XLA vectorises otherwise
    # in a batch of another size, 6.9e-14 off (of states up to 15), as measured.
    inside = jax.jit(lambda s: (s.states(t), s.evaluate(0.3)))(sol)
    np.testing.assert_allclose(np.asarray(inside[0]), np.asarray(sol.states(t)),
                               rtol=0, atol=1e-13)
    for a, b in zip(inside[1], sol.evaluate(0.3)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-13)
    assert sol.states(np.zeros(0)).shape == (0, 10)
