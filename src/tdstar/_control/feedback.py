"""Neighbouring-extremal feedback: a converged extremal turned into a controller.

An extremal `z*(t) = (x*(t), p*(t))`, `x = (q, y)`, solves the problem from its own
start. Re-solved from another state `x*(t) + dx` at time `t`, with the same end
conditions, the extremal moves to first order along the variational flow of the
Hamiltonian: `dz(s) = Phi(s, t) (dx, dp)`. The end conditions say where `dz(t1)` may
go: for a fixed component of the end its state does not move, for a free one its
costate stays zero, so `dz(t1)` lies in the span of the end's free directions
`E_end` (the unit vectors of the fixed components' costates and the free ones'
states, as `tdstar.conjugate_points` takes them at the start). The fields that
reach them, `Y(s) = Phi(s, t1) E_end = (X(s), P(s))` (the Jacobi fields of the end,
flowed backwards), span all such neighbours, and the costate's answer to `dx` is
`dp = P(t) X(t)^{-1} dx`: for a fixed end, `dp = -Phi_xp^{-1} Phi_xx dx` with the
blocks of `Phi(t1, t)`. Through the maximum condition `u* = u(q, y, pq, py)`,

    K(t) = du*/dx + du*/dp P(t) X(t)^{-1},

the neighbouring-optimal feedback gain (Bryson and Ho, *Applied Optimal Control*,
chapter 6, neighbouring extremals: the sweep method's `S(t) = P X^{-1}`). `X(t)`
is singular exactly where `t` is conjugate to `t1` (backwards): the gain exists
after the last such time and not before it, nor at `t1` itself for a fixed end
(`X(t1) = 0`: the gain grows without bound towards the end, as it must to reach a
fixed state; on the sleigh as `(t1 - t)^-4`).

With a free final time the re-solved end moves to `t1 + dT`: the neighbours are
`dz(t) = Y(t) c - f(z(t)) dT` (`f` Hamilton's vector field, which the variational
flow carries along itself), with the end's `H = 0` kept to first order,
`grad H(z(t)) . Y(t) c = 0`; `(c, dT)` solve `n + 1` linear equations in `dx`.

The fields come from `sol`'s own discrete flow (its integrator and steps, each
shooting segment from its node, on the grid of `tdstar.conjugate_points`) by
forward-mode differentiation, as the conjugate-point test's do, but flowed
backwards from `t1` (`_fields_grid` says why); between grid points they are flowed
from the grid point on the right, so that the gain is continuous in `t` and, for
the symmetric Gauss-Legendre methods, the exact derivative of the discrete
problem's optimal control.
"""

import warnings
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._bvp.bvp import BVP
from .._bvp.solution import Solution
from .._core.checks import check_float, check_x64, is_traced, traced_args
from .._core.results import RESULTS
from .._core.tracing import persistent_jit
from .._integrators.base import AbstractIntegrator
from .._model.hamiltonian import Hamiltonian
from .._shooting.conjugate import grid_spacing


