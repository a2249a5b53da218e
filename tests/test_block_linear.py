"""The shooting system solved by its block structure (`_shooting/block_linear.py`).

The elimination against numpy's dense solve on random matrices of every layout (with
and without `bc`, fixed and free final time), on blocks that need row pivoting and on
a long horizon whose flow-map products overflow any condensation; then `tdstar.solve`
from `MIN_SEGMENTS` segments on the double integrator, whose optimum and its
derivatives are closed forms, and the program it compiles, which holds no dense
Jacobian.

The weighted double integrator: q' = y, y' = u, cost int a u^2 / 2, rest at 0 to rest
at 1 in unit time, H = pq y + py^2 / (2 a). For every `a`, u = 6 - 12 t (the
energy optimum does not depend on the weight), py = a u, pq = -py' = 12 a, and the
cost is a int (6 - 12 t)^2 / 2 = 6 a: d cost / d a = 6, d (pq(0), py(0)) / d a =
(12, 6). GL3 integrates the cubic extremal exactly, so every error is round-off.
"""

import functools as ft
import itertools

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest

import tdstar
from tdstar._shooting.block_linear import (
    block_layout,
    BlockLayout,
    BlockShooting,
    factor,
    MIN_SEGMENTS,
    operator_blocks,
    solve,
    solve_transpose,
    with_block_solver,
)
from tdstar._shooting.shooting import Shooting


# ---------------------------------------------------------------------------------
# The elimination on random structured matrices.
# ---------------------------------------------------------------------------------


def _columns(layout, k):
    w0, n2 = layout.first, layout.n2
    return slice(0, w0) if k == 0 else slice(w0 + (k - 1) * n2, w0 + k * n2)


def structured_matrix(layout, block):
    """A dense matrix with the shooting Jacobian's sparsity (`BlockLayout`), its
    blocks from `block(shape)`."""
    N, n2, s, nu = layout.segments, layout.n2, layout.start_rows, layout.size
    J = np.zeros((nu, nu))
    border = layout.border_columns()
    for k in range(N - 1):
        rows = slice(s + k * n2, s + (k + 1) * n2)
        if k > 0 or not layout.border_first:
            J[rows, _columns(layout, k)] = block(J[rows, _columns(layout, k)].shape)
        J[rows, _columns(layout, k + 1)] = block((n2, n2))
        if layout.free_time:
            J[rows, nu - 1] = block((n2,))
        if k == 0 and layout.border_first:
            J[rows, _columns(layout, 0)] = block((n2, n2))
    final = slice(s + (N - 1) * n2, nu)
    J[final, _columns(layout, N - 1)] = block(J[final, _columns(layout, N - 1)].shape)
    J[final, border] = block((nu - final.start, border.size))
    J[:s, border] = block((s, border.size))
    return J


LAYOUTS = [
    BlockLayout(segments=N, n2=2 * n, first=2 * n if bc else n,
                start_rows=n if bc else 0, border_first=bc, free_time=free)
    for N, bc, free, n in itertools.product([2, 5], [False, True], [False, True],
                                            [1, 2])
]


@ft.partial(jax.jit, static_argnums=0)
def _solve_jitted(layout, J, r):
    op = lx.MatrixLinearOperator(J)
    factors = factor(layout, operator_blocks(layout, op))
    return solve(layout, factors, r), solve_transpose(layout, factors, r)


def _solve_both(layout, J, r):
    # Jitted, one program per layout, as inside the compiled solve: op by op, each
    # scan and each small operation of every layout compiled on its own (the 18
    # elimination tests 13.5-15 s on the 2-core machine, jitted 4.7 s).
    x, y = _solve_jitted(layout, jnp.asarray(J), jnp.asarray(r))
    return np.asarray(x), np.asarray(y)


@pytest.mark.parametrize("layout", LAYOUTS,
                         ids=lambda lay: f"N{lay.segments}-n2{lay.n2}-"
                         f"{'bc' if lay.border_first else 'ends'}-"
                         f"{'free' if lay.free_time else 'fixed'}")
def test_elimination_agrees_with_dense_solve(layout):
    rng = np.random.default_rng(layout.segments * 16 + layout.n2 + 3 * layout.border)
    J = structured_matrix(layout, lambda shape: rng.normal(size=shape))
    r = rng.normal(size=layout.size)
    x, y = _solve_both(layout, J, r)
    # numpy's LU (LAPACK) of the dense matrix is the reference; both are backward
    # stable, so they agree to cond(J) eps (measured: below 1e-14).
    np.testing.assert_allclose(x, np.linalg.solve(J, r), rtol=0, atol=1e-11)
    np.testing.assert_allclose(y, np.linalg.solve(J.T, r), rtol=0, atol=1e-11)


