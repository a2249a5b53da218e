"""Solution files (issue 33, item 4) and a sweep's indexing (item 2): `load` checks the
Hamiltonian against a fingerprint, refuses a tampered or truncated file naming the
field, `save` is atomic, every integrator loads the same way, and `result[i]` out of
range raises as numpy does.

One solve (the double integrator on 2 segments) and one sweep of 5 points are shared
by the whole module; the Hamiltonians that differ do so in array fields, so that they
share one compiled fingerprint.
"""

import dataclasses
import errno
import io
import os
import re
from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tdstar
from tdstar._bvp import files


class Weighted(eqx.Module):
    """H = c (pq y + w kappa py^2 / 2) + e pq y: the double integrator with a control
    weight, with a scale `c` and a perturbation `e` (arrays, so that every variant
    runs the same compiled programs). With c = w = kappa = 1, e = 0: u = py, rest at 0
    to rest at 1 in unit time gives u = 6 - 12 t and the cost int u^2 / 2 = 6."""

    w: jax.Array
    c: jax.Array
    e: jax.Array

    def __call__(self, q, y, pq, py, args):
        pqy = jnp.sum(pq * y)
        energy = self.w * args["kappa"] * jnp.sum(py**2) / 2
        return self.c * (pqy + energy) + self.e * pqy


def weighted(w=1.0, c=1.0, e=0.0):
    return tdstar.Hamiltonian(Weighted(*(jnp.asarray(x) for x in (w, c, e))), 1, 1)


HAM = weighted()
BVP = tdstar.BVP(HAM, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0]),
                 tdstar.Fixed(q=[1.0], y=[0.0]))


@pytest.fixture(scope="module")
def sol():
    sol = tdstar.solve(BVP, {"kappa": 1.0}, segments=2)
    # The closed form (docstring of `Weighted`): the cost 6.
    np.testing.assert_allclose(sol.cost, 6.0, rtol=1e-12)
    return sol


@pytest.fixture(scope="module")
def sweep():
    return tdstar.sweep(BVP, {"kappa": jnp.linspace(1.0, 2.0, 5)}, segments=2)


@pytest.fixture
def saved(sol, tmp_path):
    path = tmp_path / "sol.npz"
    sol.save(path)
    return path


def _arrays(path):
    with np.load(path) as data:
        return dict(data)


def _write(path, arrays):
    np.savez(path, **arrays)
    return path


# ---------------------------------------------------------------------------------
# 1. The Hamiltonian's fingerprint.
# ---------------------------------------------------------------------------------


def test_load_refuses_another_hamiltonian_of_the_same_sizes(saved):
    name = re.escape(repr(str(saved)))
    # Another weight (the same function, another parameter), and another function.
    with pytest.raises(ValueError, match=name + " was solved for another Hamiltonian"):
        tdstar.load(saved, weighted(w=2.0))
    other = tdstar.Hamiltonian(
        lambda q, y, pq, py, args: jnp.sum(pq * y) + jnp.sum(py**2) / 2
        + jnp.sum(q**2), 1, 1)
    with pytest.raises(ValueError, match=name + " was solved for another Hamiltonian"):
        tdstar.load(saved, other)
    with pytest.raises(ValueError, match=name + r" holds states of size 4, but "
                       r"`hamiltonian` has 2 \(nq \+ ny\) = 10"):
        tdstar.load(saved, tdstar.chaplygin_obstacle())


def test_load_accepts_the_same_hamiltonian_to_round_off(sol, saved):
    # A new but equal Hamiltonian: evaluates bit for bit as the original.
    loaded = tdstar.load(saved, weighted())
    np.testing.assert_array_equal(loaded.states(0.3), sol.states(0.3))
    # The tolerance is 1e-9 of the size of H's terms: a relative change of 1e-12
    # (a few thousand ulps) passes, one of 1e-6 does not.
    tdstar.load(saved, weighted(c=1.0 + 1e-12))
    with pytest.raises(ValueError, match="another Hamiltonian.*beyond 1e-09"):
        tdstar.load(saved, weighted(c=1.0 + 1e-6))


def test_fingerprint_tolerance_where_h_vanishes(sol, tmp_path):
    # At z = (q, y, pq, py) = (0.3, 0.5, -1, 1), H = -0.5 + 0.5 = 0 exactly (as along
    # a free-time extremal): a tolerance relative to |H| would refuse any round-off.
    # The terms are of size 0.5, so a perturbation e pq y of 1e-12 of them passes and
    # one of 1e-6 does not.
    zs = jnp.broadcast_to(jnp.array([0.3, 0.5, -1.0, 1.0]), sol.zs.shape)
    path = tmp_path / "zero.npz"
    eqx.tree_at(lambda s: s.zs, sol, zs).save(path)
    tdstar.load(path, weighted(e=1e-12))
    with pytest.raises(ValueError, match="another Hamiltonian"):
        tdstar.load(path, weighted(e=1e-6))


