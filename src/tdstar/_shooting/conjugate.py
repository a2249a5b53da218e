"""Second-order conditions along an extremal: Jacobi fields and conjugate points.

An extremal found by `tdstar.solve` satisfies the first-order (Pontryagin) conditions
only. For a regular problem (the strong Legendre condition: the cost's Hessian in the
controls positive definite along the path) it is a strict local minimum, in the C^0
topology on the states, if no point on `(t0, t1]` is conjugate to `t0`: if no
non-zero Jacobi field leaving the start's manifold returns to zero in `(q, y)`. The
Jacobi fields are the derivatives of the flow with respect to the start's unknowns
(the initial costates, and for components of the start left free, those states with
their costate zero), and a conjugate time is a zero of the determinant of their
`(q, y)` block. docs/second_order.md has the theory; this module computes them as
HamPath does, by forward-mode differentiation of the solution's own discrete flow.
Where the test's hypotheses fail (a degenerate Legendre condition, degenerate fields)
it says so instead of a verdict (`tdstar._shooting.verdict`).
"""

import functools as ft

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._bvp.bvp import BVP
from .._bvp.solution import Solution
from .._core.checks import (
    check_float,
    check_instance,
    check_x64,
    is_traced,
    traced_args,
)
from .._core.custom_types import Args
from .._core.results import first_failure_among, result_code, RESULTS
from .._core.tracing import block_jacobian, persistent_jit
from .._integrators.base import AbstractFixedStep, first_failure, mark_nonfinite
from .verdict import legendre_eigenvalues, second_order_verdict, TOUCH_TOLERANCE


class ConjugatePoints(eqx.Module):
    """What `tdstar.conjugate_points` returns: the Jacobi fields along an extremal,
    the test function, the conjugate times and the verdict.

    **Attributes:**

    - `ts`: the times of the fields below, shape `(k,)`.
    - `zs`: the extremal's states there, shape `(k, 2 (nq + ny))`.
    - `jacobi`: the Jacobi fields, shape `(k, 2 (nq + ny), nq + ny)`: column `j` at
        `ts[i]` is `d z(t) / d u_j`, `u` the start's unknowns (the costate of a fixed
        component, the state of a free one).
    - `sigma_min`: the test function, the smallest singular value of the `(q, y)` block
        of the fields after orthonormalising them (a number in `[0, 1]`, the cosine of
        the largest principal angle between their span and the `(q, y)` plane; zero
        exactly at a conjugate time, and at `t0` for a fixed start).
    - `det`: the determinant of the `(q, y)` block over the product of the fields'
        norms (in `[-1, 1]`; it changes sign at a conjugate time of odd multiplicity).
    - `det_sign`: its sign.
    - `conjugate_times`: the conjugate (focal, for a partly free start) times found on
        `(t0, t1]`, increasing, located to round-off; empty if none, and empty where
        the test does not apply (`applies`).
    - `legendre`: whether the strong Legendre condition holds at every `ts` (and
        every step point of the search grid): the smallest eigenvalue of the Hessian
        below is positive, above `1e-12` of the largest in size.
    - `legendre_min_eigenvalue`: the smallest eigenvalue met: of the cost's Hessian
        in `u` for a BVP built from a `tdstar.OptimalControlProblem`, else of
        `d^2 H / dpy^2`.
    - `locally_optimal`: `True` for `legendre`, no conjugate time on `(t0, t1]` and
        every flow successful: the extremal is a strict local minimum for fixed ends
        (for a partly free end, see docs/second_order.md). `False` for a conjugate
        time, a violated Legendre condition (a negative eigenvalue: no minimum), or
        a failed flow (no verdict). `None` where the test does not apply: no claim
        either way.
    - `result`: a `tdstar.RESULTS` item, the first failure of the flows.
    - `applies`: whether the test's hypotheses hold and its flows succeeded, so that
        its verdict means something: `False` for a degenerate Legendre condition (the
        Hessian above singular somewhere along the extremal: its smallest eigenvalue
        within `1e-12` of its largest in size, as for a kinematic problem carried
        with a dummy velocity), for degenerate Jacobi fields (`sigma_min` below
        `1e-9` at every point of `(t0, t1]`: a direction of `(q, y)` that no field
        moves), and where a flow failed. No conjugate times are then located.
    - `verdict`: the verdict in words, with its reason (why the test does not apply,
        the first conjugate time, the failing eigenvalue).
    """

    ts: Float[Array, " k"]
    zs: Float[Array, "k n2"]
    jacobi: Float[Array, "k n2 n"]
    sigma_min: Float[Array, " k"]
    det: Float[Array, " k"]
    det_sign: Float[Array, " k"]
    conjugate_times: Float[Array, " m"]
    legendre: Bool[Array, ""]
    legendre_min_eigenvalue: Float[Array, ""]
    locally_optimal: Bool[Array, ""] | None
    result: RESULTS
    applies: Bool[Array, ""] | None = None
    verdict: str = eqx.field(static=True, default="")


