"""The public face of the Hamiltonian layer: `Hamiltonian` and the paper's systems.

The implementation lives in the private module `tdstar._hamiltonian`; everything
public is also exported from `tdstar` itself, which is the one API.
"""

from ._model.hamiltonian import (
    chaplygin_obstacle as chaplygin_obstacle,
    chaplygin_sleigh as chaplygin_sleigh,
    cvt as cvt,
    Hamiltonian as Hamiltonian,
)