class Feedback(eqx.Module):
    """What `tdstar.feedback` returns: the neighbouring-extremal feedback along a
    converged extremal, a controller `fb(t, q, y) -> u`.

    **Attributes:**

    - `ts`: the grid on which the fields are stored (the step points of the solve's
        integrator, as `tdstar.conjugate_points` takes them), shape `(k,)`.
    - `zs`: the extremal's states there, shape `(k, 2 n)`, `n = nq + ny`.
    - `fields`: the end's Jacobi fields flowed backwards, `Y(t) = Phi(t, t1)
        E_end`, shape `(k, 2 n, n)` (see the module docstring).
    - `hamiltonian`, `args`: the solution's.
    - `hold`: the time before `t1` from which `fb(t, q, y)` holds the gain fixed
        (`K(t1 - hold)`): for a fixed end the gain is infinite at `t1`.
    - `valid_from`: the last time before `t1` conjugate to `t1`, where no
        neighbouring extremal reaches the end and the gain does not exist; `t0` if
        there is none (the usual case). `gain(t)` and `fb(t, q, y)` are NaN for
        `t <= valid_from` when it is past `t0`.
    - `loop_gain`: `1` for the feedback, `0` for its open loop (`open_loop()`).
    - `free_time`: whether the final time is free (`tdstar.FreeTime`): the
        re-solved problem's horizon moves with the state, to keep `H = 0` at the
        end.
    - `integrator`, `sub_steps`: how the fields are flowed between grid points.

    **Methods:** `gain(t)`, `state(t)`, `control(t)` and the call `fb(t, q, y)`,
    each at one time `t` (vmap them for many); usable under `jax.jit`.
    `open_loop()`: the same controller with its gain off, `u*(t)` whatever the
    state (it shares the feedback's compiled programs: only an array differs).
    """

    ts: Float[Array, " k"]
    zs: Float[Array, "k n2"]
    fields: Float[Array, "k n2 n"]
    hamiltonian: Hamiltonian
    args: Any
    hold: Float[Array, ""]
    valid_from: Float[Array, ""]
    loop_gain: Float[Array, ""]
    integrator: AbstractIntegrator = eqx.field(static=True)
    sub_steps: int | None = eqx.field(static=True)
    free_time: bool = eqx.field(static=True, default=False)

    @property
    def t0(self) -> Float[Array, ""]:
        return self.ts[0]

    @property
    def t1(self) -> Float[Array, ""]:
        return self.ts[-1]

    def _at(self, t):
        """`(z*(t), Y(t))`: one partial piece backwards from the grid point on the
        right of `t` (the grid's own values at its points), as the grid was made."""
        t = jnp.clip(jnp.asarray(t, self.ts.dtype), self.ts[0], self.ts[-1])
        right = _right_of(self.ts, t)
        b, z, Y = self.ts[right], self.zs[right], self.fields[right]
        return _push(self.integrator, self.hamiltonian, z, Y, b, t, self.args,
                     self.sub_steps)

    def state(self, t) -> tuple[Float[Array, " nq"], Float[Array, " ny"]]:
        """`(q*(t), y*(t))`, the extremal's state at `t`."""
        z, _ = self._at(t)
        q, y, _, _ = self.hamiltonian.split(z)
        return q, y

    def control(self, t) -> Float[Array, " nu"]:
        """`u*(t)`, the extremal's (open-loop) control at `t`."""
        z, _ = self._at(t)
        return self.hamiltonian.optimal_controls(z, self.args)

    def gain(self, t) -> Float[Array, "nu n"]:
        """`K(t) = du*/d(q, y)`, shape `(nu, nq + ny)`: the derivative of the optimal
        control at `t` with respect to the state at `t`, for the problem re-solved
        from that state on `[t, t1]` with the same end conditions. Infinite (or NaN)
        at `t1` for a fixed end, NaN at and before `valid_from` when that is past
        `t0`."""
        z, Y = self._at(t)
        return self._gain(z, Y, t)

    def _gain(self, z, Y, t):
        n = z.shape[0] // 2
        Uz = jax.jacfwd(lambda z: self.hamiltonian.optimal_controls(z, self.args))(z)
        X, P = Y[:n], Y[n:]
        if self.free_time:
            # The neighbours dz(t) = Y c - f(z(t)) dT reach the end at T + dT (the
            # flow's derivative carries the field f along itself), and keep the
            # end's H = 0 where grad H . Y c = 0 (H and its linearisation are
            # conserved, grad H . f = 0): solve [[X, -f_x], [grad H^T Y, 0]]
            # [c; dT] = [dx; 0] for c and dT as linear maps of dx.
            f = self.hamiltonian.vector_field(t, z, self.args)
            g = jax.grad(self.hamiltonian)(z, self.args)
            M = jnp.block([[X, -f[:n, None]], [(g @ Y)[None, :], jnp.zeros((1, 1))]])
            CD = jnp.linalg.solve(M, jnp.eye(n + 1, n, dtype=z.dtype))
            dp = P @ CD[:n] - f[n:, None] * CD[n:]
            K = Uz[:, :n] + Uz[:, n:] @ dp
        else:
            # K = Ux + Up P X^{-1}: solve X^T K_p^T = (Up P)^T rather than invert X.
            K = Uz[:, :n] + jnp.linalg.solve(X.T, (Uz[:, n:] @ P).T).T
        beyond = (self.valid_from > self.ts[0]) & (t <= self.valid_from)
        return jnp.where(beyond, jnp.nan, K)

    def __call__(self, t, q, y) -> Float[Array, " nu"]:
        """`u*(t) + K(t) ((q, y) - (q*(t), y*(t)))`, the gain held at `t1 - hold`
        after that time."""
        t = jnp.asarray(t, self.ts.dtype)
        held = jnp.minimum(t, self.ts[-1] - self.hold)
        z_held, Y = self._at(held)
        K = self._gain(z_held, Y, held)
        # The extremal's own state at t: the same as at the held time before it.
        z = jax.lax.cond(t > held, lambda: self._state_at(t), lambda: z_held)
        n = z.shape[0] // 2
        u = self.hamiltonian.optimal_controls(z, self.args)
        dx = jnp.concatenate([jnp.atleast_1d(q), jnp.atleast_1d(y)]) - z[:n]
        # Open loop: no correction, even where the gain is not finite.
        return u + jnp.where(self.loop_gain == 0, 0.0, self.loop_gain * (K @ dx))

    def open_loop(self) -> "Feedback":
        """The extremal's open-loop control as a controller: `(t, q, y) -> u*(t)`."""
        return eqx.tree_at(lambda f: f.loop_gain, self, jnp.zeros_like(self.loop_gain))

    def _state_at(self, t):
        """`z*(t)` alone (no fields)."""
        t = jnp.clip(t, self.ts[0], self.ts[-1])
        right = _right_of(self.ts, t)
        z1, _, _ = self.integrator.segment(self.hamiltonian, self.zs[right],
                                           self.ts[right], t, self.args,
                                           self.sub_steps)
        return jnp.where(t == self.ts[right], self.zs[right], z1)


