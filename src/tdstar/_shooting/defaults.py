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

The root finder when none is named: the globalised Newton (globalised.py), with
chord steps for an explicit `RungeKutta`, whose residual is much cheaper than its
Jacobian (Tsit5 x 16 on the obstacle: 0.07 ms against 0.51 ms): the Jacobian and
its factorisation kept while each step reduces the residual 10 times or more
(measured in one process: the warm obstacle 3.8 -> 2.9 ms, 9 iterations for 4, the
CVT cold 4.3 -> 3.9 ms). Not for `GaussLegendre`, whose residual (the stage
solves) costs nearly its Jacobian: chord steps there were 1.2-1.3x slower warm.
"""

import diffrax as dfx

from .._integrators.integrate import RungeKutta
from .globalised import GlobalNewton


DEFAULT_INTEGRATOR = RungeKutta(dfx.Tsit5())
DEFAULT_INTEGRATOR_STEPS = 16
# Newton's cauchy termination stops once a step is below atol + rtol |u| with the
# residual below atol: by quadratic convergence the iterate after a step of 1e-8 is
# accurate to ~1e-16, so 1e-8 saves an iteration without costing accuracy (the final
# residual is reported, measured ~1e-14 on the obstacle problem). Globalised
# (globalised.py): Newton's steps and test, the same iterations as
# `optimistix.Newton` on a regular problem, Levenberg-Marquardt's from where a Newton
# step is not finite (a singular Jacobian) or grows the residual (issue 32).
DEFAULT_ROOT_FINDER = GlobalNewton(rtol=1e-8, atol=1e-8)
# ...and with chord steps while they reduce the residual 10-fold (module docstring).
CHORD_ROOT_FINDER = GlobalNewton(rtol=1e-8, atol=1e-8, chord=10.0)


def default_integrator(integrator, steps):
    """`(integrator, steps)` with `integrator=None` (nothing named) resolved to
    `DEFAULT_INTEGRATOR`, on `DEFAULT_INTEGRATOR_STEPS` where `steps` is `None` too.
    Anything named is returned as given (its `steps=None` is resolved later, by
    `check_integrator`)."""
    if integrator is not None:
        return integrator, steps
    return DEFAULT_INTEGRATOR, DEFAULT_INTEGRATOR_STEPS if steps is None else steps


def default_root_finder(integrator):
    """The root finder of a solve that names none, for the checked `integrator`."""
    if isinstance(integrator, RungeKutta):
        return CHORD_ROOT_FINDER
    return DEFAULT_ROOT_FINDER