# ---------------------------------------------------------------------------------
# Jacobi fields by forward-mode differentiation of the discrete flow.
# ---------------------------------------------------------------------------------


def _push(integrator, ham, z, J, a, b, args, steps, integrand=None):
    """The flow over `[a, b]` from `z` and its derivative applied to the fields `J`:
    `n` tangents (a `jacfwd` over the fields' coefficients), not the full `2n`; with
    the quadrature of `integrand` over the piece (undifferentiated)."""

    def f(u):
        z1, result, quad = integrator.segment(ham, z + J @ u, a, b, args, steps,
                                              integrand)
        return z1, (z1, result, quad)

    dz, (z1, result, quad) = jax.jacfwd(f, has_aux=True)(jnp.zeros(J.shape[1],
                                                                    J.dtype))
    return z1, dz, result, quad


def _jacobi_grid(ham, integrator, node_ts, nodes, args, E, per_segment: int,
                 sub_steps, integrand=None):
    """Fields on the step points: each shooting segment from its own node (`nodes`,
    the `segments` left node states, at `node_ts`, as the shooting solve flowed them),
    in `per_segment` pieces of `sub_steps` steps (for a fixed-step integrator, one of
    the solve's own steps each), the fields carried from segment to segment.

    Returns `(ts, zs, Js, segment_results, quads)`: the grid's times, states and
    fields (the start's included), each segment's own result, and each segment's
    quadrature of `integrand` (zeros without one). At a converged solution the
    segments' last states are the shooting solve's segment ends, so that one pass
    gives the final pass's residual and cost and the fields.
    """
    if isinstance(integrator, AbstractFixedStep) and sub_steps == 1:
        return _jacobi_steps(ham, integrator, node_ts, nodes, args, E, per_segment,
                             integrand)
    fractions = jnp.arange(per_segment + 1) / per_segment
    zero = jnp.zeros((), nodes.dtype)

    def one_segment(J, k):
        a, b = node_ts[k], node_ts[k + 1]
        sub = a + (b - a) * fractions

        def one_piece(carry, i):
            z, J, result, quad = carry
            z1, J1, piece, q = _push(integrator, ham, z, J, sub[i], sub[i + 1],
                                     args, sub_steps, integrand)
            result = first_failure(result, piece)
            return (z1, J1, result, quad + q), (z1, J1)

        init = (nodes[k], J, RESULTS.successful, zero)
        (_, J_end, result, quad), (zs, Js) = jax.lax.scan(
            one_piece, init, jnp.arange(per_segment)
        )
        return J_end, (zs, Js, result, quad)

    _, (zs, Js, results, quads) = jax.lax.scan(one_segment, E,
                                               jnp.arange(nodes.shape[0]))
    return _stacked(node_ts, nodes, E, per_segment, zs, Js, results, quads)


def _jacobi_steps(ham, integrator, node_ts, nodes, args, E, per_segment, integrand):
    """`_jacobi_grid` on a fixed-step integrator's own steps. Each segment's
    fundamental matrix at its step points, `Phi_k(t) = d z(t) / d z(t_k)`, comes from
    `2n` tangents pushed through all the segments at once (`block_jacobian`, the
    shooting Jacobian's own mechanism: for a `lockstep` integrator one loop of
    `per_segment` iterations over every segment), the flows in `step_states`' same
    loops as the solve's; then the fields are chained, `J(t) = Phi_k(t) J(t_k)`.
    Differentiating the steps one after another instead (64 sequential steps with the
    tangents, as `jax.jacfwd` of the whole flow does) costs about a flow with its full
    Jacobian whatever the number of fields: per step, the kernels and not their
    width set the time on a CPU."""

    def flows(x, _):
        zs, results, quads = integrator.step_states(
            ham, x, node_ts[:-1], node_ts[1:], args, per_segment, integrand)
        return zs, (zs, results, quads)

    _, Phi, (zs, results, quads) = block_jacobian(
        flows, nodes, jnp.zeros((0,), nodes.dtype), has_aux=True)
    results = jax.vmap(mark_nonfinite)(results, Phi)

    def chain(J, Phi_k):
        return Phi_k[-1] @ J, Phi_k @ J

    _, Js = jax.lax.scan(chain, E, Phi)
    return _stacked(node_ts, nodes, E, per_segment, zs, Js, results, quads)