def _right_of(ts, t):
    """The index of the grid point at or right of `t` (at least 1)."""
    return jnp.clip(jnp.searchsorted(ts, t, side="left"), 1, ts.shape[0] - 1)


def _push(integrator, ham, z, Y, a, b, args, sub_steps):
    """The flow from `(a, z)` to `b` and its derivative applied to the fields `Y`
    (`n` tangents); the grid's own values where `b == a`."""

    def f(c):
        z1, _, _ = integrator.segment(ham, z + Y @ c, a, b, args, sub_steps)
        return z1, z1

    dz, z1 = jax.jacfwd(f, has_aux=True)(jnp.zeros(Y.shape[1], Y.dtype))
    at_point = b == a  # a zero-length piece
    return jnp.where(at_point, z, z1), jnp.where(at_point, Y, dz)


@persistent_jit
def _fields_grid(sol, args, E_end, per_segment, sub_steps):
    """`(ts, zs, Y, det)` on the grid: the end's fields `E_end` flowed backwards,
    each shooting segment from its right node (`sol.zs[k + 1]`), in `per_segment`
    pieces of `sub_steps` steps, the fields carried from segment to segment; `det`
    is `_test_function` of `Y` (its sign changes at a time conjugate to `t1`).

    Backwards, not `Phi(t, t0) Phi(t1, t0)^{-1} E_end` from the forward fields of
    the conjugate test: near a fixed end `X(t)` is small (as `(t1 - t)` to the
    power of the brackets needed), and the forward product computes it as a
    difference of numbers of size one (on the sleigh the gain was wrong from
    `t1 - 0.01` on, with a spurious pole at `t1 - 0.008`); flowed from `X(t1) =
    0`, each field keeps its own relative accuracy. For the symmetric
    Gauss-Legendre methods the backward step is the forward step's inverse, so
    these are still the derivatives of `sol`'s own discrete flow."""
    ham, integrator = sol.hamiltonian, sol.integrator
    segments = sol.ts.shape[0] - 1
    fractions = jnp.arange(per_segment + 1) / per_segment

    def one_segment(Y, k):
        sub = sol.ts[k] + (sol.ts[k + 1] - sol.ts[k]) * fractions

        def one_piece(carry, i):
            z, Y = carry
            z, Y = _push(integrator, ham, z, Y, sub[i + 1], sub[i], args, sub_steps)
            return (z, Y), (z, Y)

        (_, Y), (zs, Ys) = jax.lax.scan(one_piece, (sol.zs[k + 1], Y),
                                        jnp.arange(per_segment), reverse=True)
        return Y, (zs, Ys)

    _, (zs, Ys) = jax.lax.scan(one_segment, E_end, jnp.arange(segments),
                               reverse=True)
    # With `reverse=True` the outputs are stored in time order: piece `i` of
    # segment `k` holds the state at its left end, `sub[i]`.
    n2, n = E_end.shape
    ts = sol.ts[:-1, None] + (sol.ts[1:] - sol.ts[:-1])[:, None] * fractions[None, :-1]
    ts = jnp.concatenate([ts.reshape(-1), sol.ts[-1:]])
    zs = jnp.concatenate([zs.reshape(-1, n2), sol.zs[-1:]])
    Y = jnp.concatenate([Ys.reshape(-1, n2, n), E_end[None]])
    return ts, zs, Y, jax.vmap(_test_function)(Y)


