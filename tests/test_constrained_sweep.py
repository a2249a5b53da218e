"""Sweeps and files of state-constrained problems (issue 35, its last line):
`tdstar.sweep` on a problem with `constraints` (a `tdstar.ConstrainedSweep`,
each point warm-started from the one before by `solve_constrained(..., guess=...)`)
and `ConstrainedSolution.save` / `ConstrainedSolution.load`.

The problem is tests/test_boundary_arcs.py's double integrator `x' = v`, `v' = u`,
cost `int u^2 / 2` on [0, 1] from `x = 0, v = 1` to `x = 0, v = -1` under `x <= l`,
with the closed forms derived there: unconstrained (`l >= 1/4`) `x = t - t^2`, cost 2;
for `1/6 <= l <= 1/4` one touch point at 1/2, cost `(u0^2 + u0 u1 + u1^2) / 6` with
`u0 = 24 l - 8`, `u1 = 4 - 24 l`; for `l <= 1/6` a boundary arc on `[3l, 1 - 3l]`,
cost `4 / (9 l)`. The arcs are polynomials, which GL3 integrates exactly: the costs
come out to round-off (measured below 1e-14 relative), so the tolerances are 1e-12.
Small `nodes`, `segments` and `steps`, shared by every test through one module
fixture, so that each structure's programs compile once.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import double_integrator_system as _double_integrator
from test_compile_once import compilations  # JAX's log of compilations

import tdstar


KW = dict(segments=2, steps=8)  # the sweep's and solve_constrained's


def _wall(q, y, args):
    return args["l"] - q[0]


def touch_cost(l):
    u0, u1 = 24 * l - 8, 4 - 24 * l
    return (u0**2 + u0 * u1 + u1**2) / 6


def closed_form_cost(l):
    # tests/test_boundary_arcs.py's module docstring.
    if l >= 0.25:
        return 2.0
    return touch_cost(l) if l >= 1 / 6 else 4 / (9 * l)


@pytest.fixture(scope="module")
def bvp():
    problem = tdstar.OptimalControlProblem(
        _double_integrator(), lambda q, y, u, args: 0.5 * jnp.sum(u**2),
        quadratic=True, constraints=_wall)
    return tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed([0.0], [1.0]),
                      tdstar.Fixed([0.0], [-1.0]))


TOUCH = np.array([0.24, 0.22, 0.2, 0.18])  # one touch point at 1/2 each


@pytest.fixture(scope="module")
def touch_sweep(bvp):
    """A continuation over the touch points' range: the first point from the seed,
    the others warm."""
    return tdstar.sweep(bvp, {"l": jnp.asarray(TOUCH)}, **KW)


def test_continuation_sweep_agrees_with_independent_solves(bvp, touch_sweep):
    # Before: ValueError ("`tdstar.sweep` does not take a problem with
    # `constraints`").
    s = touch_sweep
    assert isinstance(s, tdstar.ConstrainedSweep) and len(s) == TOUCH.size
    assert np.all(np.asarray(s.converged))
    np.testing.assert_array_equal(np.asarray(s.warm), [False, True, True, True])
    assert not np.any(np.asarray(s.fell_back))
    assert s.structures == (((0,), (), ()),) * TOUCH.size
    np.testing.assert_array_equal(np.asarray(s.costs), np.asarray(s.cost))
    assert np.all(np.asarray(s.results._value) == 0)
    for i, l in enumerate(TOUCH):
        cold = tdstar.solve_constrained(bvp, {"l": float(l)}, nodes=64, **KW)
        assert abs(float(s.cost[i]) - float(cold.cost)) < 1e-9 * float(cold.cost)
        # The closed form, to round-off.
        assert abs(float(s.cost[i]) - touch_cost(l)) < 1e-12 * touch_cost(l)
        assert abs(float(s.touch_times[i][0]) - 0.5) < 1e-11
        assert abs(float(s[i].multipliers[0]) - float(cold.multipliers[0])) < 1e-8
    # The first point is the cold solve itself, bit for bit.
    first = tdstar.solve_constrained(bvp, {"l": float(TOUCH[0])}, nodes=64, **KW)
    assert float(s.cost[0]) == float(first.cost)


def test_independent_mode_is_cold_solve_at_each_point(bvp, touch_sweep):
    s = tdstar.sweep(bvp, {"l": jnp.asarray(TOUCH[:2])}, mode=tdstar.Independent(),
                     **KW)
    assert not np.any(np.asarray(s.warm))
    for i in range(2):
        assert float(s.cost[i]) == float(tdstar.solve_constrained(
            bvp, {"l": float(TOUCH[i])}, nodes=64, **KW).cost)


def test_warm_points_do_not_compile(bvp, touch_sweep, caplog):
    # New values of the same structure: every program (the seed's, the shooting's,
    # the check's) is the fixture's.
    values = jnp.asarray([0.235, 0.215, 0.195, 0.175])
    s, compiled = compilations(caplog, lambda: tdstar.sweep(bvp, {"l": values}, **KW))
    assert compiled == []
    assert np.all(np.asarray(s.converged)) and np.all(np.asarray(s.warm)[1:])
    for i, l in enumerate(np.asarray(values)):
        assert abs(float(s.cost[i]) - touch_cost(l)) < 1e-12 * touch_cost(l)
    # One warm re-solve alone.
    sol, compiled = compilations(caplog, lambda: tdstar.solve_constrained(
        bvp, {"l": 0.19}, guess=touch_sweep[3], **KW))
    assert compiled == []
    assert abs(float(sol.cost) - touch_cost(0.19)) < 1e-12 * touch_cost(0.19)
    assert int(sol.iterations) <= 3  # from the neighbour (measured 2)


def test_sweep_across_changes_of_structure_falls_back(bvp, touch_sweep):
    # Inactive (l = 0.3), a touch point (0.22, 0.2), a boundary arc of order two
    # (0.15, 0.125, 0.1): at 0.22 the warm start without a touch crosses the wall,
    # at 0.15 the touch's shooting fails or crosses; both solved again from the seed.
    values = [0.3, 0.22, 0.2, 0.15, 0.125, 0.1]
    s = tdstar.sweep(bvp, {"l": jnp.asarray(values)}, **KW)
    assert np.all(np.asarray(s.converged))
    np.testing.assert_array_equal(np.asarray(s.fell_back),
                                  [False, True, False, True, False, False])
    np.testing.assert_array_equal(np.asarray(s.warm),
                                  [False, False, True, False, True, True])
    assert s.structures == (((), (), ()), ((0,), (), ()), ((0,), (), ()),
                            ((), (0,), (2,)), ((), (0,), (2,)), ((), (0,), (2,)))
    for i, l in enumerate(values):
        assert abs(float(s.cost[i]) - closed_form_cost(l)) < 1e-12 * closed_form_cost(l)
        if l < 1 / 6:
            assert abs(float(s.entry_times[i][0]) - 3 * l) < 1e-11
            assert abs(float(s.exit_times[i][0]) - (1 - 3 * l)) < 1e-11
            expected = np.array([4 / (9 * l**2), 2 * (1 - 6 * l) / (9 * l**2)])
            assert np.max(np.abs(np.asarray(s[i].entry_multipliers[0]) - expected)) \
                < 1e-9 * expected[0]
        assert float(s[i].violation) < 1e-12


def test_failed_point_and_throw(bvp, touch_sweep, monkeypatch):
    from tdstar._sweeps import constrained_sweep

    solve = constrained_sweep.solve_constrained

    def failing_at_02(bvp, args, **kwargs):
        sol = solve(bvp, args, **kwargs)
        if float(args["l"]) == 0.2:
            return eqx.tree_at(lambda s: (s.converged, s.result), sol,
                               (jnp.asarray(False),
                                tdstar.RESULTS.state_constraint_unsolved))
        return sol

    monkeypatch.setattr(constrained_sweep, "solve_constrained", failing_at_02)
    args = {"l": jnp.asarray(TOUCH)}
    s = tdstar.sweep(bvp, args, **KW)
    np.testing.assert_array_equal(np.asarray(s.converged), [True, True, False, True])
    # Point 2's warm start and its cold solve failed; point 3 starts from point 1.
    np.testing.assert_array_equal(np.asarray(s.fell_back), [False, False, True, False])
    assert bool(s.warm[3])
    assert s[2].result == tdstar.RESULTS.state_constraint_unsolved
    with pytest.raises(tdstar.ShootingError, match="1 of 4 points .* point 2") as e:
        tdstar.sweep(bvp, args, throw=True, **KW)
    assert isinstance(e.value.solution, tdstar.ConstrainedSweep)


def test_failed_seed_does_not_abort_the_sweep(bvp, touch_sweep, monkeypatch):
    # Before: solve_constrained raised ShootingError where its seed failed at the
    # first barrier weight, `throw=False` or not, and a sweep ended there.
    from tdstar._shooting import constrained

    real = constrained.interior_direct

    def failing_at_022(direct, bvp, args, **kwargs):
        seed, weights = real(direct, bvp, args, **kwargs)
        if float(args["l"]) == 0.22:
            failed = eqx.tree_at(lambda s: (s.converged, s.result), seed,
                                 (jnp.asarray(False),
                                  tdstar.RESULTS.shooting_max_steps))
            return failed, None
        return seed, weights

    monkeypatch.setattr(constrained, "interior_direct", failing_at_022)
    s = tdstar.sweep(bvp, {"l": jnp.asarray(TOUCH[:2])}, mode=tdstar.Independent(),
                     **KW)
    np.testing.assert_array_equal(np.asarray(s.converged), [True, False])
    assert s[1].result == tdstar.RESULTS.shooting_max_steps
    with pytest.raises(tdstar.ShootingError, match="did not converge at the first"):
        tdstar.solve_constrained(bvp, {"l": 0.22}, **KW)


def test_arguments_that_do_not_apply_are_refused(bvp, touch_sweep):
    args = {"l": jnp.asarray(TOUCH)}
    with pytest.raises(ValueError, match="runs eagerly, not under jax.jit"):
        jax.jit(lambda a: tdstar.sweep(bvp, a, **KW).cost)(args)
    with pytest.raises(ValueError, match="arclength continuation follows one"):
        tdstar.sweep(bvp, {"l": 0.2}, mode=tdstar.Arclength("l", 0.01, 10), **KW)
    with pytest.raises(ValueError, match="`chunk_size` does not apply"):
        tdstar.sweep(bvp, args, chunk_size=2, **KW)
    with pytest.raises(ValueError, match="predictor='secant'"):
        tdstar.sweep(bvp, args, mode=tdstar.Continuation(predictor="secant"), **KW)
    with pytest.raises(ValueError, match="max_halvings=2"):
        tdstar.sweep(bvp, args, mode=tdstar.Continuation(max_halvings=2), **KW)
    with pytest.raises(ValueError, match="vmap=True"):
        tdstar.sweep(bvp, args, mode=tdstar.Independent(vmap=True), **KW)
    with pytest.raises(ValueError, match="`root_finder` must be an optimistix"):
        tdstar.sweep(bvp, args, root_finder=tdstar.ContinuationNewton(), **KW)
    with pytest.raises(ValueError, match="`root_finder` must be an optimistix"):
        tdstar.sweep(bvp, args, root_finder="newton", **KW)
    with pytest.raises(ValueError, match="`guess` must be None or a tdstar.Constr"):
        tdstar.sweep(bvp, args, guess=touch_sweep[0].seed, **KW)
    with pytest.raises(ValueError, match="in_axes"):
        tdstar.sweep(bvp, args, in_axes=1, **KW)
    # A guess on other segments, or one that failed.
    with pytest.raises(ValueError, match="`segments=3` per arc"):
        tdstar.solve_constrained(bvp, {"l": 0.2}, guess=touch_sweep[0], segments=3,
                                 steps=8)
    failed = eqx.tree_at(lambda s: s.converged, touch_sweep[0], jnp.asarray(False))
    with pytest.raises(ValueError, match="did not converge"):
        tdstar.solve_constrained(bvp, {"l": 0.2}, guess=failed, **KW)


def test_optimistix_root_finder_and_solve_with_guess(bvp, touch_sweep):
    # An optimistix root finder is solve_constrained's; tdstar.solve takes a
    # ConstrainedSolution as its guess.
    s = tdstar.sweep(bvp, {"l": jnp.asarray(TOUCH[:2])},
                     root_finder=optx.Newton(rtol=1e-10, atol=1e-10), **KW)
    np.testing.assert_array_equal(np.asarray(s.cost), np.asarray(touch_sweep.cost[:2]))
    sol = tdstar.solve(bvp, {"l": 0.21}, guess=touch_sweep[1], segments=2, steps=8)
    assert abs(float(sol.cost) - touch_cost(0.21)) < 1e-12 * touch_cost(0.21)


# ---------------------------------------------------------------------------------
# ConstrainedSolution.save and .load.
# ---------------------------------------------------------------------------------


def _same_bits(a, b):
    """Every array leaf of `a` and `b` equal bit for bit, dtypes and structure
    (the static fields: components, orders) included."""
    la, ta = jax.tree_util.tree_flatten(eqx.filter(a, eqx.is_array))
    lb, tb = jax.tree_util.tree_flatten(eqx.filter(b, eqx.is_array))
    assert ta == tb
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


@pytest.fixture(scope="module")
def arc_solution(bvp, touch_sweep):
    # A boundary arc of order two (its arcs' Hamiltonians: interior, H_b, interior).
    return tdstar.solve_constrained(bvp, {"l": 0.1}, **KW)


@pytest.mark.parametrize("which", ["touch", "arc"])
def test_save_load_round_trip(bvp, touch_sweep, arc_solution, tmp_path, which):
    # Before: ConstrainedSolution had no `save` (AttributeError).
    sol = touch_sweep[2] if which == "touch" else arc_solution
    path = tmp_path / "sol.npz"
    sol.save(path)
    loaded = tdstar.ConstrainedSolution.load(path, bvp.problem)
    _same_bits(sol, loaded)
    assert loaded.components == sol.components and loaded.orders == sol.orders
    ts = jnp.linspace(0.0, 1.0, 9)
    np.testing.assert_array_equal(np.asarray(loaded.states(ts)),
                                  np.asarray(sol.states(ts)))
    if which == "arc":
        np.testing.assert_array_equal(loaded.boundary_multiplier(np.r_[0.4, 0.5]),
                                      sol.boundary_multiplier(np.r_[0.4, 0.5]))
    # Without the problem: the arrays, no Hamiltonians.
    bare = tdstar.ConstrainedSolution.load(str(path)[:-4])
    assert bare.arcs[0].hamiltonian is None and bare.seed.hamiltonian is None
    assert float(bare.cost) == float(sol.cost)
    # A loaded solution warm-starts the next point.
    l = 0.19 if which == "touch" else 0.11
    nxt = tdstar.solve_constrained(bvp, {"l": l}, guess=loaded, **KW)
    assert abs(float(nxt.cost) - closed_form_cost(l)) < 1e-12 * closed_form_cost(l)


def test_corrupted_or_mismatched_file_is_refused(bvp, arc_solution, tmp_path):
    path = str(tmp_path / "sol.npz")
    arc_solution.save(path)
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}

    def written(**changes):
        out = str(tmp_path / "bad.npz")
        np.savez(out, **{**data, **changes})
        return out

    load = tdstar.ConstrainedSolution.load
    # An edited node state of the boundary arc: its checksum.
    zs = data["arcs.1/zs"].copy()
    zs[1, 0] += 1e-9
    with pytest.raises(ValueError, match=r"field `arcs.1/zs` does not match its "
                                         "checksum"):
        load(written(**{"arcs.1/zs": zs}))
    with pytest.raises(ValueError, match="`exit_times` has 1 entries where "
                                         "`entry_times` has 2"):
        load(written(entry_times=np.zeros(2)))
    with pytest.raises(ValueError, match="`entry_multipliers.0` must be 2 floats"):
        load(written(**{"entry_multipliers.0": np.zeros(1)}))
    with pytest.raises(ValueError, match="`extra` is not one that"):
        load(written(extra=np.zeros(1)))
    with pytest.raises(ValueError, match="a `Solution.save` file"):
        arc_solution.seed.save(str(tmp_path / "seed.npz"))
        load(str(tmp_path / "seed.npz"))
    with pytest.raises(ValueError, match="not a tdstar solution file"):
        tdstar.load(path)
    with open(tmp_path / "cut.npz", "wb") as f:
        f.write(open(path, "rb").read()[:1000])
    with pytest.raises(ValueError, match="truncated or damaged"):
        load(str(tmp_path / "cut.npz"))
    # Another wall (x <= 2 l): the boundary arc's H_b and the seed's barrier
    # differ at the saved nodes.
    other = tdstar.OptimalControlProblem(
        _double_integrator(), lambda q, y, u, args: 0.5 * jnp.sum(u**2),
        quadratic=True, constraints=lambda q, y, args: 2 * args["l"] - q[0])
    with pytest.raises(ValueError, match="another Hamiltonian"):
        load(path, other)
    with pytest.raises(ValueError, match="no `constraints`"):
        load(path, tdstar.OptimalControlProblem(
            _double_integrator(), lambda q, y, u, args: 0.5 * jnp.sum(u**2),
            quadratic=True))