def _stacked(node_ts, nodes, E, per_segment, zs, Js, results, quads):
    """The grid's arrays with the start prepended, segments' pieces concatenated."""
    n2, n = E.shape
    fractions = jnp.arange(1, per_segment + 1) / per_segment
    ts = node_ts[:-1, None] + (node_ts[1:] - node_ts[:-1])[:, None] * fractions[None]
    ts = jnp.concatenate([node_ts[:1], ts.reshape(-1)])
    zs = jnp.concatenate([nodes[:1], zs.reshape(-1, n2)])
    Js = jnp.concatenate([E[None], Js.reshape(-1, n2, n)])
    return ts, zs, Js, results, quads


def _fields_at(sol, args, grid, t, sub_steps, left=None):
    """State and fields at `t`: one partial piece from the step point on its left
    (or from the step point `left`), so that the fields are continuous in `t` and
    equal to the grid's at its points."""
    grid_ts, grid_zs, grid_Js = grid
    if left is None:
        left = jnp.clip(jnp.searchsorted(grid_ts, t, side="right") - 1, 0,
                        grid_ts.shape[0] - 2)
    a = grid_ts[left]
    z, J, result, _ = _push(sol.integrator, sol.hamiltonian, grid_zs[left],
                            grid_Js[left], a, t, args, sub_steps)
    at_point = t == a  # a zero-length piece: the grid's own values
    z = jnp.where(at_point, grid_zs[left], z)
    J = jnp.where(at_point, grid_Js[left], J)
    result = RESULTS.where(at_point, RESULTS.successful, result)
    return z, J, result


def _test_function(J, n):
    """`(det, sigma_min)` of the `(q, y)` block of the fields `J` (shape `(2n, n)`).

    Both are invariant under a change of basis of the fields' span up to the sign of
    `det` (the unknowns have different units): `det` is divided by the product of the
    columns' norms (Hadamard: `|det| <= 1`), `sigma_min` is taken after
    orthonormalising the columns.
    """
    norms = jnp.linalg.norm(J, axis=0)
    det = jnp.linalg.det(J[:n] / norms[None, :])
    Q, _ = jnp.linalg.qr(J)
    sigma = jnp.linalg.svd(Q[:n], compute_uv=False)
    return det, sigma[-1]


# One compiled program for the grid and one for given times, each with its test
# function and Legendre eigenvalues: a handful of small dispatches would cost more
# than the arithmetic.


def jacobi_analysis(problem, ham, integrator, node_ts, nodes, args, E,
                    per_segment: int, sub_steps, integrand=None):
    """The fields on the grid with their test function and Legendre eigenvalues (see
    `_jacobi_grid`); returns `(grid, segment_results, quads)` with `grid` the tuple
    `(ts, zs, Js, det, det_sign, sigma_min, min_eigenvalue, legendre_ratio,
    result)` (`legendre_ratio` the smallest over the points of the smallest Legendre
    eigenvalue over the largest in size: `verdict.legendre_eigenvalues`) that
    `conjugate_verdict` reads. Traced: `tdstar.solve(..., check_second_order=True)`
    runs it in its final pass, in place of the flows it would otherwise make again."""
    n = ham.nq + ham.ny
    ts, zs, Js, results, quads = _jacobi_grid(ham, integrator, node_ts, nodes, args,
                                              E, per_segment, sub_steps, integrand)
    det, sigma = jax.vmap(lambda J: _test_function(J, n))(Js)
    eig, ratio = legendre_eigenvalues(problem, ham, zs, args)
    grid = (ts, zs, Js, det, jnp.sign(det), sigma, jnp.min(eig), jnp.min(ratio),
            first_failure_among(results))
    return grid, results, quads


@persistent_jit
def _analyse_grid(problem, sol, args, E, per_segment, sub_steps):
    grid, _, _ = jacobi_analysis(problem, sol.hamiltonian, sol.integrator, sol.ts,
                                 sol.zs[:-1], args, E, per_segment, sub_steps)
    return grid, nothing_to_search(grid)


@persistent_jit
def _analyse_at(problem, sol, args, grid, ts, sub_steps):
    n = sol.hamiltonian.nq + sol.hamiltonian.ny
    zs, Js, results = jax.vmap(
        lambda t: _fields_at(sol, args, grid, t, sub_steps)
    )(ts)
    det, sigma = jax.vmap(lambda J: _test_function(J, n))(Js)
    result = first_failure_among(results)
    eig, ratio = legendre_eigenvalues(problem, sol.hamiltonian, zs, args)
    return zs, Js, det, jnp.sign(det), sigma, jnp.min(eig), jnp.min(ratio), result


