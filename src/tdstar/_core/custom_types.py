"""Array type aliases shared across tdstar."""

from typing import Any

from jaxtyping import Array, ArrayLike, Float, PyTree, Real


Args = PyTree[Any]
State = Float[Array, " n2"]
"""The flat state `z = (q, y, pq, py)` on T*D, of size `2 (nq + ny)`."""
Scalar = Float[Array, ""]
RealScalarLike = Real[ArrayLike, ""]
