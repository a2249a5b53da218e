"""The paper's discrete variational problem on D_d^(2) (section 6) as a direct solver.

Nodes `t_k = t0 + k h`, `k = 0..N`, `h = (t1 - t0) / N`; unknowns `x_k = (q_k, y_k)`
on D. The discrete second-order bundle D_d^(2) is cut out by the midpoint constraint

    c_k = q_{k+1} - q_k - h rho(qbar_k) ybar_k = 0,   qbar_k = (q_k + q_{k+1}) / 2,
                                                      ybar_k = (y_k + y_{k+1}) / 2

(the paper prints `rho((q_0 + q_0) / 2)`: a misprint for the midpoint, see
docs/errata.md), and the discrete Lagrangian is

    L_d(x_k, x_{k+1}) = h L(qbar_k, ybar_k, (y_{k+1} - y_k) / h)

with `L` the Lagrangian on D^(2) of equation (lagrangiancontrol). `direct` minimises
`sum_k L_d` subject to the `c_k` and the boundary conditions of the BVP's
`tdstar.Fixed` ends.

The discrete costates (derivation; docs/direct.md has it at more length). With
multipliers `mu_k` (one `nq`-vector per interval), the Lagrangian of the constrained
problem is `sum_k l_k(x_k, x_{k+1}, mu_k)`, `l_k = L_d + mu_k . c_k`. Its stationarity
in an interior `x_k` reads

    D_2 l_{k-1}(x_{k-1}, x_k) + D_1 l_k(x_k, x_{k+1}) = 0,

which says that the two discrete Legendre transforms of the augmented discrete
Lagrangian agree at node k:

    p_k := -D_1 l_k(x_k, x_{k+1}, mu_k) = D_2 l_{k-1}(x_{k-1}, x_k, mu_{k-1}).

This `p_k = (pq_k, py_k)` is the costate at node k. Written out, with
`f = rho(q) y`, `py_k = dL/dydot - (h/2) dL/dy + (h/2) rho^T mu_k` and
`pq_k = mu_k - (h/2) dL/dq + (h/2) (df/dq)^T mu_k`: to O(h), `pq = mu` (the
multiplier of `qdot - rho y` in the paper's extended Lagrangian, eqELmulti, which
section 4.4 identifies with `pq`) and `py = dL/dydot` (the Legendre transform of
section 4.3), the costates of `tdstar.solve`'s Hamiltonian `H = py ydot + pq rho y -
L`. At the ends the same formulas hold with the one-sided transform (`p_0 = -D_1 l_0`,
`p_N = D_2 l_{N-1}`); there the stationarity in a free component says that its
costate is zero (the transversality condition of `tdstar.Fixed`), and a fixed
component's costate is the multiplier of its boundary condition. The map
`(x_k, p_k) -> (x_{k+1}, p_{k+1})` is the discrete Hamiltonian map of `L_d` with the
constraint. The transcription is the implicit midpoint rule on the control system
`(q, y)' = (rho(q) y, v)` with `v = ydot` constant per interval and midpoint
quadrature of the cost; the midpoint rule being a symplectic Runge-Kutta method
(Hager 2000; Sanz-Serna 2016), these optimality conditions are the implicit midpoint
rule (`tdstar.GaussLegendre(1)`) on Hamilton's equations: direct and midpoint shooting
on the same grid give the same extremal (tests/test_direct.py, to 1e-10).

Higher order (beyond the paper): s-stage Gauss collocation on D (`integrator=
tdstar.GaussLegendre(s)`). Each interval has its own unknowns `z_k = (K, W)`, the stage
slopes of q and of y (`W_i` the stage control), with stage values `Q_i = q_k + h
sum_j a_ij K_j`, `Y_i = y_k + h sum_j a_ij W_j`; its constraints are the collocation
conditions `h (K_i - rho(Q_i) Y_i)` and the continuity `x_{k+1} - x_k - h sum_i b_i
(K_i, W_i)`, and `L_d = h sum_i b_i L(Q_i, Y_i, W_i)`. The interval block of the
unknowns is `(z_k, mu_k)` (for the midpoint rule `z_k` is empty), and everything
below runs on it unchanged. Gauss being symplectic, Hager's adjoint scheme is Gauss
again: the KKT conditions are `tdstar.GaussLegendre(s)` on Hamilton's equations,
with the same costates `p_k = -D_1 l_k` (here the continuity multipliers), so
that direct and GaussLegendre(s) shooting on the same grid agree (tests/
test_direct.py, to 1e-10) and the cost converges at order 2s (docs/direct.md).

The solver (one documented solver, written here because no optimistix solver handles
equality constraints): Newton's method on the KKT system (exact Hessian of the
Lagrangian by autodiff), the Hessian's inertia corrected as in IPOPT (Wachter and
Biegler 2006, section 3.1: add `delta I` to the primal block until the KKT matrix has
exactly as many negative eigenvalues as constraints, so that the step is a descent
direction on the tangent space of the constraints), globalised by backtracking on the
augmented Lagrangian merit function `f + mu.c + (r/2) |c|^2` in the primal and dual
variables together (smooth, so no Maratos effect; its penalty `r` is raised to make
every step a descent direction), with a step limit that grows (the first trial step
of iteration k moves no component by more than `0.1 2^k (1 + |X|)`, SNOPT's "major
step limit" made to expire), so that the first wild Newton steps from a crude guess
cannot jump across a barrier of the cost to another optimum. The KKT matrix is block
tridiagonal in the node ordering `w_k = (mu_{k-1}, x_k)`: a block LDL^T elimination
(in chunks, `_factor`) solves it in `O(N m^3)` (`m = 2 nq + ny`) and gives the inertia
for free (Sylvester's law on the block pivots). (For Gauss collocation each interval's
stage unknowns are eliminated first, all intervals at once: `_condense`.) A free
final time borders the matrix by the horizon's row and column (one scalar Schur
complement).
"""