# Root finding on the test function within one step, from its left step point. The
# determinant crosses zero linearly at a conjugate time of odd multiplicity: Illinois
# regula falsi (superlinear, always bracketing) to a bracket of a few ulps. At an even
# multiplicity it touches zero without a sign change; there `sigma_min` has a V-shaped
# zero and golden-section search on it finds the minimum. Each loop evaluates the test
# function in one place only (the ends' values come in, golden section's first two
# points are its first two iterations): every copy of the integrator's step with its
# derivatives in a program is compiled anew, and each is costly to compile.
_MAX_ITERATIONS = 200


def _narrow(lo, hi):
    return hi - lo > 4 * jnp.finfo(lo.dtype).eps * jnp.maximum(jnp.abs(lo), jnp.abs(hi))


@persistent_jit
def _refine_sign_change(sol, args, grid, left, lo, hi, flo, fhi, sub_steps):
    n = sol.hamiltonian.nq + sol.hamiltonian.ny

    def cond(c):
        lo, hi, flo, fhi, side, it = c
        return _narrow(lo, hi) & (it < _MAX_ITERATIONS) & (flo != 0) & (fhi != 0)

    def body(c):
        lo, hi, flo, fhi, side, it = c
        t = (lo * fhi - hi * flo) / (fhi - flo)
        # Safeguard: bisect if regula falsi leaves the open bracket (round-off).
        t = jnp.where((t > lo) & (t < hi), t, (lo + hi) / 2)
        _, J, _ = _fields_at(sol, args, grid, t, sub_steps, left)
        ft = _test_function(J, n)[0]
        left_moves = jnp.sign(ft) == jnp.sign(flo)
        # Illinois: halve the value kept at the end that stays twice in a row.
        new_lo = jnp.where(left_moves, t, lo)
        new_hi = jnp.where(left_moves, hi, t)
        new_flo = jnp.where(left_moves, ft, jnp.where(side == -1, flo / 2, flo))
        new_fhi = jnp.where(left_moves, jnp.where(side == 1, fhi / 2, fhi), ft)
        new_side = jnp.where(left_moves, 1, -1)
        return new_lo, new_hi, new_flo, new_fhi, new_side, it + 1

    init = (lo, hi, flo, fhi, jnp.asarray(0), jnp.asarray(0))
    lo, hi, flo, fhi, _, _ = jax.lax.while_loop(cond, body, init)
    # A bracket of a few ulps: its midpoint; an exact zero at an end: that end.
    return jnp.where(flo == 0, lo, jnp.where(fhi == 0, hi, (lo + hi) / 2))


_GOLDEN = (np.sqrt(5.0) - 1) / 2


@persistent_jit
def _refine_touch(sol, args, grid, left, lo, hi, sub_steps):
    """Golden-section search for the minimum of `sigma_min` on `[lo, hi]`; returns the
    best point and its value."""
    n = sol.hamiltonian.nq + sol.hamiltonian.ny

    def cond(c):
        lo, hi, *_, it = c
        return (it < 2) | (_narrow(lo, hi) & (it < _MAX_ITERATIONS))

    def body(c):
        lo, hi, x1, f1, x2, f2, it = c
        # Iterations 0 and 1 evaluate the two first interior points.
        keep_left = (f1 < f2) & (it >= 2)
        shrink = it >= 2
        new_lo = jnp.where(shrink & ~keep_left, x1, lo)
        new_hi = jnp.where(shrink & keep_left, x2, hi)
        x = jnp.where(
            it == 0, x1, jnp.where(it == 1, x2, jnp.where(
                keep_left, new_hi - _GOLDEN * (new_hi - new_lo),
                new_lo + _GOLDEN * (new_hi - new_lo))))
        _, J, _ = _fields_at(sol, args, grid, x, sub_steps, left)
        fx = _test_function(J, n)[1]
        x1, f1, x2, f2 = (
            jnp.where(it == 0, x, jnp.where(it == 1, x1, jnp.where(keep_left, x, x2))),
            jnp.where(it == 0, fx, jnp.where(it == 1, f1, jnp.where(keep_left, fx,
                                                                     f2))),
            jnp.where(it == 0, x2, jnp.where(it == 1, x, jnp.where(keep_left, x1, x))),
            jnp.where(it == 0, f2, jnp.where(it == 1, fx, jnp.where(keep_left, f1,
                                                                     fx))),
        )
        return new_lo, new_hi, x1, f1, x2, f2, it + 1

    x1, x2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    inf = jnp.asarray(jnp.inf, lo.dtype)
    init = (lo, hi, x1, inf, x2, inf, jnp.asarray(0))
    lo, hi, x1, f1, x2, f2, _ = jax.lax.while_loop(cond, body, init)
    return jnp.where(f1 < f2, x1, x2), jnp.minimum(f1, f2)


