"""tdstar: optimal control of nonholonomic mechanical systems by the indirect method.

This module is the public API: every name below is re-exported from the private
modules that implement it. tdstar computes in float64 and does not switch JAX's
global precision itself: put `jax.config.update("jax_enable_x64", True)` at the top
of your program (every entry point raises a `ValueError` saying so when it is off).
"""

from . import hamiltonians as hamiltonians, shooting as shooting, symplectic as symplectic
from ._direct import direct as direct
from ._hamiltonian import (
    chaplygin_obstacle as chaplygin_obstacle,
    chaplygin_sleigh as chaplygin_sleigh,
    cvt as cvt,
    Hamiltonian as Hamiltonian,
)
from ._integrate import (
    AbstractFixedStep as AbstractFixedStep,
    AbstractIntegrator as AbstractIntegrator,
    AbstractSymplectic as AbstractSymplectic,
    Adaptive as Adaptive,
    flow as flow,
    GaussLegendre as GaussLegendre,
    integrate as integrate,
    SymplecticEuler as SymplecticEuler,
    Trajectory as Trajectory,
)
from ._nonholonomic import (
    NonholonomicSystem as NonholonomicSystem,
    OptimalControlProblem as OptimalControlProblem,
)
from ._results import RESULTS as RESULTS
from ._shooting import (
    BVP as BVP,
    Fixed as Fixed,
    load as load,
    ShootingError as ShootingError,
    solve as solve,
    Solution as Solution,
)
from ._sweep import (
    ContinuationNewton as ContinuationNewton,
    sensitivity as sensitivity,
    Sensitivity as Sensitivity,
    sweep as sweep,
)

__version__ = "0.1.0"