def test_a_file_without_fingerprint_loads_only_without_hamiltonian(saved, tmp_path):
    bare = tdstar.load(saved)
    assert bare.hamiltonian is None
    bare.save(tmp_path / "bare.npz")
    again = tdstar.load(tmp_path / "bare.npz")
    np.testing.assert_array_equal(again.zs, bare.zs)
    with pytest.raises(ValueError, match="no fingerprint.*without a Hamiltonian"):
        tdstar.load(tmp_path / "bare.npz", HAM)


def test_a_format_1_file_still_loads_without_hamiltonian(saved, tmp_path):
    # As tdstar wrote it before the fingerprint: no checksums, the integrator as
    # "GaussLegendre:stages:max_newton".
    arrays = _arrays(saved)
    for key in ("digest", "fingerprint.H", "fingerprint.dH"):
        del arrays[key]
    arrays["format"] = np.asarray("tdstar.Solution 1")
    arrays["integrator"] = np.asarray("GaussLegendre:3:50")
    path = _write(tmp_path / "old.npz", arrays)
    old = tdstar.load(path)
    np.testing.assert_array_equal(old.zs, arrays["zs"])
    assert old.integrator == tdstar.GaussLegendre(3, 50) and old.hamiltonian is None
    with pytest.raises(ValueError, match="no fingerprint.*before the fingerprint"):
        tdstar.load(path, HAM)


# ---------------------------------------------------------------------------------
# 2. Tampered and truncated files.
# ---------------------------------------------------------------------------------


def _garbage(arrays):
    # A file claiming success on random nodes: converged, result successful (0).
    return dict(zs=np.random.default_rng(0).normal(size=arrays["zs"].shape),
                converged=np.asarray(True), result=np.zeros_like(arrays["result"]))


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda a: dict(zs=a["zs"][:2]), "zs"),
        (lambda a: dict(zs=a["zs"][:, :3]), "zs"),
        (lambda a: dict(ts=a["ts"][None]), "ts"),
        (lambda a: dict(steps=np.asarray(10**10)), "steps"),
        (lambda a: dict(steps=np.asarray(-1)), "steps"),  # GL3 has fixed steps
        (lambda a: dict(steps=np.asarray(2.5)), "steps"),
        (lambda a: dict(converged=np.asarray(True), result=np.asarray(3)), "converged"),
        (lambda a: dict(converged=np.asarray(False)), "converged"),
        (lambda a: dict(residual=np.asarray(np.nan)), "residual"),
        (lambda a: dict(residual=np.asarray(-1.0)), "residual"),
        (lambda a: dict(cost=np.asarray(np.inf)), "cost"),
        (lambda a: dict(ts=a["ts"][::-1].copy()), "ts"),
        (lambda a: dict(iterations=np.asarray(-3)), "iterations"),
        (lambda a: dict(args_tree=np.asarray("{bad")), "args_tree"),
        (lambda a: dict(args_tree=np.asarray('{"dict": [["kappa", {"array": 7}]]}')),
         "args_tree"),
        (lambda a: dict(args_tree=np.asarray('{"set": []}')), "args_tree"),
        (lambda a: dict(args_tree=np.asarray("[1, 2]")), "args_tree"),
        (lambda a: {"args.0": np.asarray("text")}, "args.0"),
        (lambda a: dict(integrator=np.asarray('{"kind": "GaussLegendre"}')),
         "integrator"),
        (lambda a: dict(integrator=np.asarray(
            '{"kind": "GaussLegendre", "stages": 0, "max_newton": 50}')), "integrator"),
        (lambda a: dict(integrator=np.asarray(
            '{"kind": "RungeKutta", "solver": "diffeqsolve"}')), "integrator"),
        (lambda a: {"fingerprint.dH": a["fingerprint.dH"][:1]}, "fingerprint.dH"),
        (lambda a: dict(extra=np.zeros(2)), "extra"),
        # Same shapes, consistent flags: caught by the checksums, field by field.
        (lambda a: dict(zs=a["zs"] + 1e-9), "zs"),
        (lambda a: dict(cost=np.asarray(5.0)), "cost"),
        (lambda a: dict(residual=np.asarray(1e-3)), "residual"),
        (lambda a: {"args.0": np.asarray(3.0)}, "args.0"),
        (lambda a: {"fingerprint.H": a["fingerprint.H"] * 2}, "fingerprint.H"),
        (_garbage, "zs"),
    ],
)
def test_a_tampered_file_is_refused_naming_the_field(saved, tmp_path, change, field):
    arrays = _arrays(saved)
    arrays.update(change(arrays))
    path = _write(tmp_path / "tampered.npz", arrays)
    message = re.escape(repr(str(path))) + r".*`" + re.escape(field) + "`"
    for hamiltonian in (None, HAM):
        with pytest.raises(ValueError, match=message):
            tdstar.load(path, hamiltonian)


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda a: dict(_garbage(a), residual=np.asarray(np.nan)), "residual"),
        (lambda a: dict(_garbage(a), zs=np.full(a["zs"].shape, np.nan)), "zs"),
        (lambda a: dict(steps=np.asarray(10**10)), "steps"),
    ],
)
def test_checks_beyond_the_checksums(saved, tmp_path, change, field):
    # With the checksums written anew (a forger, or a bug elsewhere), the fields'
    # own checks still refuse: garbage that claims success needs a finite residual
    # and finite nodes.
    arrays = _arrays(saved)
    arrays.update(change(arrays))
    del arrays["digest"]
    arrays["digest"] = files.digests(arrays)
    path = _write(tmp_path / "forged.npz", arrays)
    with pytest.raises(ValueError, match=r"`" + field + "`"):
        tdstar.load(path)


