"""A small autodiff helper shared by the custom JVP rules."""

import equinox as eqx
import jax
import jax.tree_util as jtu


def jvp_nonzero(fn, primal, tangent):
    """`jax.jvp(fn, (primal,), (tangent,))[1]` where `None` leaves of `tangent` are
    symbolic zeros, as equinox's `filter_custom_jvp` passes them.

    Only the leaves with a tangent are differentiated; the rest are held fixed.
    """
    is_none = lambda t: t is None  # noqa: E731
    diff = jtu.tree_map(
        lambda t, p: None if t is None else p, tangent, primal, is_leaf=is_none
    )
    rest = jtu.tree_map(
        lambda t, p: p if t is None else None, tangent, primal, is_leaf=is_none
    )
    _, out = jax.jvp(lambda d: fn(eqx.combine(d, rest)), (diff,), (tangent,))
    return out