import functools as ft
import weakref
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._bvp.bvp import BVP, check_mechanics_at_ends
from .._bvp.guess import guess_horizon
from .._bvp.solution import Solution
from .._bvp.terminal import check_terminal_cost
from .._core.checks import (
    check_instance,
    check_int,
    check_x64,
    is_traced,
    throw_if_failed,
    traced_args,
)
from .._core.grids import linear_path
from .._core.results import RESULTS, ShootingError
from .._core.tracing import persistent_jit, scheduled_jit, top_level
from .._integrators.integrate import GaussLegendre
from .._model.problem import built_lagrangian
from .discrete import (
    _Discrete,
    _kkt_gradient,
    _objective_and_constraints,
    _traced_once,
    _with_horizon,
)
from .interior import interior_solution
from .iteration import _iterate
from .kinematic import KinematicDiscrete


# ---------------------------------------------------------------------------------
# The guess: configurations at the nodes, velocities by least squares.
# ---------------------------------------------------------------------------------


def _initial_states(disc: _Discrete, q, qdot, y, has_y, args):
    """Node states from a configuration path: `y_k` minimises `|rho(q_k) y - qdot_k|`
    where no `y` is given; the fixed end components are set to their values."""
    rho = jax.vmap(lambda q_: disc.problem.system.rho(q_, args))(q)
    rtr = jnp.einsum("kia,kib->kab", rho, rho)
    y_ls = jnp.linalg.solve(rtr, jnp.einsum("kia,ki->ka", rho, qdot)[..., None])[..., 0]
    X = jnp.concatenate([q, jnp.where(has_y, y, y_ls)], axis=1)
    X = X.at[0].set(jnp.where(np.asarray(disc.fixed0), disc.values0, X[0]))
    X = X.at[-1].set(jnp.where(np.asarray(disc.fixed1), disc.values1, X[-1]))
    return X


def _initial_slopes(disc: _Discrete, X):
    """Gauss collocation's stage slopes to start from: each interval's chord,
    `K_i = (q_{k+1} - q_k) / h`, `W_i = (y_{k+1} - y_k) / h` (the projection then
    puts them on the constraints). Empty for the midpoint rule."""
    if not disc.nz:
        return jnp.zeros((disc.N, 0))
    nq, s = disc.nq, disc.stages
    chord = (X[1:] - X[:-1]) / disc.h
    K = jnp.tile(chord[:, None, :nq], (1, s, 1)).reshape(disc.N, -1)
    W = jnp.tile(chord[:, None, nq:], (1, s, 1)).reshape(disc.N, -1)
    return jnp.concatenate([K, W], axis=1)