def test_elimination_pivots_within_the_stacked_rows():
    # Every diagonal block a permutation with zeros on its diagonal: elimination
    # without row exchanges divides by zero at the first pivot; with them the
    # matrix is a permutation of a triangular one, solved exactly.
    layout = BlockLayout(segments=6, n2=4, first=2, start_rows=0, border_first=False,
                         free_time=False)
    swap = np.eye(4)[[1, 0, 3, 2]]
    J = structured_matrix(layout, lambda shape: np.zeros(shape))
    for k in range(layout.segments - 1):
        rows = slice(4 * k, 4 * k + 4)
        J[rows, _columns(layout, k)] = swap[:, :2] if k == 0 else swap
        J[rows, _columns(layout, k + 1)] = -np.eye(4)
    J[20:22, _columns(layout, 5)] = np.eye(4)[[1, 0]]
    r = np.arange(1.0, layout.size + 1)
    x, y = _solve_both(layout, J, r)
    np.testing.assert_allclose(J @ x, r, rtol=0, atol=1e-13)
    np.testing.assert_allclose(J.T @ y, r, rtol=0, atol=1e-13)


def test_elimination_is_stable_on_a_long_horizon():
    # A hyperbolic flow, Phi = R diag(e^2, e^-2) R^T per segment over 200 segments:
    # the flow over the whole horizon has entries e^400, which overflow float64, so
    # condensing the continuity conditions onto the first node cannot work. The
    # shooting matrix itself is well conditioned; row-pivoted elimination solves it
    # to round-off (relative residual, measured ~1e-16).
    N = 200
    layout = BlockLayout(segments=N, n2=2, first=1, start_rows=0, border_first=False,
                         free_time=False)
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s], [s, c]])
    Phi = R @ np.diag([np.e**2, np.e**-2]) @ R.T
    J = structured_matrix(layout, lambda shape: np.zeros(shape))
    for k in range(N - 1):
        J[2 * k: 2 * k + 2, _columns(layout, k)] = Phi[:, :1] if k == 0 else Phi
        J[2 * k: 2 * k + 2, _columns(layout, k + 1)] = -np.eye(2)
    J[-1, _columns(layout, N - 1)] = Phi[0]
    r = np.sin(np.arange(layout.size))
    x, y = _solve_both(layout, J, r)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(y))
    assert np.linalg.norm(J @ x - r) / np.linalg.norm(r) < 1e-13
    assert np.linalg.norm(J.T @ y - r) / np.linalg.norm(r) < 1e-13


def test_operator_of_another_size_is_refused():
    layout = LAYOUTS[0]
    op = lx.MatrixLinearOperator(jnp.eye(layout.size + 1))
    with pytest.raises(ValueError, match="square of size 3"):
        BlockShooting(layout).init(op, {})


def test_which_root_finders_get_the_block_solver():
    layout = LAYOUTS[0]
    newton = with_block_solver(optx.Newton(rtol=1e-8, atol=1e-8), layout)
    assert isinstance(newton.linear_solver, BlockShooting)
    chord = with_block_solver(optx.Chord(rtol=1e-8, atol=1e-8), layout)
    assert isinstance(chord.linear_solver, BlockShooting)
    dogleg = with_block_solver(optx.Dogleg(rtol=1e-8, atol=1e-8), layout)
    assert isinstance(dogleg.descent.linear_solver, BlockShooting)
    # A linear solver the user chose is kept; Levenberg-Marquardt's damped system is
    # not the shooting Jacobian; fewer segments than MIN_SEGMENTS keep lineax's.
    chosen = optx.Newton(rtol=1e-8, atol=1e-8, linear_solver=lx.LU())
    assert with_block_solver(chosen, layout) is chosen
    lm = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8)
    assert with_block_solver(lm, layout) is lm
    assert with_block_solver(optx.Newton(1e-8, 1e-8), None).linear_solver == (
        optx.Newton(1e-8, 1e-8).linear_solver)


# ---------------------------------------------------------------------------------
# tdstar.solve from MIN_SEGMENTS segments.
# ---------------------------------------------------------------------------------


WEIGHTED = tdstar.Hamiltonian(
    lambda q, y, pq, py, args: jnp.sum(pq * y) + jnp.sum(py**2) / (2 * args["a"]),
    nq=1, ny=1,
)
START, END = tdstar.Fixed(q=[0.0], y=[0.0]), tdstar.Fixed(q=[1.0], y=[0.0])
A = 2.0
N = MIN_SEGMENTS


def _end_bc(z0, z1, args):
    return z1[:2] - jnp.array([1.0, 0.0])


def _both_bc(z0, z1, args):
    return jnp.concatenate([z0[:2], _end_bc(z0, z1, args)])


BVPS = {
    # Node 0 holds the start's costates, the conditions the end's.
    "ends": tdstar.BVP(WEIGHTED, 0.0, 1.0, START, END),
    # Node 0 a full state, tied to the end by `bc`: a border column block.
    "bc": tdstar.BVP(WEIGHTED, 0.0, 1.0, None, None, bc=_both_bc),
    # The start's conditions before the continuity rows, the end's through `bc`.
    "start+bc": tdstar.BVP(WEIGHTED, 0.0, 1.0, START, None, bc=_end_bc),
}


@pytest.fixture(scope="module", params=list(BVPS))
def solved(request):
    bvp = BVPS[request.param]
    return request.param, bvp, tdstar.solve(bvp, {"a": A}, segments=N, steps=1)


