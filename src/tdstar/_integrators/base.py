"""The integrator interface, and its implementation for fixed-step one-step methods.

Every caller (`tdstar.flow`, `tdstar.integrate`, the shooting residual, dense output
of a `Solution`, sweeps) needs one of two things from an integrator:

- `segment`: the state at the end of one interval `[t0, t1]`, a result code, and the
  integral of a running cost along it at the method's own order;
- `states`: the states at a grid of output times.

`AbstractIntegrator` declares both; `AbstractFixedStep` implements them once for any
one-step method from its `step`, so that a new fixed-step method is one small class
with an `order`, an optional `init` and a `step`, as a new diffrax solver is.
"""

import abc
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._core.custom_types import Args, State
from .._core.results import RESULTS
from .._model.hamiltonian import Hamiltonian


def first_failure(result: RESULTS, new: RESULTS) -> RESULTS:
    """Keep the first failure: `result` unless it is successful, else `new`."""
    return RESULTS.where(result == RESULTS.successful, new, result)


def mark_nonfinite(result: RESULTS, *values) -> RESULTS:
    """`nonfinite_state` if a value is not finite and nothing failed before."""
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in values]))
    return RESULTS.where(
        (result == RESULTS.successful) & ~finite, RESULTS.nonfinite_state, result
    )


class AbstractIntegrator(eqx.Module):
    """Base class of every tdstar integrator: configuration only, no state.

    Concrete integrators implement `segment` and `states`; `steps` is the number of
    uniform steps per interval for fixed-step methods (for `tdstar.Adaptive`, `None`
    adapts and an int means constant steps).
    """

    @abc.abstractmethod
    def segment(
        self, hamiltonian: Hamiltonian, z0: State, t0, t1, args: Args,
        steps: int | None, integrand=None,
    ) -> tuple[State, RESULTS, Float[Array, ""]]:
        """Integrate Hamilton's equations over one interval `[t0, t1]`.

        **Arguments:** the Hamiltonian, the initial state `z0` at `t0`, the end `t1`,
        `args`, `steps`, and optionally `integrand(t, z) -> scalar`, a running cost.

        **Returns:** `(z1, result, quadrature)`: the state at `t1`, a `tdstar.RESULTS`
        code (the first failure, if any), and the integral of `integrand` along the
        interval at the method's own order (zero without `integrand`).
        """

    @abc.abstractmethod
    def states(
        self, hamiltonian: Hamiltonian, z0: State, t0, ts, args: Args,
        steps: int | None,
    ) -> tuple[Float[Array, "k n2"], RESULTS, Int[Array, ""]]:
        """The states at the increasing output times `ts` (all `>= t0`).

        **Returns:** `(zs, result, num_steps)`.
        """

    # Whether every call does the same work whatever the numbers: fixed trip counts, no
    # data-dependent loops or branches (an explicit method with fixed steps). Then
    # `segments` runs independent intervals side by side, one step of all of them per
    # loop iteration, and a Jacobian of such flows may push one tangent through all
    # of them at once. An implicit or adaptive method is not: batched, its early-exit
    # loops would run until the slowest lane and its branches would all run.
    lockstep: ClassVar[bool] = False

    def segments(
        self, hamiltonian: Hamiltonian, z0s: Float[Array, "k n2"], t0s, t1s,
        args: Args, steps: int | None, integrand=None,
    ) -> tuple[Float[Array, "k n2"], RESULTS, Float[Array, " k"]]:
        """`segment` on `k` independent intervals `[t0s[i], t1s[i]]` from `z0s[i]`.

        **Returns:** `(z1s, results, quadratures)`, each with the leading axis `k`.

        One after another (`lax.map`) by default: on a CPU, vmap of small implicit
        steps gives no speed-up and turns their early-exit `while_loop`s and `cond`s
        into run-every-branch `select`s, so that it is slower than the loop; see
        `lockstep`.
        """
        return jax.lax.map(
            lambda x: self.segment(hamiltonian, *x, args, steps, integrand),
            (z0s, t0s, t1s),
        )