# The midpoint rule's program compiled to run on one thread where the machine's
# schedule says so (`tdstar._core.tracing.ONE_THREAD`); Gauss's, with its wider blocks,
# gained nothing from it and keeps XLA's defaults.
@scheduled_jit(lambda disc, *_: disc.stages == 1, one_thread=True)
def _compiled_direct(disc: _Discrete, q, qdot, y, has_y, args, max_steps, tol,
                     search_horizon=False):
    """The solve and the arrays of its Solution, in one program (a warm call then
    dispatches nothing else). The Hamiltonian is not an argument: a BVP rebuilt per
    call (as for a free final time's seed) would bring a new one and recompile."""
    if isinstance(disc, KinematicDiscrete):  # its own unknowns and regularity
        X, Z = disc.initial(q, args)
        legendre = disc.legendre(X, Z, args)
    else:
        X = _initial_states(disc, q, qdot, y, has_y, args)
        nq_, h = disc.nq, disc.h
        legendre = jax.hessian(ft.partial(_traced_once, disc.lagrangian), argnums=2)(
            (X[0, :nq_] + X[1, :nq_]) / 2, (X[0, nq_:] + X[1, nq_:]) / 2,
            (X[1, nq_:] - X[0, nq_:]) / h, args)
        Z = _initial_slopes(disc, X)
    singular_values = jnp.linalg.svd(legendre, compute_uv=False)
    M = jnp.concatenate([Z, jnp.zeros((disc.N, disc.nc))], axis=1)
    s, result = _iterate(disc, X, M, args, max_steps, tol, search_horizon)
    if disc.free_time:
        disc = _with_horizon(disc, s.T)
    _, g = _kkt_gradient(disc, s.X, s.M, args)
    n = disc.nq + disc.ny
    # The discrete Legendre transforms (module docstring): p_k = -D_1 l_k, and at the
    # last node p_N = D_2 l_{N-1}.
    P = jnp.concatenate([-g[:, :n], g[-1:, n + disc.ni :]])
    f, _ = _objective_and_constraints(disc, s.X, s.M, args)
    fields = dict(
        converged=result == RESULTS.successful,
        result=result,
        iterations=s.step,
        residual=jnp.maximum(jnp.max(jnp.abs(s.F)), jnp.abs(s.F_T)),
        cost=f,
        ts=disc.times(),
        zs=jnp.concatenate([s.X, P], axis=1),
    )
    return fields, singular_values


def _path_arrays(disc: _Discrete, guess, ts, args):
    """`(q, qdot, y, has_y)` at the nodes from `guess` (checked here, before `jit`)."""
    nq, ny = disc.nq, disc.ny
    if guess is None:
        # A component free at one end takes the other end's value (zero if free at
        # both), as shooting's default guess does.
        f0, f1 = np.asarray(disc.fixed0[:nq]), np.asarray(disc.fixed1[:nq])
        v0, v1 = disc.values0, disc.values1
        if not is_traced((v0, v1, ts)):
            v0, v1, ts = np.asarray(v0), np.asarray(v1), np.asarray(ts)
        q, qdot = linear_path(f0, v0[:nq], f1, v1[:nq], ts, ts[0], ts[-1] - ts[0])
        return (jnp.asarray(q), jnp.asarray(qdot),
                jnp.asarray(np.zeros((ts.shape[0], ny))), np.asarray(False))
    if isinstance(guess, Solution):
        z = guess.states(ts)
        return z[:, :nq], jnp.zeros((ts.shape[0], nq)), z[:, nq : nq + ny], np.asarray(
            True
        )
    if not callable(guess):
        raise ValueError(
            "`guess` must be None, a callable `t -> q` or `t -> (q, y)`, or a "
            f"`tdstar.Solution`; got {type(guess).__name__}."
        )
    return _path_from_callable(guess, ts, nq, ny)