def test_block_solve_gives_the_closed_form(solved):
    name, bvp, sol = solved
    assert block_layout(Shooting(bvp, tdstar.GaussLegendre(3), 1, N)).border_first \
        == (name != "ends")
    assert bool(sol.converged)
    # Round-off only (module docstring); measured below 1e-13.
    np.testing.assert_allclose(np.asarray(sol.zs[0]), [0.0, 0.0, 12 * A, 6 * A],
                               rtol=0, atol=1e-10)
    np.testing.assert_allclose(float(sol.cost), 6 * A, rtol=0, atol=1e-10)
    t = np.asarray(sol.ts)
    np.testing.assert_allclose(np.asarray(sol.zs[:, 0]), 3 * t**2 - 2 * t**3, rtol=0,
                               atol=1e-12)


def test_block_solve_agrees_with_the_dense_one():
    # lineax's dense LU (the solve before block_linear.py, still chosen by naming it)
    # from the same linear guess: the same Newton iterates up to round-off.
    bvp = BVPS["ends"]
    dense = optx.Newton(rtol=1e-8, atol=1e-8, linear_solver=lx.LU())
    sol = tdstar.solve(bvp, {"a": A}, segments=N, steps=1)
    ref = tdstar.solve(bvp, {"a": A}, segments=N, steps=1, root_finder=dense)
    assert int(sol.iterations) == int(ref.iterations)
    np.testing.assert_allclose(np.asarray(sol.zs), np.asarray(ref.zs), rtol=0,
                               atol=1e-12)


def test_gradients_through_the_block_solve():
    # Reverse mode (the implicit adjoint's transposed solve) and forward mode (its
    # solve, as `tdstar.sensitivity` uses it) against the closed forms, with node 0
    # eliminated first and as a border; measured ~1e-14.
    for name in ("ends", "bc"):
        bvp = BVPS[name]

        def cost(a, bvp=bvp):
            return tdstar.solve(bvp, {"a": a}, segments=N, steps=1).cost

        def costates(a, bvp=bvp):
            return tdstar.solve(bvp, {"a": a}, segments=N, steps=1).zs[0, 2:]

        np.testing.assert_allclose(float(jax.grad(cost)(A)), 6.0, rtol=1e-10)
        np.testing.assert_allclose(np.asarray(jax.jacfwd(costates)(A)), [12.0, 6.0],
                                   rtol=1e-10)


def test_free_time_with_bc_through_the_block_solve():
    # The energy-time double integrator of tests/test_free_time.py (its docstring:
    # T* = (18 d^2 / c)^(1/4), J* = 4 c T* / 3, dT*/dc = -T* / (4 c)) with its
    # ends through `bc`: x_0 and T both border columns. Warm from the solution on
    # 4 segments (lineax's dense solve), which brings its horizon.
    d, c = 1.5, 1.0
    ham = tdstar.Hamiltonian(
        lambda q, y, pq, py, args: pq[0] * y[0] + py[0] ** 2 / 2 - args["c"], 1, 1)

    def bc(z0, z1, args):
        return jnp.concatenate([z0[:2], z1[:2] - jnp.array([d, 0.0])])

    bvp = tdstar.BVP(ham, 0.0, tdstar.FreeTime(2.0), None, None, bc=bc)
    path = lambda t: (jnp.array([d * t / 2]), jnp.array([d / 2]))  # noqa: E731
    coarse = tdstar.solve(bvp, {"c": c}, guess=path, segments=4, steps=2,
                          root_finder=optx.Dogleg(rtol=1e-10, atol=1e-10))
    T = (18 * d**2 / c) ** 0.25

    def solved(c_):
        return tdstar.solve(bvp, {"c": c_}, guess=coarse, segments=N, steps=1)

    sol = solved(c)
    assert bool(sol.converged)
    np.testing.assert_allclose(float(sol.t1), T, rtol=1e-12)
    np.testing.assert_allclose(float(sol.cost), 4 * c * T / 3, rtol=1e-12)
    dT = jax.grad(lambda c_: solved(c_).t1)(c)
    np.testing.assert_allclose(float(dT), -T / (4 * c), rtol=1e-10)


def test_no_dense_jacobian_in_the_compiled_solve():
    # Before block_linear.py the compiled solve held the dense `nu x nu` Jacobian and
    # its LU, and so did its gradient: memory quadratic in the segments. Now no
    # array of that size is left in either program.
    segments = 2 * N
    bvp = BVPS["ends"]
    nu = 2 + (segments - 1) * 4

    def cost(a):
        return tdstar.solve(bvp, {"a": a}, segments=segments, steps=1,
                            throw=False).cost

    for program in (jax.jit(cost), jax.jit(jax.grad(cost))):
        text = program.lower(A).as_text()
        # (Booleans first: pytest's report of a failed `in` on a program's text
        # diffs the whole text, which takes more memory than the machine has.)
        unknowns, dense = f"{nu}x" in text, f"{nu}x{nu}x" in text
        assert unknowns  # the unknowns are there...
        assert not dense  # ...but no square matrix of them
