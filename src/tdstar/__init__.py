"""tdstar: optimal control of nonholonomic mechanical systems by the indirect method.

Importing tdstar enables float64 in JAX (`jax_enable_x64`): the shooting method needs
it, and mixing precisions silently is worse than a global switch.
"""

import jax

jax.config.update("jax_enable_x64", True)

from . import hamiltonians as hamiltonians  # noqa: E402
from ._results import RESULTS as RESULTS  # noqa: E402
from .hamiltonians import (  # noqa: E402
    chaplygin_obstacle as chaplygin_obstacle,
    chaplygin_sleigh as chaplygin_sleigh,
    cvt as cvt,
    Hamiltonian as Hamiltonian,
)
from .nonholonomic import (  # noqa: E402
    NonholonomicSystem as NonholonomicSystem,
    OptimalControlProblem as OptimalControlProblem,
)
from .shooting import (  # noqa: E402
    BVP as BVP,
    Fixed as Fixed,
    load as load,
    ShootingError as ShootingError,
    solve as solve,
    Solution as Solution,
)
from .sweeps import (  # noqa: E402
    ContinuationNewton as ContinuationNewton,
    sensitivity as sensitivity,
    Sensitivity as Sensitivity,
    sweep as sweep,
)
from .symplectic import (  # noqa: E402
    AbstractIntegrator as AbstractIntegrator,
    AbstractSymplectic as AbstractSymplectic,
    Adaptive as Adaptive,
    flow as flow,
    GaussLegendre as GaussLegendre,
    integrate as integrate,
    SymplecticEuler as SymplecticEuler,
    Trajectory as Trajectory,
)

__version__ = "0.1.0"