@persistent_jit
def _path_from_callable(guess, ts, nq: int, ny: int):
    """`(q, qdot, y, has_y)` from a callable `t -> q` (the rates `qdot` by
    forward-mode autodiff) or `t -> (q, y)`: compiled once per path function (a
    Module path's arrays are traced), its output checked while tracing, so that a
    warm call evaluates the path without tracing it again."""
    out = jax.eval_shape(guess, ts[0])
    if isinstance(out, tuple) and len(out) == 2:
        for name, part, shape in zip(("q", "y"), out, [(nq,), (ny,)]):
            if part.shape != shape:
                raise ValueError(
                    f"`guess(t)` must return {name} of shape {shape} (nq={nq}, "
                    f"ny={ny}); got shape {part.shape}."
                )
        q, y = jax.vmap(guess)(ts)
        q, y = jnp.asarray(q, float), jnp.asarray(y, float)
        return q, jnp.zeros_like(q), y, jnp.asarray(True)
    if isinstance(out, tuple) or not hasattr(out, "shape") or out.shape != (nq,):
        got = (f"a tuple of length {len(out)}" if isinstance(out, tuple) else
               f"shape {getattr(out, 'shape', type(out).__name__)}")
        raise ValueError(
            f"`guess(t)` must return a configuration q of shape ({nq},), or a pair "
            f"(q, y) with y of shape ({ny},); got {got}."
        )
    q, qdot = jax.vmap(lambda t: jax.jvp(guess, (t,), (jnp.ones_like(t),)))(ts)
    return (jnp.asarray(q, float), jnp.asarray(qdot, float),
            jnp.zeros((ts.shape[0], ny)), jnp.asarray(False))



def _is_regular(sv):
    """Whether the singular values `sv` (descending) are those of a non-singular
    matrix, to 1e3 times round-off; numpy or traced."""
    xp = jnp if is_traced(sv) else np
    return xp.all(xp.isfinite(sv)) & (sv[-1] > 1e3 * len(sv) * 2.2e-16 * sv[0])


def _check_regular(singular_values):
    """The paper's regularity condition (section 4.3) at the guess's first midpoint:
    the Hessian of L in ydot must be non-singular, else the Legendre map cannot be
    inverted and no costate `py` gives a Hamiltonian (nor does the discrete problem
    have an isolated solution). Checked on the singular values computed in the
    compiled solve (one dispatch less than a separate check)."""
    sv = np.asarray(singular_values)
    if not bool(_is_regular(sv)):
        raise ValueError(
            "The problem is not regular: the Hessian d^2L/dydot^2 of its Lagrangian is "
            f"singular (singular values {np.array2string(sv, precision=3)}) at the "
            "guess, so the Legendre map pA = dL/dydot^A cannot be inverted (paper, "
            "section 4.3): neither the Hamiltonian nor the discrete problem's "
            "costates are defined. Every control must enter the cost with a "
            "non-singular Hessian."
        )


# The host side of a warm call, kept per BVP and transcription: the discrete problem
# and its node times. Building them (the ends' values and masks, the Module, the
# times) is a noticeable part of a warm `direct`. A BVP is immutable (its arrays are
# JAX arrays), so its identity is the key; the entry goes with the BVP (a weak
# reference). Not kept under a transformation (traced values) nor for a horizon taken
# from a guess.
_PREPARED: dict[int, tuple[weakref.ref, dict]] = {}


def _discrete(bvp: BVP, nodes: int, stages: int, horizon_guess: Solution | None):
    """`(disc, ts)` for `bvp` on `nodes` intervals: the `_Discrete` and its node
    times (numpy, where concrete)."""
    keep = horizon_guess is None and top_level(bvp)
    key = (nodes, stages)
    if keep:
        entry = _PREPARED.get(id(bvp))
        if entry is not None and entry[0]() is bvp and key in entry[1]:
            return entry[1][key]
    problem, nq, ny = bvp.problem, bvp.problem.nq, bvp.problem.ny
    t1 = bvp.t1
    if bvp.free_time:
        # The horizon to start from: the FreeTime guess, or a Solution's own.
        t1 = bvp.t0 + (bvp.horizon() if horizon_guess is None
                       else guess_horizon(bvp, horizon_guess))
    kinematic = ny == 0  # `tdstar._direct.kinematic`
    disc = (KinematicDiscrete if kinematic else _Discrete)(
        problem=problem,
        lagrangian=(problem.C if kinematic
                    else built_lagrangian(problem, bvp.hamiltonian)),
        t0=bvp.t0,
        t1=t1,
        values0=bvp.start._values(nq, ny),
        values1=bvp.end._values(nq, ny),
        fixed0=tuple(bool(b) for b in bvp.start._masks(nq, ny, "start")),
        fixed1=tuple(bool(b) for b in bvp.end._masks(nq, ny, "end")),
        N=nodes,
        free_time=bvp.free_time,
        stages=stages,
        terminal_cost=bvp.terminal_cost,
    )
    ts = disc.times()
    if not is_traced(ts):
        ts = np.asarray(ts)
    if keep:
        entry = _PREPARED.get(id(bvp))
        if entry is None or entry[0]() is not bvp:
            ident = id(bvp)

            def forget(ref):
                if _PREPARED.get(ident, (None,))[0] is ref:
                    del _PREPARED[ident]

            entry = _PREPARED[ident] = (weakref.ref(bvp, forget), {})
        entry[1][key] = (disc, ts)
    return disc, ts