def _test_function(Y):
    """`det Q_x` times the sign of `det R`, `Y = Q R`: the sign of `det X`, and a
    size in `[0, 1]` that does not depend on the fields' scales (the cosine of the
    largest principal angle between their span and the `(q, y)` plane, at most)."""
    n = Y.shape[0] // 2
    Q, R = jnp.linalg.qr(Y)
    return jnp.linalg.det(Q[:n]) * jnp.prod(jnp.sign(jnp.diag(R)))


@persistent_jit
def _det_at(fb, t):
    _, Y = fb._at(t)
    return _test_function(Y)


def _end_directions(bvp: BVP | None, nq: int, ny: int) -> np.ndarray:
    """`E_end`, shape `(2n, n)`: for a fixed component of the end the unit vector of
    its costate, for a free one that of its state (all fixed without a BVP)."""
    n = nq + ny
    mask = (np.ones(n, bool) if bvp is None
            else np.asarray(bvp.end._masks(nq, ny, "end")))
    E = np.zeros((2 * n, n))
    for i in range(n):
        E[n + i if mask[i] else i, i] = 1.0
    return E


def _check_inputs(sol, bvp, hold):
    check_x64("tdstar.feedback")
    if not isinstance(sol, Solution):
        raise ValueError(
            f"`sol` must be a `tdstar.Solution`; got {type(sol).__name__}.")
    if is_traced(sol):
        raise ValueError(
            "`tdstar.feedback` reads the fields' conjugate times on the host: call "
            "it outside `jax.jit` and `jax.vmap` (the `Feedback` it returns may be "
            "used inside them).")
    if sol.zs.ndim != 2:
        raise ValueError(
            "`sol` must be one Solution, not a batch (a sweep's): index it first; "
            f"its `zs` has shape {sol.zs.shape}.")
    if not bool(np.asarray(sol.converged)):
        raise ValueError(
            "`sol` did not converge, and the feedback is the derivative of an "
            f"extremal: it failed with: {RESULTS[sol.result]}")
    ham = sol.hamiltonian
    if ham is None or sol.integrator is None:
        raise ValueError(
            "`sol` has no Hamiltonian (it was loaded with `tdstar.load(path)`): load "
            "it with `tdstar.load(path, hamiltonian)`.")
    if ham.optimal_controls_fn is None:
        raise ValueError(
            "`sol.hamiltonian` has no controls: a bare `tdstar.Hamiltonian` without "
            "`optimal_controls_fn` gives no `u*(q, y, pq, py)` to differentiate. "
            "Solve a BVP built from a `tdstar.OptimalControlProblem`, or build the "
            "Hamiltonian with `optimal_controls_fn=lambda q, y, pq, py, args: u`.")
    if ham.switching_fn is not None:
        raise ValueError(
            "`sol` solves a problem with control `bounds`: where a bound is active "
            "or a switching time moves, the neighbouring extremals are not those of "
            "the smooth variational flow, and this feedback would be wrong. "
            "`tdstar.feedback` supports unbounded controls only.")
    if bvp is not None:
        if not isinstance(bvp, BVP):
            raise ValueError(
                f"`bvp` must be a `tdstar.BVP` or None; got {type(bvp).__name__}.")
        if bvp.bc is not None or bvp.end is None:
            raise ValueError(
                "`bvp` has general boundary conditions (`bc`): the feedback needs "
                "the end as a `tdstar.Fixed` (its fixed and free components).")
        if bvp.problem is not None and bvp.problem.bounds is not None:
            raise ValueError(
                "`bvp`'s problem has control `bounds`: `tdstar.feedback` supports "
                "unbounded controls only.")
        if (bvp.hamiltonian.nq, bvp.hamiltonian.ny) != (ham.nq, ham.ny):
            raise ValueError(
                f"`bvp` does not match `sol`: nq, ny = {bvp.hamiltonian.nq}, "
                f"{bvp.hamiltonian.ny} against {ham.nq}, {ham.ny}.")
    t0, t1 = (float(x) for x in np.asarray(sol.ts)[[0, -1]])
    if hold is None:
        hold = 1e-3 * (t1 - t0)
    hold = float(np.asarray(check_float("hold", hold)))
    if not 0 < hold < t1 - t0:
        raise ValueError(
            f"`hold` must be in (0, t1 - t0) = (0, {t1 - t0}); got {hold}.")
    return hold


