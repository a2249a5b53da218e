"""Checks of user input at trace time, the one way an entry point fails with
`throw=True`, and the turning of Python numbers in `args` into arrays.
"""

from typing import Any

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array


X64_LINE = 'jax.config.update("jax_enable_x64", True)'


def check_x64(where: str) -> None:
    """Raise unless JAX computes in float64.

    tdstar does not switch JAX's global precision itself (that would change the
    results of unrelated code in the same program); it refuses to run in float32,
    where the shooting method silently loses half of its digits.

    **Raises:** `ValueError` naming `where` and the one line that enables float64.
    """
    if not jax.config.read("jax_enable_x64"):
        raise ValueError(
            f"`{where}` needs float64, but JAX is in float32 mode "
            "(`jax_enable_x64` is off). Put\n"
            f"    import jax; {X64_LINE}\n"
            "at the top of your program, before any array is created (or set the "
            "environment variable JAX_ENABLE_X64=1)."
        )


def check_float(name: str, x: Any) -> Array:
    """Trace-time dtype check: real floating point, float64 (no silent casts).

    Python floats and lists of them become float64 arrays, and a weakly typed float64
    the float64 array of its value; integer, boolean, complex and float32/float16
    arrays are refused with a message naming `name`.
    """
    if isinstance(x, (float, int)) and not isinstance(x, bool):
        x = np.asarray(x, dtype=float)
    elif isinstance(x, (list, tuple)):
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.integer) and not np.issubdtype(x.dtype, np.bool_):
            x = x.astype(float)
    # A weakly typed float64 (`jnp.asarray(1.0)`) as the float64 it is: a program
    # compiled for one is compiled again for the other (`strong`).
    x = as_array(strong(x))
    if jnp.issubdtype(x.dtype, jnp.complexfloating):
        raise ValueError(
            f"`{name}` has complex dtype {x.dtype}; tdstar works on real states "
            "(float64)."
        )
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(
            f"`{name}` has dtype {x.dtype}; it must be a real floating dtype "
            "(float64). Integer states would be silently truncated: pass floats, "
            "e.g. `jnp.asarray(z, dtype=float)`."
        )
    if x.dtype != jnp.float64:
        raise ValueError(
            f"`{name}` has dtype {x.dtype}; tdstar computes in float64 and does not "
            "cast silently: pass `x.astype(jnp.float64)` (and check that "
            f"`jax_enable_x64` is on: {X64_LINE})."
        )
    return x


def check_int(name: str, value: Any, minimum: int = 1, *, optional: bool = False):
    """A Python (or numpy) integer `>= minimum`, not a bool; `None` if `optional`.

    **Raises:** `ValueError` naming `name` and the value given.
    """
    if optional and value is None:
        return None
    if (
        isinstance(value, (bool, np.bool_))
        or not isinstance(value, (int, np.integer))
        or value < minimum
    ):
        what = "a positive int" if minimum == 1 else f"an int >= {minimum}"
        if optional:
            what += " or None"
        raise ValueError(f"`{name}` must be {what}; got {value!r}.")
    return int(value)


def check_instance(name: str, x: Any, cls: type, what: str):
    """`x`, or a `ValueError` naming the argument if it is not a `cls` (`what`: the
    public name, e.g. `"tdstar.BVP"`)."""
    if not isinstance(x, cls):
        raise ValueError(f"`{name}` must be a `{what}`; got {type(x).__name__}.")
    return x


def as_array(x):
    """`jnp.asarray(x)`, a NumPy array put on the device as it is: `jnp.asarray` of
    a NumPy array compiles a small copying program per shape (40-120 ms each on two
    cores, several in a first solve), `jax.device_put` none. The same dtype and
    values."""
    if isinstance(x, (np.ndarray, np.generic)) and x.dtype != object:
        return jax.device_put(x)
    return jnp.asarray(x)


def is_weak(x) -> bool:
    """Whether `x` is a weakly typed JAX array or tracer (`jnp.asarray(0.26)`, the
    result of arithmetic on Python scalars)."""
    return isinstance(x, (jax.Array, jax.core.Tracer)) and jax.typeof(x).weak_type


def strong(x):
    """A weakly typed `x` as the array of the same dtype and value that is not weak
    (concrete: a numpy array, without JAX dispatch); anything else unchanged.

    A program compiled for a float64 argument is compiled again for a weakly typed
    one (its type differs in `weak_type`, not in its values): so that
    `jnp.asarray(0.26)` and `0.26` meet the same program. In float64 code the weak
    type changes no value."""
    if not is_weak(x):
        return x
    if isinstance(x, jax.core.Tracer):
        return jax.lax.convert_element_type(x, x.dtype)
    return np.asarray(x)


def traced_args(tree):
    """`args` with every Python number made a float64 numpy array, and every weakly
    typed JAX array made the array of the same value that is not weak.

    `eqx.filter_jit` treats Python scalars as static: a new `kappa` given as a Python
    float, int or bool would otherwise recompile the whole solve. Ints and bools
    become floats as well, since a parameter of a Hamiltonian is a real number (and
    so does a weakly typed integer array, `jnp.asarray(2)`, the JAX form of a Python
    int). A weakly typed array (`jnp.asarray(0.26)`) would compile the solve again
    after the same value given as a Python float (`strong`). (numpy, not jnp: no
    JAX dispatch on the way in.)
    """

    def leaf(x):
        if isinstance(x, (float, int, bool, np.floating, np.integer)):
            return np.asarray(x, dtype=float)
        if is_weak(x) and jnp.issubdtype(x.dtype, jnp.integer):
            return strong(x).astype(float)
        return strong(x)

    return jtu.tree_map(leaf, tree)


def is_traced(tree) -> bool:
    """Whether any leaf of `tree` is a JAX tracer (we are inside a transformation)."""
    return any(isinstance(x, jax.core.Tracer) for x in jtu.tree_leaves(tree))


def throw_if_failed(tree, result, failed, make_error):
    """The one way tdstar's entry points fail when `throw=True`.

    Outside `jax.jit` (concrete values): raise `make_error()`, a Python exception
    whose message can quote the concrete numbers (residual reached, iterations,
    which points failed). Inside a user's `jit` (traced values): `result.error_if`,
    equinox's runtime error carrying the result's message, as diffrax does. Returns
    `tree` unchanged when nothing failed.
    """
    if is_traced(failed):
        return result.error_if(tree, failed)
    if bool(np.any(np.asarray(failed))):
        raise make_error()
    return tree
