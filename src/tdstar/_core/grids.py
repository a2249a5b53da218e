"""Node times and the straight path between two states: computed on the host where
the values are concrete, in the caller's program where they are traced.
"""


import jax.numpy as jnp
import numpy as np

from .checks import as_array, is_traced


def uniform_grid(t0, horizon, n: int):
    """The times `t0 + horizon * k / n`, `k = 0..n`.

    Concrete times are computed in numpy (the same IEEE operations, without compiling
    a small program per operation on first use); traced ones in the caller's program.
    """
    s = np.arange(n + 1) / n
    if is_traced((t0, horizon)):
        return t0 + horizon * s
    return as_array(np.asarray(t0) + np.asarray(horizon) * s)


def linear_path(m0, v0, m1, v1, ts, t0, horizon):
    """The straight line between two ends at the times `ts`, for default guesses.

    A component fixed at one end only (masks `m0`, `m1`, values `v0`, `v1`) takes
    that end's value at both; free at both, zero. Returns `(states, rates)`, both of
    shape `(len(ts), n)`: the states at `ts` and their (constant) rate of change.
    Concrete values in numpy (numpy arrays out), traced ones in the caller's program,
    as `uniform_grid`.
    """
    values = (v0, v1, ts, t0, horizon)
    xp = jnp if is_traced(values) else np
    v0, v1, ts, t0, horizon = (x if xp is jnp else np.asarray(x) for x in values)
    a = xp.where(m0, v0, xp.where(m1, v1, 0.0))
    b = xp.where(m1, v1, xp.where(m0, v0, 0.0))
    s = ((ts - t0) / horizon)[:, None]
    states = (1 - s) * a[None, :] + s * b[None, :]
    return states, xp.broadcast_to((b - a) / horizon, states.shape)