# A grid minimum of sigma is searched when at most this fraction of its larger
# neighbour (1/3 for an exact V on a uniform grid, with a margin for curvature).
TOUCH_CANDIDATE = 0.5


# ---------------------------------------------------------------------------------
# The entry point.
# ---------------------------------------------------------------------------------


def _check_inputs(bvp, sol, ts):
    check_x64("tdstar.conjugate_points")
    check_instance("bvp", bvp, BVP, "tdstar.BVP")
    check_instance("sol", sol, Solution, "tdstar.Solution")
    if is_traced(sol) or is_traced(bvp):
        raise ValueError(
            "`tdstar.conjugate_points` locates the conjugate times with a number of "
            "root finds known only from the values, and returns them as an array of "
            "that length: call it outside `jax.jit` and `jax.vmap`."
        )
    if sol.zs.ndim != 2:
        raise ValueError(
            "`sol` must be one Solution, not a batch (a sweep's): index it first, "
            f"e.g. `jax.tree.map(lambda x: x[i], sols)`; its `zs` has shape "
            f"{sol.zs.shape}."
        )
    if not bool(np.asarray(sol.converged)):
        raise ValueError(
            "conjugate points of a non-converged Solution are meaningless: the "
            "second-order test is about an extremal, and this one failed with: "
            f"{RESULTS[sol.result]}"
        )
    if sol.hamiltonian is None or sol.integrator is None:
        raise ValueError(
            "`sol` has no Hamiltonian (it was loaded with `tdstar.load(path)`): load "
            "it with `tdstar.load(path, hamiltonian)`."
        )
    ham = bvp.hamiltonian
    if sol.zs.shape[1] != ham.size or (sol.hamiltonian.nq, sol.hamiltonian.ny) != (
            ham.nq, ham.ny):
        raise ValueError(
            f"`sol` does not match `bvp`: its states have size {sol.zs.shape[1]} "
            f"(nq={sol.hamiltonian.nq}, ny={sol.hamiltonian.ny}), the BVP's "
            f"{ham.size} (nq={ham.nq}, ny={ham.ny})."
        )
    if not _same_tree(sol.hamiltonian, ham):
        raise ValueError(
            "`sol` does not match `bvp`: it was solved for another Hamiltonian. Pass "
            "the BVP that `tdstar.solve` was given."
        )
    check_second_order_bvp(bvp, "`tdstar.conjugate_points`")
    # One transfer each, then numpy (indexing device arrays one by one dispatches).
    t0, t1 = float(bvp.t0), float(bvp.t1)
    sol_ts = np.asarray(sol.ts)
    scale = max(1.0, abs(t0), abs(t1))
    if abs(sol_ts[0] - t0) > 1e-12 * scale or abs(sol_ts[-1] - t1) > 1e-12 * scale:
        raise ValueError(
            f"`sol` does not match `bvp`: it runs over [{sol_ts[0]}, "
            f"{sol_ts[-1]}], the BVP over [{t0}, {t1}]."
        )
    # The start's conditions, at the solution's first node: another BVP's solution
    # of the same Hamiltonian and interval is caught here.
    mask = bvp.start._masks(ham.nq, ham.ny, "start")
    values = np.concatenate([
        np.zeros(k) if v is None else np.asarray(v)
        for v, k in ((bvp.start.q, ham.nq), (bvp.start.y, ham.ny))
    ])
    z0 = np.asarray(sol.zs)[0]
    n = ham.nq + ham.ny
    gap = np.concatenate([(z0[:n] - values)[mask], z0[n:][~mask]])
    if gap.size and np.max(np.abs(gap)) > _START_TOLERANCE * max(1.0, np.max(
            np.abs(z0))):
        raise ValueError(
            "`sol` does not match `bvp`: its first state does not satisfy "
            f"`bvp.start` (off by {np.max(np.abs(gap)):.3e}; fixed components must "
            "have their values, free ones a zero costate)."
        )
    if ts is not None:
        ts = check_float("ts", ts)
        if ts.ndim != 1 or ts.size == 0:
            raise ValueError(
                f"`ts` must be a non-empty 1-D array; got shape {ts.shape}."
            )
        ts_np = np.asarray(ts)
        if not np.all(np.isfinite(ts_np)) or np.any(np.diff(ts_np) < 0) or (
                ts_np[0] < t0 - 1e-12 * scale) or ts_np[-1] > t1 + 1e-12 * scale:
            raise ValueError(
                f"`ts` must be finite, non-decreasing and inside [t0, t1] = [{t0}, "
                f"{t1}]; got values from {ts_np.min()} to {ts_np.max()}."
            )
        ts = jnp.clip(ts, t0, t1)
    return ts


