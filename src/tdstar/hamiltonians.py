"""The public face of the model layer (`tdstar._model`): `Hamiltonian`, the problems
built from mechanics, and the paper's systems, hand-written and built.

Everything here is also exported from `tdstar` itself, which is the one API.
"""

from ._model.hamiltonian import Hamiltonian as Hamiltonian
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