# ---------------------------------------------------------------------------------
# The entry point.
# ---------------------------------------------------------------------------------

DEFAULT_NODES = 64


def direct(
    bvp: BVP,
    args: Any = None,
    *,
    nodes: int = DEFAULT_NODES,
    guess: Callable | Solution | None = None,
    integrator: GaussLegendre = GaussLegendre(1),
    max_steps: int = 100,
    tol: float = 1e-11,
    throw: bool = True,
) -> Solution:
    """Solve the paper's discrete variational problem on D_d^(2) (section 6).

    Minimises `sum_k h L((q_k + q_{k+1})/2, (y_k + y_{k+1})/2, (y_{k+1} - y_k)/h)`
    over the node states `(q_k, y_k)`, `k = 0..N`, subject to the midpoint constraint
    `(q_{k+1} - q_k)/h = rho((q_k + q_{k+1})/2) (y_k + y_{k+1})/2` (the paper prints
    `rho((q_0 + q_0)/2)`, a misprint for the midpoint; docs/errata.md) and the BVP's
    boundary conditions, by Newton's method on the KKT system with inertia
    correction and an augmented-Lagrangian line search (module docstring). The
    costates at the nodes are the discrete Legendre transforms of the augmented
    discrete Lagrangian (docs/direct.md), so that the result is a guess for
    `tdstar.solve` (and `tdstar.sweep`).

    **Arguments:**

    - `bvp`: a `tdstar.BVP` built from a `tdstar.OptimalControlProblem` (direct
        needs the Lagrangian), with `tdstar.Fixed` ends and no `bc`. Its `t1` may be
        a `tdstar.FreeTime`: the horizon is then an unknown too, started from the
        FreeTime guess (or from a Solution guess's own horizon), and the result's
        `ts` are on the solved horizon (docs/direct.md). A problem with
        `constraints` is solved by interior-point subproblems (the cost plus a
        logarithmic barrier of `g`, weight `mu -> 1e-4`; `tdstar._direct.interior`):
        the result is the last one's, with its barrier Hamiltonian and cost,
        strictly feasible at the quadrature points (`tdstar.solve_constrained`
        goes on to the exact extremal). So is a problem with control `bounds`
        (the barrier of the box in the cost; its result a guess for
        `tdstar.solve` or `tdstar.multi_arc`).
    - `args`: passed to the problem's callables; traced.
    - `nodes`: the number `N` of intervals (the solution has `N + 1` nodes,
        `h = (t1 - t0) / N`); at least 4.
    - `guess`: `None` (the straight line between the prescribed configurations); a
        callable `t -> q` (a configuration path: the velocities `y` at the nodes are
        the least-squares solution of `rho(q) y = dq/dt`, `dq/dt` by forward-mode
        autodiff of the path); a callable `t -> (q, y)`; or a `tdstar.Solution`.
        Multipliers start at zero, and the prescribed end components replace the
        path's.
    - `integrator`: the transcription. `tdstar.GaussLegendre(1)` (the default) is
        the paper's midpoint rule above; `tdstar.GaussLegendre(s)`, `s >= 2`, is
        s-stage Gauss collocation on D (order `2 s`): the stage slopes of `q` and `y`
        are unknowns, the constraint `qdot = rho(q) y` holds at the Gauss points,
        and the cost is their quadrature. Its optimality conditions are
        `tdstar.GaussLegendre(s)` on Hamilton's equations, so that the result is
        the extremal of `tdstar.solve` with that integrator, one step per interval
        (docs/direct.md, "Higher order").
    - `max_steps`: the most Newton iterations.
    - `tol`: the solve stops when the KKT residual's max norm is below `tol`.
    - `throw`: raise `tdstar.ShootingError` if the solve fails; if `False`, return the
        Solution with `converged=False` and its `result`.

    **Returns:** a `tdstar.Solution` on the `N + 1` nodes: `zs` the states and
    discrete costates `(q, y, pq, py)`, `cost` the discrete action `sum_k L_d`,
    `residual` the KKT residual, `iterations` the Newton iterations. Its `evaluate`
    re-integrates Hamilton's equations from the nearest node with `integrator` (one
    step), the Hamiltonian counterpart of the transcription.

    **Raises:**

    - `ValueError` for a BVP built from a bare Hamiltonian, with `bc` or a missing
        end, too few `nodes`, a guess of the wrong shape, an `integrator` other than
        `tdstar.GaussLegendre`, or a problem whose Legendre map is singular at the
        guess.
    - `tdstar.ShootingError` with `throw=True` if the solve fails.
    """
    check_x64("tdstar.direct")
    check_instance("bvp", bvp, BVP, "tdstar.BVP")
    problem = getattr(bvp, "problem", None)
    if problem is None:
        raise ValueError(
            "tdstar.direct needs the Lagrangian: build the BVP from a "
            "`tdstar.OptimalControlProblem` (`tdstar.BVP(problem, t0, t1, start, "
            "end)`), not from a bare Hamiltonian, which has no Lagrangian on D^(2) "
            "to discretise."
        )
    if bvp.bc is not None or bvp.start is None or bvp.end is None:
        raise ValueError(
            "tdstar.direct needs both ends as `tdstar.Fixed` and no `bc`; got "
            f"start={type(bvp.start).__name__}, end={type(bvp.end).__name__}, "
            f"bc={'given' if bvp.bc is not None else None}."
        )
    if problem.constraints is not None or problem.bounds is not None:
        # Inequality constraints (state constraints, control bounds): interior-point
        # subproblems (`tdstar._direct.interior`).
        return interior_solution(direct, bvp, args, nodes=nodes, guess=guess,
                                 integrator=integrator, max_steps=max_steps, tol=tol,
                                 throw=throw)
    nodes = check_int("nodes", nodes, minimum=4)
    if not isinstance(integrator, GaussLegendre):
        raise ValueError(
            "`integrator` must be a `tdstar.GaussLegendre(stages)` (the transcription: "
            "1 stage is the paper's midpoint rule, more are Gauss collocation); got "
            f"{type(integrator).__name__}. Other integrators have no discrete "
            "Lagrangian here."
        )
    max_steps = check_int("max_steps", max_steps)
    args = traced_args(args)
    check_mechanics_at_ends(bvp, args)
    if bvp.terminal_cost is not None:  # only on components the end leaves free
        check_terminal_cost(bvp.terminal_cost, problem.nq, problem.ny,
                            bvp.end._masks(problem.nq, problem.ny, "end"), args)
    # (A free final time started from a Solution's own horizon depends on the guess.)
    disc, ts = _discrete(bvp, nodes, integrator.stages,
                         guess if bvp.free_time and isinstance(guess, Solution)
                         else None)
    q, qdot, y, has_y = _path_arrays(disc, guess, ts, args)
    # A free final time's horizon is searched along the path first, unless the
    # guess is a Solution, whose horizon is taken as it is (a warm start).
    fields, singular_values = _compiled_direct(
        disc, q, qdot, y, has_y, args, max_steps, np.asarray(tol, float),
        bvp.free_time and not isinstance(guess, Solution),
    )
    if is_traced(singular_values):
        # Inside a user's `jit` (or a solve seeding itself there): the regularity
        # check is the result's.
        result = RESULTS.where(_is_regular(singular_values), fields["result"],
                               RESULTS.not_regular)
        fields.update(result=result, converged=result == RESULTS.successful)
    else:
        _check_regular(singular_values)
    sol = Solution(**fields, hamiltonian=bvp.hamiltonian, args=args,
                   integrator=integrator, steps=1)
    if not throw:
        return sol
    return throw_if_failed(sol, sol.result, ~sol.converged, lambda: ShootingError(
            f"tdstar.direct failed: {RESULTS[sol.result]}\n"
            f"KKT residual reached: {float(sol.residual):.3e} after "
            f"{int(sol.iterations)} iterations.\n"
            "What to try: a guess path closer to the expected motion (a configuration "
            "path `t -> q` is enough), more `nodes`, more `max_steps`, or "
            "continuation from an easier problem. Pass `throw=False` to get the "
            "Solution anyway."
        ))