# How far a converged solution's start may be from `bvp.start` (relative): far above
# a solve's residual (~1e-14), far below a mismatch.
_START_TOLERANCE = 1e-6
DEFAULT_PIECES = 8


def check_second_order_bvp(bvp: BVP, who: str) -> None:
    """What the second-order test needs of the BVP, for `tdstar.conjugate_points` and
    `tdstar.solve(..., check_second_order=True)` alike (`who` names the caller)."""
    if bvp.free_time:
        raise ValueError(
            f"{who} with a free final time: the conjugate-point test here is that of "
            "a fixed horizon. Pass the fixed-horizon BVP, `tdstar.BVP(h, t0, "
            "float(sol.t1), start, end)`, to `tdstar.conjugate_points`: a conjugate "
            "time on it means the extremal is not a minimum for the free-time problem "
            "either (the converse does not hold)."
        )
    if bvp.terminal_cost is not None:
        raise ValueError(
            f"{who} with a `terminal_cost`: the Jacobi fields' end condition would "
            "need its Hessian, which the conjugate-point test here does not take."
        )
    if bvp.start is None:
        raise ValueError(
            f"{who} needs `bvp.start`, which is None: the Jacobi fields start from the "
            "start's free directions (its costates, and the states it leaves free), "
            "so the start must be a `tdstar.Fixed`, not conditions in `bc`."
        )


def _same_tree(a, b) -> bool:
    """`eqx.tree_equal` on concrete values, with numpy comparisons (no dispatch)."""
    if a is b:
        return True
    leaves_a, tree_a = jax.tree_util.tree_flatten(a)
    leaves_b, tree_b = jax.tree_util.tree_flatten(b)
    return tree_a == tree_b and all(
        np.shape(x) == np.shape(y) and np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(leaves_a, leaves_b)
    )  # per segment, for an adaptive integrator (no steps to follow)


def conjugate_points(
    bvp: BVP, sol: Solution, args: Args = None, *, ts=None
) -> ConjugatePoints:
    """The second-order test of an extremal: Jacobi fields, conjugate times, verdict.

    The Jacobi fields are the derivatives of the flow `z(t) = Phi_t(z(t0))` with
    respect to the start's unknowns: for each fixed component of `(q, y)` at `t0` its
    costate, for each component left free (`tdstar.Fixed(free_q=..., free_y=...)`) the
    state itself, its costate held at zero (the fields of the focal-point test). They
    are computed by forward-mode differentiation of `sol`'s own discrete flow (its
    integrator and steps, each shooting segment from its node), so that at the nodes
    they are the derivatives that the shooting Jacobian is built from. The test
    function is the smallest singular value of their `(q, y)` block (after
    orthonormalisation), with the sign of its determinant; a conjugate time is a zero
    of that determinant on `(t0, t1]`. It is bracketed on the integrator's step points
    (and `ts`) and located to round-off by root finding on the fields flowed from the
    step point on its left: Illinois regula falsi where the determinant changes sign,
    golden-section search on `sigma_min` where it touches zero (an even multiplicity).
    The strong Legendre condition is checked at the same points. Where the test's
    hypotheses fail (a Legendre Hessian singular along the extremal, as for a
    kinematic problem carried with a dummy velocity, or Jacobi fields whose `(q, y)`
    block is singular at every time) the test does not apply: `applies` is `False`,
    `locally_optimal` is `None`, no conjugate times are located, and `verdict` says
    why. docs/second_order.md has the theory.

    **Arguments:**

    - `bvp`: the `tdstar.BVP` that `sol` solves (its `start` must be a `tdstar.Fixed`).
    - `sol`: a converged `tdstar.Solution` of it, as `tdstar.solve` returns it.
    - `args`: the parameters; `None` (default) takes `sol.args`.
    - `ts`: the times at which to report the fields and the test function (a 1-D
        non-decreasing array in `[t0, t1]`); default: the integrator's step points
        (for a fixed-step integrator `segments * steps + 1` points; for an adaptive
        one, 8 per segment). Given times also join the search grid.

    **Returns:** a `tdstar.ConjugatePoints`, whose `verdict` reads the outcome in
    words.

    **Raises:** `ValueError` for a non-converged `sol`, a `sol` that does not match
    `bvp` (another Hamiltonian, state size or interval), a batch of solutions, a `sol`
    without its Hamiltonian, a `bvp` without a `Fixed` start, malformed `ts`, or a
    call under `jax.jit`.
    """
    ts = _check_inputs(bvp, sol, ts)
    if args is None:
        args = sol.args
    args = traced_args(args)
    E = _start_directions(bvp)
    per_segment, sub_steps = grid_spacing(sol.steps)
    grid, quiet = _analyse_grid(bvp.problem, sol, args, E, per_segment, sub_steps)
    return conjugate_verdict(bvp, sol, args, grid, quiet, sub_steps, ts)


