"""Any diffrax solver, adaptive (PID controller) or with constant steps."""

import diffrax as dfx
import equinox as eqx
import jax.numpy as jnp

from .._core.checks import check_int
from .._core.results import RESULTS
from .base import AbstractIntegrator, mark_nonfinite, states_by_segments


class Adaptive(AbstractIntegrator):
    """Any diffrax solver with a PID step-size controller.

    Differentiable in forward mode (`jax.jvp`, `jax.jacfwd`) through
    `diffrax.ForwardMode`. Not symplectic: its flow's Jacobian preserves the
    symplectic form only to the tolerance. Called with `steps=N` (an int), it takes
    `N` constant steps per interval with the same solver instead of adapting.

    **Arguments:**

    - `solver`: a diffrax solver, e.g. `diffrax.Tsit5()`, `diffrax.Dopri8()`,
        `diffrax.Kvaerno5()`.
    - `rtol`, `atol`: the controller's tolerances (default `1e-10`, `1e-10`).
    - `pcoeff`, `icoeff`, `dcoeff`: the PID coefficients (default: an integral
        controller, `0, 1, 0`).
    - `max_steps`: the most steps; exceeding it returns `RESULTS.max_steps_reached`.
    - `dt0`: the first step, or `None` to let diffrax choose.

    **Raises:** `ValueError` if `solver` is not a diffrax solver or `max_steps` is not
    a positive int.
    """

    solver: dfx.AbstractSolver
    rtol: float = 1e-10
    atol: float = 1e-10
    pcoeff: float = 0.0
    icoeff: float = 1.0
    dcoeff: float = 0.0
    max_steps: int = eqx.field(static=True, default=16384)
    dt0: float | None = None

    def __check_init__(self):
        if not isinstance(self.solver, dfx.AbstractSolver):
            raise ValueError(
                "`solver` must be a diffrax solver such as `diffrax.Tsit5()`; got "
                f"{type(self.solver).__name__}."
            )
        check_int("max_steps", self.max_steps)

    def _solve(self, vector_field, z0, t0, ts, args, steps):
        if steps is None:
            controller = dfx.PIDController(
                rtol=self.rtol, atol=self.atol, pcoeff=self.pcoeff,
                icoeff=self.icoeff, dcoeff=self.dcoeff,
            )
            dt0, max_steps = self.dt0, self.max_steps
        else:
            controller = dfx.ConstantStepSize()
            dt0, max_steps = (ts[-1] - t0) / steps, steps
        sol = dfx.diffeqsolve(
            dfx.ODETerm(vector_field), self.solver, t0, ts[-1], dt0, z0, args,
            saveat=dfx.SaveAt(ts=ts), stepsize_controller=controller,
            adjoint=dfx.ForwardMode(), max_steps=max_steps, throw=False,
        )
        return sol.ys, RESULTS.promote(sol.result), sol.stats["num_steps"]

    def segment(self, hamiltonian, z0, t0, t1, args, steps, integrand=None):
        ts = jnp.asarray(t1)[None]
        if integrand is None:
            zs, result, _ = self._solve(hamiltonian.vector_field, z0, t0, ts, args,
                                        steps)
            z1, quad = zs[-1], jnp.zeros((), z0.dtype)
        else:
            # The cost rides along as one more component of the ODE, so it is
            # integrated to the same tolerance as the trajectory.
            def augmented(t, zc, args):
                z = zc[:-1]
                zdot = hamiltonian.vector_field(t, z, args)
                return jnp.concatenate([zdot, jnp.atleast_1d(integrand(t, z))])

            zc0 = jnp.concatenate([z0, jnp.zeros((1,), z0.dtype)])
            zs, result, _ = self._solve(augmented, zc0, t0, ts, args, steps)
            z1, quad = zs[-1, :-1], zs[-1, -1]
        return z1, mark_nonfinite(result, z1, quad), quad

    def states(self, hamiltonian, z0, t0, ts, args, steps):
        if steps is None:
            zs, result, num_steps = self._solve(
                hamiltonian.vector_field, z0, t0, ts, args, None
            )
            return zs, mark_nonfinite(result, zs), num_steps
        # `steps` constant steps on each output interval, as for fixed-step methods.
        return states_by_segments(self, hamiltonian, z0, t0, ts, args, steps)
