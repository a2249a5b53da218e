"""The public face of the shooting layer: boundary-value problems and `solve`.

The implementation lives in the private module `tdstar._shooting`; everything public
is also exported from `tdstar` itself, which is the one API.
"""

from ._shooting import (
    BVP as BVP,
    Fixed as Fixed,
    load as load,
    ShootingError as ShootingError,
    solve as solve,
    Solution as Solution,
)
