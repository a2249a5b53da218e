"""The public face of the shooting layer: boundary-value problems and `solve`.

The implementation lives in `tdstar._bvp` and `tdstar._shooting`; everything public
is also exported from `tdstar` itself, which is the one API.
"""

from ._bvp.bvp import BVP as BVP, Fixed as Fixed
from ._bvp.solution import load as load, Solution as Solution
from ._core.results import ShootingError as ShootingError
from ._shooting.shooting import solve as solve