def grid_spacing(steps):
    """`(per_segment, sub_steps)` of the grid for a solve's `steps`: a fixed-step
    integrator's own steps, else `DEFAULT_PIECES` pieces of adaptive steps."""
    return (DEFAULT_PIECES, None) if steps is None else (steps, 1)


def conjugate_verdict(bvp, sol, args, grid, quiet, sub_steps,
                      ts=None) -> ConjugatePoints:
    """From `jacobi_analysis`'s grid (on the device) to the `ConjugatePoints`: the
    fields at `ts` if given, the search for conjugate times on the host (a root find
    only where the grid brackets one, and only where the test applies), the verdict
    (`verdict.second_order_verdict`). `quiet` is the compiled
    `nothing_to_search(grid)`: when it holds and no `ts` are asked for (the usual
    case), the host reads four scalars and locates nothing. Shared by
    `tdstar.conjugate_points` and `tdstar.solve(..., check_second_order=True)`."""
    (grid_ts, grid_zs, grid_Js, grid_det, grid_sign, grid_sigma, min_eig, ratio,
     result) = grid
    fields = (grid_ts, grid_zs, grid_Js)
    from_problem = bvp.problem is not None
    if ts is None:
        quiet, host_eig, host_ratio, code = jax.device_get(
            (quiet, min_eig, ratio, result_code(result)))
        if quiet:
            # Nothing to search: no candidate, and `sigma_min` not small at t1, so
            # the fields are not degenerate either.
            verdict = second_order_verdict(host_eig, host_ratio, _flows_ok(code),
                                           from_problem, None, None, _no_times)
            return _points(grid_ts, grid_zs, grid_Js, grid_sigma, grid_det,
                           grid_sign, min_eig, result, verdict)
    # What the search and the verdict read, in one transfer to the host.
    host_ts, host_det, host_sigma, host_eig, host_ratio, code = jax.device_get(
        (grid_ts, grid_det, grid_sigma, min_eig, ratio, result_code(result))
    )
    if ts is None:
        ts, zs, Js, det, sign, sigma = (grid_ts, grid_zs, grid_Js, grid_det,
                                        grid_sign, grid_sigma)
    else:
        zs, Js, det, sign, sigma, at_eig, at_ratio, at_result = _analyse_at(
            bvp.problem, sol, args, fields, ts, sub_steps
        )
        result = first_failure(result, at_result)
        min_eig = jnp.minimum(min_eig, at_eig)
        at_ts, at_det, at_sigma, at_eig, at_ratio, code = jax.device_get(
            (ts, det, sigma, at_eig, at_ratio, result_code(result)))
        host_eig, host_ratio = min(host_eig, at_eig), min(host_ratio, at_ratio)
        order = np.argsort(np.concatenate([host_ts, at_ts]), kind="stable")
        host_ts = np.concatenate([host_ts, at_ts])[order]
        host_det = np.concatenate([host_det, at_det])[order]
        host_sigma = np.concatenate([host_sigma, at_sigma])[order]
    verdict = second_order_verdict(
        host_eig, host_ratio, _flows_ok(code), from_problem, host_ts, host_sigma,
        lambda: _conjugate_times(sol, args, fields, host_ts, host_det, host_sigma,
                                 sub_steps))
    return _points(ts, zs, Js, sigma, det, sign, min_eig, result, verdict)


def _points(ts, zs, Js, sigma, det, sign, min_eig, result, verdict):
    """The `ConjugatePoints` with the host's `verdict` (a `verdict.Verdict`)."""
    if verdict.times.size == 0:
        times = _no_times()
    else:
        times = jax.device_put(verdict.times)
    optimal = (None if verdict.locally_optimal is None
               else _device_bool(verdict.locally_optimal))
    return ConjugatePoints(
        ts=ts, zs=zs, jacobi=Js, sigma_min=sigma, det=det, det_sign=sign,
        conjugate_times=times, legendre=_device_bool(verdict.legendre),
        legendre_min_eigenvalue=min_eig, locally_optimal=optimal, result=result,
        applies=_device_bool(verdict.applies), verdict=verdict.text,
    )


def _flows_ok(code) -> bool:
    """Whether the host's result `code` is `successful`'s."""
    return int(code) == int(np.asarray(result_code(RESULTS.successful)))


