"""Interrupted sweeps keep their finished work (`tdstar.SweepInterrupted`), a point
with a NaN parameter or guess reads the same in every mode, and the limit of
`Continuation(max_halvings=...)`.

An interrupt is a `KeyboardInterrupt` raised where Ctrl-C's would surface: from a
progress meter's `update` (on the host, after a chunk finished) or from the chunk
runner itself (before a chunk ran). The reference for the finished points is the
same sweep run to its end with the same chunks: the same compiled programs on the
same inputs, so the finished points must agree bit for bit. Every interrupt is
caught as `KeyboardInterrupt` (then checked to be a `SweepInterrupted`), so that a
plain one fails the test instead of ending the pytest session.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import lower_right_path, obstacle_problem

import tdstar
from tdstar._sweeps import continuation as continuation_module


KAPPAS = np.linspace(1.0, 0.9, 6)
CHUNK = 2  # three chunks of two points


def kappa_args(values):
    return {"kappa": jnp.asarray(values, dtype=float)}


def point(sol, i):
    return jax.tree.map(lambda x: x[i] if eqx.is_array(x) else x, sol)


def assert_same_points(a, b, indices):
    """Bit for bit: the same compiled chunks computed both."""
    for name in ("zs", "cost", "residual", "iterations", "ts"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name))[indices],
                                      np.asarray(getattr(b, name))[indices],
                                      err_msg=name)
    np.testing.assert_array_equal(np.asarray(a.converged)[indices],
                                  np.asarray(b.converged)[indices])


def assert_unfinished(sol, indices):
    for i in indices:
        p = point(sol, i)
        assert not bool(p.converged)
        assert p.result == tdstar.RESULTS.sweep_interrupted
        assert int(p.iterations) == 0
        assert np.isnan(float(p.cost)) and np.isnan(float(p.residual))
        assert np.all(np.isnan(np.asarray(p.zs)))


class InterruptingMeter(tdstar.AbstractProgressMeter):
    """Raises `KeyboardInterrupt` at its `after`-th update, as Ctrl-C would there;
    counts its calls (on the host: a list, mutable inside the frozen module)."""

    after: int
    calls: list = eqx.field(default_factory=list)

    def init(self, total, desc):
        self.calls.append("init")
        return 0

    def update(self, state, done, failed):
        self.calls.append("update")
        if state + 1 == self.after:
            raise KeyboardInterrupt
        return state + 1

    def close(self, state):
        self.calls.append("close")

    def chunk_size(self, total):
        return CHUNK


@pytest.fixture(scope="module")
def problem():
    bvp = obstacle_problem()
    start = tdstar.solve(bvp, {"kappa": 1.0}, guess=lambda t: lower_right_path(t, 0.3))
    return bvp, start


@pytest.fixture(scope="module")
def chunked(problem):
    """The uninterrupted chunked continuation, the reference."""
    bvp, start = problem
    return tdstar.sweep(bvp, kappa_args(KAPPAS), guess=start, chunk_size=CHUNK)


def interrupt(call):
    with pytest.raises(KeyboardInterrupt) as info:
        call()
    err = info.value
    assert isinstance(err, tdstar.SweepInterrupted), type(err)
    return err


# ---------------------------------------------------------------------------------
# Interrupted work (issue 33, item 5).
# ---------------------------------------------------------------------------------


def test_interrupt_after_a_chunk_keeps_the_finished_points(problem, chunked):
    """Ctrl-C after the second chunk (in the meter's update): the four points of
    the first two chunks come back as solved, the last two marked unsolved."""
    bvp, start = problem
    meter = InterruptingMeter(after=2)
    err = interrupt(lambda: tdstar.sweep(bvp, kappa_args(KAPPAS), guess=start,
                                         progress_meter=meter))
    assert err.finished == 4 and err.branch is None
    assert "interrupted after 4 of 6 points" in str(err)
    sol = err.solution
    assert sol.cost.shape == (6,) and sol.zs.shape == chunked.zs.shape
    np.testing.assert_array_equal(sol.args["kappa"], KAPPAS)
    assert np.all(np.asarray(chunked.converged))
    assert_same_points(sol, chunked, slice(0, 4))
    assert_unfinished(sol, [4, 5])
    # The meter was closed (a tqdm bar is not left open), and not updated again.
    assert meter.calls == ["init", "update", "update", "close"]


def test_interrupt_before_a_chunk_ran_keeps_the_chunks_before(problem, chunked,
                                                              monkeypatch):
    """Ctrl-C while the third chunk's call runs (raised by the chunk runner, before
    it computed anything): the two chunks before it are kept."""
    bvp, start = problem
    original = continuation_module._continuation
    calls = []

    def third_interrupted(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return original(*a, **k)

    monkeypatch.setattr(continuation_module, "_continuation", third_interrupted)
    err = interrupt(lambda: tdstar.sweep(bvp, kappa_args(KAPPAS), guess=start,
                                         chunk_size=CHUNK))
    assert err.finished == 4
    assert_same_points(err.solution, chunked, slice(0, 4))
    assert_unfinished(err.solution, [4, 5])


def test_interrupt_in_independent_solves(problem):
    bvp, start = problem
    mode = tdstar.Independent()
    reference = tdstar.sweep(bvp, kappa_args(KAPPAS), guess=start, mode=mode,
                             chunk_size=CHUNK)
    err = interrupt(lambda: tdstar.sweep(
        bvp, kappa_args(KAPPAS), guess=start, mode=mode,
        progress_meter=InterruptingMeter(after=1)))
    assert err.finished == 2
    assert_same_points(err.solution, reference, slice(0, 2))
    assert_unfinished(err.solution, range(2, 6))


def test_interrupt_in_one_chunk_stays_a_plain_keyboard_interrupt(problem,
                                                                 monkeypatch):
    """With nothing finished to keep (the sweep in one chunk), the interrupt is
    left as it came."""
    bvp, start = problem

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(continuation_module, "_continuation", interrupted)
    with pytest.raises(KeyboardInterrupt) as info:
        tdstar.sweep(bvp, kappa_args(KAPPAS), guess=start, chunk_size=len(KAPPAS),
                     progress_meter=InterruptingMeter(after=9))
    assert type(info.value) is KeyboardInterrupt


# The Bratu problem of test_arclength.py (q'' + lam e^q = 0, q(0) = q(1) = 0, from
# lam = 1 on the lower branch), in few points: only the keeping is tested here.
ARC_POINTS, ARC_CHUNK = 6, 2


def _bratu_H(q, y, pq, py, args):
    return pq[0] * y[0] - py[0] * args["lam"] * jnp.exp(q[0])


@pytest.fixture(scope="module")
def bratu():
    ham = tdstar.Hamiltonian(_bratu_H, 1, 1)
    bvp = tdstar.BVP(ham, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0], free_y=[0]), None,
                     bc=lambda z0, z1, args: jnp.stack([z0[2], z1[0]]))
    mode = tdstar.Arclength("lam", 0.2, ARC_POINTS)

    def run(**kw):
        return tdstar.sweep(bvp, {"lam": 1.0},
                            guess=lambda t: (jnp.zeros(1), jnp.zeros(1)), mode=mode,
                            segments=4, steps=4, **kw)

    return run, run(chunk_size=ARC_CHUNK)


def test_interrupted_branch_keeps_its_points(bratu):
    run, reference = bratu
    assert int(reference.size) == ARC_POINTS
    err = interrupt(lambda: run(progress_meter=InterruptingMeter(after=2),
                                chunk_size=ARC_CHUNK))
    branch = err.branch
    assert isinstance(branch, tdstar.Branch)
    assert err.finished == int(branch.size) == 2 * ARC_CHUNK
    assert err.solution is branch.solution
    assert "interrupted after 4 points of the branch" in str(err)
    assert branch.parameter.shape == (4,)
    np.testing.assert_array_equal(branch.parameter, reference.parameter[:4])
    np.testing.assert_array_equal(branch.arclength, reference.arclength[:4])
    np.testing.assert_array_equal(branch.tangent, reference.tangent[:4])
    assert_same_points(branch.solution, reference.solution, slice(0, 4))
    assert np.all(np.asarray(branch.solution.converged))


def test_interrupted_branch_before_its_first_chunk(bratu, monkeypatch):
    """Nothing finished: a branch of no points (its arrays of length 0)."""
    from tdstar._sweeps import arclength as arclength_module

    original = arclength_module._arclength_chunk
    calls = []

    def first_interrupted(*a, **k):
        # (Called again, traced, for the shapes of the records.)
        calls.append(1)
        if len(calls) == 1:
            raise KeyboardInterrupt
        return original(*a, **k)

    run, _ = bratu
    monkeypatch.setattr(arclength_module, "_arclength_chunk", first_interrupted)
    err = interrupt(lambda: run(chunk_size=ARC_CHUNK))
    assert err.finished == 0 and int(err.branch.size) == 0
    assert err.branch.parameter.shape == (0,)
    assert err.solution.zs.shape[0] == 0


# ---------------------------------------------------------------------------------
# A NaN point reads the same in every mode (issue 33, item 11).
# ---------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", [
    tdstar.Continuation(), tdstar.Continuation(predictor="tangent"),
    tdstar.Independent(),
])
def test_nan_parameter_reads_nonfinite_state_with_nan_cost(problem, mode):
    """kappa = NaN has no vector field: `nonfinite_state`, NaN cost and residual,
    whatever the mode. (The tangent predictor once gave optimistix's `nonfinite`
    with cost and residual 0.0: its prediction towards NaN was NaN, and the root
    finder stopped before evaluating anything.)"""
    bvp, start = problem
    values = KAPPAS.copy()
    values[3] = np.nan
    # (In the chunks of the tests above: their compiled programs serve.)
    sol = tdstar.sweep(bvp, kappa_args(values), guess=start, mode=mode,
                       chunk_size=CHUNK)
    bad = point(sol, 3)
    assert bad.result == tdstar.RESULTS.nonfinite_state
    assert not bool(bad.converged)
    assert np.isnan(float(bad.cost)) and np.isnan(float(bad.residual))
    assert np.asarray(sol.converged).tolist() == [True] * 3 + [False] + [True] * 2


def test_nan_guess_reads_nonfinite_state_with_nan_cost(problem):
    """One NaN in one point's guess (independent solves): the point reads as a NaN
    parameter does, not optimistix's `nonfinite` with a cost of 0.0."""
    bvp, start = problem
    guesses = np.broadcast_to(np.asarray(start.zs), (3,) + start.zs.shape).copy()
    guesses[1, 3, 0] = np.nan
    sol = tdstar.sweep(bvp, kappa_args([1.0, 0.95, 0.9]), guess=guesses,
                       mode=tdstar.Independent())
    bad = point(sol, 1)
    assert bad.result == tdstar.RESULTS.nonfinite_state
    assert np.isnan(float(bad.cost)) and np.isnan(float(bad.residual))
    assert bool(np.all(np.asarray(sol.converged)[[0, 2]]))


# ---------------------------------------------------------------------------------
# The limit of `max_halvings` (issue 33, item 11).
# ---------------------------------------------------------------------------------


def test_max_halvings_is_limited_to_the_float64_resolution():
    # The reason for the limit, in float64 itself: 53 halvings of a step no larger
    # than the value move it by less than its spacing (round to nearest: to the
    # value itself, or its neighbour).
    a, step = np.float64(1.0), np.float64(1.0)
    assert a + step * 2.0**-52 == np.nextafter(a, 2.0)
    assert a + step * 2.0**-53 == a
    assert tdstar.Continuation(max_halvings=52).max_halvings == 52
    with pytest.raises(ValueError, match=r"`max_halvings` must be at most 52"):
        tdstar.Continuation(max_halvings=53)
    with pytest.raises(ValueError, match=r"`max_halvings` must be at most 52"):
        tdstar.Continuation(max_halvings=10**6)
