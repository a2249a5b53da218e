"""The integrator that `tdstar.solve` and `tdstar.sweep` use when none is named.

The explicit Tsit5 (order 5) on 16 steps per segment, unless `steps` says otherwise
(issue 32). Measured on the obstacle and the CVT (BENCHMARKS.md, bench_defaults.py)
against `GaussLegendre(3)` on 8 steps, the default before: faster warm, cold and in
a sweep (no stage solves: the Jacobian is forward mode through the steps), as
accurate or more (the obstacle's cost 5.8e-11 off at kappa = 0.25 and 2.5e-9 at
kappa = 0.01, against 4.0e-11 and 6.5e-7), and no slower to compile. DOP853
(`RungeKutta()`) on 8 steps is faster still and more accurate, but its twelve
unrolled stages compile 1.5-1.8x longer than either. The symplectic `GaussLegendre`
stays the choice for long horizons, named. An integrator named without `steps`
takes 8 steps per segment, as before (`DEFAULT_STEPS` in shooting.py).
"""

import diffrax as dfx

from .._integrators.integrate import RungeKutta


DEFAULT_INTEGRATOR = RungeKutta(dfx.Tsit5())
DEFAULT_INTEGRATOR_STEPS = 16


def default_integrator(integrator, steps):
    """`(integrator, steps)` with `integrator=None` (nothing named) resolved to
    `DEFAULT_INTEGRATOR`, on `DEFAULT_INTEGRATOR_STEPS` where `steps` is `None` too.
    Anything named is returned as given (its `steps=None` is resolved later, by
    `check_integrator`)."""
    if integrator is not None:
        return integrator, steps
    return DEFAULT_INTEGRATOR, DEFAULT_INTEGRATOR_STEPS if steps is None else steps