def feedback(sol: Solution, bvp: BVP | None = None, *, hold=None) -> Feedback:
    """The neighbouring-extremal feedback along a converged extremal.

    `fb = tdstar.feedback(sol)` is a controller: `fb(t, q, y) = u*(t) + K(t) ((q, y)
    - (q*(t), y*(t)))`, with `u*`, `q*`, `y*` the extremal's and `K(t) =
    fb.gain(t)` the derivative of the optimal control at `t` with respect to the
    state at `t`, for the problem re-solved from that state with the same end
    conditions. `K` comes from the variational flow of the extremal (its Jacobi
    fields, module docstring), not from re-solving; it is the exact derivative of
    `sol`'s discrete problem. The gain exists after the last time conjugate to
    `t1` (`valid_from`, `t0` when there is none, with a `RuntimeWarning` when there
    is one); for a fixed end it grows without bound towards `t1`, where `fb` holds
    it at its value `hold` before.

    **Arguments:**

    - `sol`: a converged `tdstar.Solution` whose Hamiltonian has controls (one
        built from a `tdstar.OptimalControlProblem`, or a `tdstar.Hamiltonian` with
        `optimal_controls_fn`); its `args` are used.
    - `bvp`: the `tdstar.BVP` that `sol` solves, for its end's free components
        (their costates stay zero when re-solved) and a free final time
        (`tdstar.FreeTime`: the re-solved horizon moves too, to keep `H = 0` at the
        end; the conjugate-time check is then that of the fixed horizon
        `sol.t1`); `None` (default): the whole end state fixed at the fixed time
        `sol.t1`. Pass it for a free end or a free final time: the solution alone
        does not say.
    - `hold`: the time before `t1` from which `fb(t, q, y)` holds the gain; default
        `1e-3 (t1 - t0)`. A trade: the closer to `t1` the gain follows its growth,
        the smaller the final error, but the stiffer the closed loop, and too
        close the linear correction of a finite error diverges. On the sleigh
        (gain ~ `(t1 - t)^-4`) from five starts 0.01-0.03 off rest, with
        `tdstar.simulate`'s Tsit5: `hold = 3e-3` ended 0.27-0.60% of the open
        loop's distance from the target in ~800 steps, `1e-3` 0.06-0.19% in
        2300-4200, `1e-4` 0.01-0.10% in 6500-17000; at `3e-5` the closed loop
        diverged from some of those starts, at `1e-5` from all tried.

    **Returns:** a `tdstar.Feedback` (an equinox Module, usable under `jax.jit`).

    **Raises:** `ValueError` for a non-converged or batched `sol`, one without a
    Hamiltonian or without controls (a bare `tdstar.Hamiltonian`), control bounds
    (not supported), a `bvp` with `bc` or without a `tdstar.Fixed` end (not
    supported), a `hold` outside `(0, t1 - t0)`, float32, or a call under
    `jax.jit`.
    """
    hold = _check_inputs(sol, bvp, hold)
    ham = sol.hamiltonian
    args = traced_args(sol.args)
    per_segment, sub_steps = grid_spacing(sol.steps)
    E_end = jnp.asarray(_end_directions(bvp, ham.nq, ham.ny))
    ts, zs, Y, det = _fields_grid(sol, args, E_end, per_segment, sub_steps)
    host_ts, host_det, finite = jax.device_get((ts, det, jnp.all(jnp.isfinite(Y))))
    if not finite:
        raise ValueError(
            "the variational flow along `sol` is not finite: its Hamiltonian is "
            "singular along the extremal, or the integrator failed backwards.")
    free_time = bvp is not None and bvp.free_time
    fb = Feedback(ts=ts, zs=zs, fields=Y, hamiltonian=ham, args=args,
                  free_time=free_time,
                  hold=jnp.asarray(hold, float),
                  valid_from=jnp.asarray(host_ts[0], float),
                  loop_gain=jnp.asarray(1.0, float),
                  integrator=sol.integrator, sub_steps=sub_steps)
    valid_from = _last_conjugate_time(fb, host_ts, host_det)
    if valid_from is None:
        return fb
    warnings.warn(
        f"the extremal has a time conjugate to its end, t = {valid_from:.12g}: "
        "there the re-solved problem has no unique neighbouring extremal, and the "
        "feedback gain exists only after it (`fb.valid_from`; NaN before).",
        RuntimeWarning, stacklevel=2)
    return eqx.tree_at(lambda f: f.valid_from, fb, jnp.asarray(valid_from, float))


