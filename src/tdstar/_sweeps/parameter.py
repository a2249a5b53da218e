"""The parameter that pseudo-arclength continuation follows, inside `args`: its path
of keys (`"lam"` or `("gains", 0)`), and how it is read, checked and replaced.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np


def _as_path(parameter):
    return parameter if isinstance(parameter, tuple) else (parameter,)


def _get(args, path, *, check=True):
    node = args
    for i, key in enumerate(path):
        try:
            if isinstance(node, (dict, list, tuple)) or not isinstance(key, str):
                node = node[key]
            else:
                node = getattr(node, key)
        except (KeyError, IndexError, TypeError, AttributeError):
            if not check:
                raise
            where = "args" + "".join(f"[{k!r}]" for k in path[:i])
            keys = (f"; its keys are {sorted(map(repr, node))}"
                    if isinstance(node, dict) else "")
            raise ValueError(
                f"`Arclength(parameter={_show(path)})`: `{where}` has no {key!r}"
                f"{keys}. `args` must hold the parameter's starting value there."
            ) from None
    return node


def _show(path):
    return repr(path[0]) if len(path) == 1 else repr(path)


def _with(args, path, value):
    return eqx.tree_at(lambda a: _get(a, path, check=False), args, value)


def parameter_start(args, parameter):
    """The starting value of the parameter in `args`, checked.

    **Raises:** `ValueError` if `args` has no such entry, or it is not a real scalar.
    """
    path = _as_path(parameter)
    if args is None:
        raise ValueError(
            f"`Arclength(parameter={_show(path)})` follows a parameter in `args`, but "
            "`args` is None: give its starting value, e.g. `{'lam': 1.0}`."
        )
    value = _get(args, path)
    name = "args" + "".join(f"[{k!r}]" for k in path)
    if isinstance(value, (bool, np.bool_)) or not eqx.is_array_like(value):
        raise ValueError(f"`{name}`, the followed parameter, must be a real scalar; "
                         f"got {value!r}.")
    x = jnp.asarray(value)
    if x.shape != ():
        raise ValueError(
            f"`{name}`, the followed parameter, must be a scalar (its starting value: "
            f"in arclength mode `args` holds the starting value, not an array of "
            f"values); got shape {x.shape}."
        )
    if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype,
                                                                    jnp.integer)):
        raise ValueError(f"`{name}`, the followed parameter, must be real; got dtype "
                         f"{x.dtype}.")
    return x.astype(float)
