"""The public face of the integrator layer: the integrators, `flow` and `integrate`.

The implementation lives in `tdstar._integrators`; everything public
is also exported from `tdstar` itself, which is the one API.
"""

from ._integrators.integrate import (
    AbstractFixedStep as AbstractFixedStep,
    AbstractIntegrator as AbstractIntegrator,
    AbstractSymplectic as AbstractSymplectic,
    Adaptive as Adaptive,
    flow as flow,
    GaussLegendre as GaussLegendre,
    integrate as integrate,
    RungeKutta as RungeKutta,
    SymplecticEuler as SymplecticEuler,
    Trajectory as Trajectory,
)