def test_a_truncated_file_is_refused(saved, tmp_path):
    raw = saved.read_bytes()
    path = tmp_path / "cut.npz"
    for n in (0, 10, len(raw) // 3, len(raw) // 2, len(raw) - 1):
        path.write_bytes(raw[:n])
        with pytest.raises(ValueError, match=re.escape(repr(str(path)))
                           + " is not a tdstar solution file"):
            tdstar.load(path, HAM)
    # A flipped byte inside an array: the zip archive's CRC.
    damaged = bytearray(raw)
    damaged[raw.index(b"zs.npy") + 200] ^= 0xFF
    path.write_bytes(bytes(damaged))
    with pytest.raises(ValueError, match="truncated or damaged"):
        tdstar.load(path)
    # A missing file is Python's own error.
    with pytest.raises(FileNotFoundError):
        tdstar.load(tmp_path / "absent.npz")


# ---------------------------------------------------------------------------------
# 3. An atomic save.
# ---------------------------------------------------------------------------------


def test_a_failing_save_leaves_the_old_file_and_no_temporary(sol, saved, monkeypatch):
    old = saved.read_bytes()
    before = sorted(os.listdir(saved.parent))
    real_savez = np.savez

    def full_disk(file, **arrays):
        # Writes half of what np.savez would, then fails as a full disk does.
        buffer = io.BytesIO()
        real_savez(buffer, **arrays)
        half = buffer.getvalue()[: len(buffer.getvalue()) // 2]
        if hasattr(file, "write"):
            file.write(half)
        else:
            with open(files.npz_path(file), "wb") as f:
                f.write(half)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full_disk)
    other = eqx.tree_at(lambda s: s.cost, sol, sol.cost + 1.0)
    with pytest.raises(OSError, match="No space left"):
        other.save(saved)
    assert saved.read_bytes() == old
    assert sorted(os.listdir(saved.parent)) == before
    monkeypatch.undo()
    # A save that succeeds replaces the file, leaves nothing else, and gives it the
    # permissions np.savez gives a new file.
    other.save(saved)
    assert float(tdstar.load(saved).cost) == float(sol.cost) + 1.0
    assert sorted(os.listdir(saved.parent)) == before
    np.savez(saved.parent / "plain.npz", x=np.zeros(1))
    assert os.stat(saved).st_mode == os.stat(saved.parent / "plain.npz").st_mode


# ---------------------------------------------------------------------------------
# 4. Every integrator loads the same way.
# ---------------------------------------------------------------------------------


class ExplicitEuler(tdstar.AbstractFixedStep):
    """A user's own integrator: a file records its type only."""

    order: ClassVar[int] = 1

    def step(self, hamiltonian, t, z, h, args, state, integrand=None):
        quad = jnp.zeros((), z.dtype) if integrand is None else h * integrand(t, z)
        return (z + h * hamiltonian.vector_field(t, z, args),
                tdstar.RESULTS.successful, quad, state)


@pytest.mark.parametrize(
    "integrator, steps",
    [
        (tdstar.GaussLegendre(2, 30), 4),
        (tdstar.SymplecticEuler(20), 4),
        (tdstar.RungeKutta(dfx.Tsit5()), 4),
        (tdstar.RungeKutta(), 4),
        (tdstar.Adaptive(dfx.Tsit5(), rtol=1e-8, atol=1e-9, max_steps=100), None),
        (tdstar.Adaptive(dfx.Dopri5(), dt0=0.01), 3),
    ],
)
def test_every_rebuildable_integrator_loads_with_its_hamiltonian(
        sol, tmp_path, integrator, steps):
    # (Before: RungeKutta and Adaptive loaded without the Hamiltonian given.)
    sol = dataclasses.replace(sol, integrator=integrator, steps=steps)
    sol.save(tmp_path / "sol.npz")
    loaded = tdstar.load(tmp_path / "sol.npz", HAM)
    assert loaded.hamiltonian is not None
    assert loaded.integrator == integrator and loaded.steps == steps
    assert tdstar.load(tmp_path / "sol.npz").hamiltonian is None


def test_a_runge_kutta_solution_evaluates_after_loading(sol, tmp_path):
    sol = dataclasses.replace(sol, integrator=tdstar.RungeKutta(dfx.Tsit5()), steps=4)
    sol.save(tmp_path / "rk.npz")
    loaded = tdstar.load(tmp_path / "rk.npz", HAM)
    np.testing.assert_array_equal(loaded.states(0.3), sol.states(0.3))


def test_an_integrator_the_file_cannot_rebuild_must_be_passed(sol, tmp_path):
    path = tmp_path / "own.npz"
    dataclasses.replace(sol, integrator=ExplicitEuler(), steps=4).save(path)
    assert tdstar.load(path).integrator is None
    with pytest.raises(ValueError, match=r"ExplicitEuler.*cannot rebuild.*integrator="):
        tdstar.load(path, HAM)
    loaded = tdstar.load(path, HAM, integrator=ExplicitEuler())
    assert loaded.integrator == ExplicitEuler()
    with pytest.raises(ValueError, match=r"`integrator` is .*GaussLegendre.*Explicit"):
        tdstar.load(path, HAM, integrator=tdstar.GaussLegendre())
    # A rebuildable one passed must be the file's (the default's, Tsit5).
    sol.save(tmp_path / "rk.npz")
    with pytest.raises(ValueError, match="`integrator` is"):
        tdstar.load(tmp_path / "rk.npz", HAM, integrator=tdstar.GaussLegendre(3))
    tdstar.load(tmp_path / "rk.npz", HAM, integrator=tdstar.RungeKutta(dfx.Tsit5()))


# ---------------------------------------------------------------------------------
# 5. A sweep's result: indexing, and its file.
# ---------------------------------------------------------------------------------


@pytest.mark.parametrize("index", [5, 10, -6, np.array([0, 7]), jnp.array(5),
                                   np.ones(4, bool), (0, 0)])
def test_a_sweep_index_out_of_range_raises(sweep, index):
    # numpy on 5 points: each of these raises IndexError (not point 4, as before).
    with pytest.raises(IndexError):
        np.arange(5)[index]
    with pytest.raises(IndexError, match="out of range for this batch of 5"):
        sweep[index]


def test_a_sweep_index_in_range_is_numpys(sweep):
    for index in (4, -5, slice(1, 3), slice(3, 10), np.array([0, 4]), jnp.array(-1),
                  np.array([True, False, True, False, False])):
        expected = np.asarray(sweep.cost)[np.asarray(index) if not isinstance(
            index, slice) else index]
        np.testing.assert_array_equal(sweep[index].cost, expected)
    # Traced, inside jit: JAX's rules (clamped), no check.
    assert float(jax.jit(lambda s, i: s[i].cost)(sweep, 2)) == float(sweep.cost[2])


def test_a_sweep_file_loads_with_a_batched_hamiltonian(sweep, tmp_path):
    path = tmp_path / "sweep.npz"
    sweep.save(path)
    loaded = tdstar.load(path, HAM)
    # Point 2 with its Hamiltonian, as the sweep gives it (before: the Hamiltonian's
    # arrays lacked the batch axis, and `loaded[2]` indexed its weight).
    np.testing.assert_array_equal(loaded[2].states(0.3), sweep[2].states(0.3))
    with pytest.raises(ValueError, match="another Hamiltonian.*point"):
        tdstar.load(path, weighted(w=2.0))