class AbstractFixedStep(AbstractIntegrator):
    """A one-step method with uniform steps: define `order`, `step` (and `init`).

    `segment` takes `steps` uniform steps in a `lax.scan`; `states` takes `steps`
    steps on each output interval.
    """

    order: eqx.AbstractClassVar[int]

    def init(self, hamiltonian: Hamiltonian, t, z: State, h, args: Args) -> Any:
        """The state carried between steps (`None` by default)."""
        return None

    @abc.abstractmethod
    def step(
        self, hamiltonian: Hamiltonian, t, z: State, h, args: Args, state,
        integrand=None,
    ) -> tuple[State, RESULTS, Float[Array, ""], Any]:
        """One step of size `h` from `(t, z)`.

        Returns `(z_next, result, quadrature, state)`, where `quadrature`
        approximates `int_t^{t+h} integrand(t, z(t)) dt` with the method's own
        quadrature (zero if `integrand` is `None`): the method applied to the system
        augmented by `c' = integrand(t, z)`, so the quadrature has the method's order.
        """

    def segment(self, hamiltonian, z0, t0, t1, args, steps, integrand=None):
        z1, result, quad, _ = self._segment(hamiltonian, z0, t0, t1, args, steps,
                                            integrand, keep=False)
        return z1, result, quad

    def _segment(self, hamiltonian, z0, t0, t1, args, steps, integrand, keep):
        # `keep`: also the state after every step (else `None`).
        h = (t1 - t0) / steps

        def body(carry, i):
            z, result, quad, state = carry
            z_next, step_result, step_quad, state = self.step(
                hamiltonian, t0 + i * h, z, h, args, state, integrand
            )
            return (z_next, first_failure(result, step_result), quad + step_quad,
                    state), (z_next if keep else None)

        state = self.init(hamiltonian, t0, z0, h, args)
        init = (z0, RESULTS.successful, jnp.zeros((), z0.dtype), state)
        (z1, result, quad, _), zs = jax.lax.scan(body, init, jnp.arange(steps))
        return z1, mark_nonfinite(result, z1, quad), quad, zs

    def segments(self, hamiltonian, z0s, t0s, t1s, args, steps, integrand=None):
        if not self.lockstep:
            return super().segments(hamiltonian, z0s, t0s, t1s, args, steps,
                                    integrand)
        z1s, results, quads, _ = self._lockstep(hamiltonian, z0s, t0s, t1s, args,
                                                steps, integrand, keep=False)
        return z1s, results, quads

    def step_states(self, hamiltonian, z0s, t0s, t1s, args, steps, integrand=None):
        """`segments` with the state after every step of each interval.

        **Returns:** `(zs, results, quadratures)`, `zs` of shape `(k, steps, n2)`
        (the last step's state is the interval's end), each interval's result and
        quadrature. The same loops as `segments` (stepped together for a `lockstep`
        integrator), so the same numbers.
        """
        if self.lockstep:
            _, results, quads, zs = self._lockstep(hamiltonian, z0s, t0s, t1s, args,
                                                   steps, integrand, keep=True)
            return jnp.swapaxes(zs, 0, 1), results, quads
        _, results, quads, zs = jax.lax.map(
            lambda x: self._segment(hamiltonian, *x, args, steps, integrand,
                                    keep=True),
            (z0s, t0s, t1s),
        )
        return zs, results, quads

    def _lockstep(self, hamiltonian, z0s, t0s, t1s, args, steps, integrand, keep):
        # All the intervals in one loop of `steps` iterations, the step vmapped over
        # them: 8 segments of 8 steps are 8 loop iterations, not 8 + 64 (on a CPU
        # each iteration of a compiled loop has a fixed cost of its own, as much as
        # a step of a small problem), and the step's arithmetic runs on all of them
        # at once. Only the step is vmapped, not the whole loop, which is cheaper to
        # trace. Bit for bit the same numbers as `segment` on each.
        hs = (t1s - t0s) / steps

        def start(t, z, h):
            return (z, RESULTS.successful, jnp.zeros((), z.dtype),
                    self.init(hamiltonian, t, z, h, args))

        def lane(t, h, z, result, quad, state):
            z_next, step_result, step_quad, state = self.step(
                hamiltonian, t, z, h, args, state, integrand
            )
            return z_next, first_failure(result, step_result), quad + step_quad, state

        def body(carry, i):
            carry = jax.vmap(lane)(t0s + i * hs, hs, *carry)
            return carry, (carry[0] if keep else None)

        carry = jax.vmap(start)(t0s, z0s, hs)
        (z1s, result, quads, _), zs = jax.lax.scan(body, carry, jnp.arange(steps))
        return z1s, jax.vmap(mark_nonfinite)(result, z1s, quads), quads, zs

    def states(self, hamiltonian, z0, t0, ts, args, steps):
        return states_by_segments(self, hamiltonian, z0, t0, ts, args, steps)


def states_by_segments(integrator, hamiltonian, z0, t0, ts, args, steps):
    """`states` as one `segment` of `steps` steps per output interval."""
    starts = jnp.concatenate([jnp.asarray(t0)[None], ts[:-1]])

    def body(carry, interval):
        z, result = carry
        a, b = interval
        z_next, interval_result, _ = integrator.segment(
            hamiltonian, z, a, b, args, steps
        )
        return (z_next, first_failure(result, interval_result)), z_next

    (_, result), zs = jax.lax.scan(body, (z0, RESULTS.successful), (starts, ts))
    return zs, result, jnp.asarray(steps * ts.shape[0])