# Device arrays are immutable, so every quiet verdict can share the same ones (made
# on first use, not at import: that would start the backend).
@ft.cache
def _no_times():
    return jnp.zeros((0,))


@ft.cache
def _device_bool(value: bool):
    return jnp.asarray(value)


def _start_directions(bvp) -> np.ndarray:
    """`d embed_start / d unknowns`, shape `(2n, n)`: for a fixed component of the
    start the unit vector of its costate, for a free one that of its state."""
    ham = bvp.hamiltonian
    n = ham.nq + ham.ny
    mask = bvp.start._masks(ham.nq, ham.ny, "start")
    E = np.zeros((2 * n, n))
    for i in range(n):
        E[n + i if mask[i] else i, i] = 1.0
    return E


def _brackets(ts, det, sigma, xp):
    """The grid's candidates for conjugate times, in numpy (`xp = np`, on the host)
    or traced (`xp = jnp`, the compiled program's flag that there is nothing to
    search): `(zeros, changes, touches, at_end)`, boolean masks over the grid's
    intervals `[ts[i], ts[i + 1]]` (exact zeros of `det` at their right end, sign
    changes inside), over its interior points (V-shaped minima of `sigma` with no
    sign change of `det` around them: possible zeros of even multiplicity), and
    whether `sigma` is below `TOUCH_TOLERANCE` at `t1`.

    Touching zeros: near one `sigma` is |t - t*| times a slope, so on a uniform grid
    the point nearest t* is at most 1/3 of its neighbour on the same arm; a smooth
    minimum on a fine grid is close to its neighbours and is not searched."""
    forward = ts[1:] > ts[:-1]
    zeros = forward & (det[1:] == 0)
    changes = forward & (det[:-1] * det[1:] < 0)
    left, mid, right = sigma[:-2], sigma[1:-1], sigma[2:]
    dl, dm, dr = det[:-2], det[1:-1], det[2:]
    touches = ((mid <= left) & (mid <= right)
               & (mid <= TOUCH_CANDIDATE * xp.maximum(left, right))
               & ~(dl * dm < 0) & ~(dm * dr < 0) & (dm != 0))
    return zeros, changes, touches, sigma[-1] < TOUCH_TOLERANCE


def nothing_to_search(grid):
    """Traced: no candidate for a conjugate time on the grid (`_brackets`), so that
    the host need not read the test function at all."""
    ts, _, _, det, _, sigma, _, _, _ = grid
    zeros, changes, touches, at_end = _brackets(ts, det, sigma, jnp)
    return ~(jnp.any(zeros) | jnp.any(changes) | jnp.any(touches) | at_end)


def _conjugate_times(sol, args, grid, ts, det, sigma, sub_steps):
    """Bracket the zeros of `det` (sign changes, exact zeros) and the touching minima
    of `sigma` on the sorted search grid `ts` over `(t0, t1]` (`_brackets`), and
    locate each."""
    grid_ts = np.asarray(grid[0])

    def left_step_point(a):
        return jnp.asarray(
            np.clip(np.searchsorted(grid_ts, a, side="right") - 1, 0,
                    grid_ts.size - 2)
        )

    times = []
    # Vectorised candidate search (a Python loop over every grid interval would cost
    # more than the test's arithmetic); the loops below run over candidates only.
    zeros, changes, touches, at_end = _brackets(ts, det, sigma, np)
    a, b = ts[:-1], ts[1:]
    for i in np.flatnonzero(zeros):
        times.append(float(b[i]))
    for i in np.flatnonzero(changes):
        # a and b lie in one step: refine from the step point left of a.
        t = _refine_sign_change(sol, args, grid, left_step_point(a[i]),
                                jnp.asarray(a[i]), jnp.asarray(b[i]),
                                jnp.asarray(det[i]), jnp.asarray(det[i + 1]),
                                sub_steps)
        times.append(float(t))
    # Touching zeros, refined on the two steps around the grid's minimum.
    for i in np.flatnonzero(touches) + 1:
        best = None
        for lo, hi in ((ts[i - 1], ts[i]), (ts[i], ts[i + 1])):
            if hi <= lo:
                continue
            t, s = _refine_touch(sol, args, grid, left_step_point(lo),
                                 jnp.asarray(lo), jnp.asarray(hi), sub_steps)
            if best is None or float(s) < best[1]:
                best = (float(t), float(s))
        if best is not None and best[1] < TOUCH_TOLERANCE:
            times.append(best[0])
    # At t1 itself, a touching zero is at the end of the grid.
    if at_end and not any(
            abs(t - ts[-1]) <= 1e-12 * max(1.0, abs(ts[-1])) for t in times):
        times.append(float(ts[-1]))
    return np.unique(np.asarray(times, dtype=float))
