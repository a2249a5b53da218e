"""Terminal costs: `tdstar.BVP(..., terminal_cost=phi)`, `J = int L dt + phi(x(t1))`.

With tdstar's convention `H = p.f - L` (the maximum principle's normal case,
`p = -lambda` for the adjoint `lambda` of the minimisation), a free component `x_i`
of the end `x = (q, y)` at `t1` has the transversality condition

    p_i(t1) = -d phi / d x_i (x(t1)),

which for `phi = 0` is the `p_i = 0` of `tdstar.Fixed` (derivation: the first
variation of `J` in the end point is `(lambda(t1) - dphi/dx) . dx(t1)` with
`lambda = dphi/dx` at a free end; Bryson and Ho, Applied Optimal Control, section
2.3; Liberzon, Calculus of Variations and Optimal Control Theory, section 4.2.6).
`phi(q, y, args)` does not depend on time, so a free final time keeps its condition
`H(z(t1)) = 0` (the general one is `H(t1) + d phi / d t1 = 0`).

A component that the end fixes cannot be changed by the minimisation, so a terminal
cost that depends on it is refused, naming it (`check_terminal_cost`): its value
would be a constant, and most likely the end was meant to leave it free.
"""

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from .._core.dependence import dependence


def terminal_parts(nq: int, ny: int, x):
    """`(q, y)` of an end state `x = (q, y)`."""
    return x[:nq], x[nq : nq + ny]


def terminal_value(phi, nq: int, ny: int, x, args):
    """`phi(q, y, args)` at `x = (q, y)`, checked to be a real scalar.

    **Raises:** `ValueError` naming `terminal_cost` if it does not return one.
    """
    value = jnp.asarray(phi(*terminal_parts(nq, ny, x), args))
    if value.shape != () or not jnp.issubdtype(value.dtype, jnp.floating):
        raise ValueError(
            "`terminal_cost(q, y, args)` must return a real scalar; it returned "
            f"shape {value.shape}, dtype {value.dtype}."
        )
    return value


def terminal_gradient(phi, nq: int, ny: int, x, args):
    """`d phi / d (q, y)` at `x`, shape `(nq + ny,)`."""
    return jax.grad(lambda x_: terminal_value(phi, nq, ny, x_, args))(x)


_CHECKED: dict = {}


def _stand_in(tree):
    # Values of the right shapes for `dependence` (only the program matters).
    def leaf(x):
        if hasattr(x, "shape") and hasattr(x, "dtype"):
            return np.ones(np.shape(x), x.dtype)
        return x

    return jtu.tree_map(leaf, tree)


def check_terminal_cost(phi, nq: int, ny: int, fixed, args) -> None:
    """Refuse a terminal cost that depends on a component that the end fixes
    (module docstring), read off its program (`tdstar._core.dependence`: a proof of
    independence, not a sampled estimate), once per function, mask and kind of
    `args`.

    **Raises:** `ValueError` naming `terminal_cost` and the fixed components it
    depends on.
    """
    fixed = tuple(bool(b) for b in np.asarray(fixed))
    shapes = jtu.tree_map(lambda x: (np.shape(x), str(getattr(x, "dtype", ""))),
                          args)
    try:
        key = (phi, fixed, nq, ny, jtu.tree_structure(args), str(shapes))
        hash(key)
    except TypeError:
        key = None
    if key is not None and key in _CHECKED:
        return
    n = nq + ny
    x = np.full(n, 0.5)
    _, (mask,) = dependence(
        lambda x_, a: terminal_value(phi, nq, ny, x_, a),
        (x, _stand_in(args)), (np.arange(n), n), n + 1)
    names = [f"q[{i}]" for i in range(nq)] + [f"y[{a}]" for a in range(ny)]
    bad = [names[i] for i in range(n) if fixed[i] and mask[i]]
    if bad:
        raise ValueError(
            f"`terminal_cost` depends on {', '.join(bad)}, which `end` fixes: a "
            "terminal cost can only weigh components left free at t1 (their "
            "transversality condition is `p = -d terminal_cost / dx`). Leave them "
            "free in `end` (`q=None`, `free_q=...`, `free_y=...`), or drop them from "
            "the terminal cost."
        )
    if key is not None:
        if len(_CHECKED) >= 256:
            _CHECKED.pop(next(iter(_CHECKED)))
        _CHECKED[key] = True