def _last_conjugate_time(fb, ts, det):
    """The last zero of `det` on `[t0, t1)` (for a fixed end `t1` itself is one):
    the last sign change (or exact zero) on the grid, bisected on the fields flowed
    from the grid point on its left; `None` without one. Near a fixed end `det`
    vanishes to a high order (as `(t1 - t)^k`, `k` the number of brackets the
    fields need to reach every direction) and its sign there is round-off: an
    interval whose ends are both below `NOISE` of the largest `|det|` is not
    searched, so a conjugate time in that tail is missed."""
    inner = det[:-1]
    floor = NOISE * np.max(np.abs(inner))
    big = np.abs(inner) > floor
    zeros = np.flatnonzero((inner == 0) & np.concatenate([big[1:], [False]]))
    changes = np.flatnonzero((inner[:-1] * inner[1:] < 0) & (big[:-1] | big[1:]))
    last_zero = float(ts[zeros[-1]]) if zeros.size else None
    if changes.size == 0:
        return last_zero
    i = changes[-1]
    lo, hi = float(ts[i]), float(ts[i + 1])
    if last_zero is not None and last_zero >= hi:
        return last_zero
    flo = float(inner[i])
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if not lo < mid < hi:
            break
        fmid = float(_det_at(fb, jnp.asarray(mid)))
        if fmid == 0:
            return mid
        if np.sign(fmid) == np.sign(flo):
            lo, flo = mid, fmid
        else:
            hi = mid
    return hi


NOISE = 1e-10
