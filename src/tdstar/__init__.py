"""tdstar: optimal control of nonholonomic mechanical systems by the indirect method.

This module is the public API: every name below is re-exported from the private
modules that implement it. tdstar computes in float64 and does not switch JAX's
global precision itself: put `jax.config.update("jax_enable_x64", True)` at the top
of your program (every entry point raises a `ValueError` saying so when it is off).
"""

from . import (
    hamiltonians as hamiltonians,
    shooting as shooting,
    symplectic as symplectic,
)
from ._bvp.bvp import BVP as BVP, Fixed as Fixed, FreeTime as FreeTime
from ._bvp.solution import load as load, Solution as Solution
from ._control.feedback import Feedback as Feedback, feedback as feedback
from ._control.receding import (
    receding_horizon as receding_horizon,
    RecedingHorizon as RecedingHorizon,
    RecedingRun as RecedingRun,
)
from ._control.simulate import ClosedLoop as ClosedLoop, simulate as simulate
from ._core.results import (
    IntegrationError as IntegrationError,
    RESULTS as RESULTS,
    ShootingError as ShootingError,
)
from ._direct.direct import direct as direct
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
from ._model.hamiltonian import Hamiltonian as Hamiltonian
from ._model.kinematic import (
    KinematicProblem as KinematicProblem,
    KinematicSystem as KinematicSystem,
)
from ._model.nonholonomic import NonholonomicSystem as NonholonomicSystem
from ._model.paper import (
    chaplygin_obstacle as chaplygin_obstacle,
    chaplygin_obstacle_problem as chaplygin_obstacle_problem,
    chaplygin_sleigh as chaplygin_sleigh,
    chaplygin_sleigh_problem as chaplygin_sleigh_problem,
    cvt as cvt,
    cvt_problem as cvt_problem,
)
from ._model.problem import OptimalControlProblem as OptimalControlProblem
from ._shooting.conjugate import (
    conjugate_points as conjugate_points,
    ConjugatePoints as ConjugatePoints,
)
from ._shooting.constrained import (
    ConstrainedSolution as ConstrainedSolution,
    solve_constrained as solve_constrained,
)
from ._shooting.continuation_newton import ContinuationNewton as ContinuationNewton
from ._shooting.multi_arc import (
    Arcs as Arcs,
    multi_arc as multi_arc,
    structure_of as structure_of,
)
from ._shooting.sensitivity import (
    Sensitivity as Sensitivity,
    sensitivity as sensitivity,
)
from ._shooting.shooting import solve as solve
from ._sweeps.arclength import Arclength as Arclength, Branch as Branch
from ._sweeps.batching import (
    Independent as Independent,
    SweepInterrupted as SweepInterrupted,
)
from ._sweeps.constrained_sweep import ConstrainedSweep as ConstrainedSweep
from ._sweeps.continuation import Continuation as Continuation
from ._sweeps.progress import (
    AbstractProgressMeter as AbstractProgressMeter,
    NoProgressMeter as NoProgressMeter,
    TextProgressMeter as TextProgressMeter,
    TqdmProgressMeter as TqdmProgressMeter,
)
from ._sweeps.sweep import sweep as sweep


__version__ = "0.1.0"
