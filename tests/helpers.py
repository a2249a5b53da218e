"""Shared test helpers: tree comparison, random points, finite differences."""

import jax
import jax.numpy as jnp
import numpy as np


def max_abs_diff(a, b) -> float:
    """The largest absolute difference between two pytrees of arrays."""
    leaves = jax.tree_util.tree_leaves(
        jax.tree_util.tree_map(lambda x, y: jnp.max(jnp.abs(x - y)), a, b)
    )
    return float(max(leaves)) if leaves else 0.0


def random_states(key, n: int, size: int, scale: float = 1.0) -> np.ndarray:
    """`n` random flat states of the given size, normal with the given scale."""
    return np.asarray(scale * jax.random.normal(key, (n, size)))


def central_difference_gradient(fn, x: np.ndarray, step: float = 1e-5) -> np.ndarray:
    """The gradient of a scalar function by fourth-order central differences."""
    x = np.asarray(x, dtype=float)
    grad = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = step
        grad[i] = (
            -fn(x + 2 * e) + 8 * fn(x + e) - 8 * fn(x - e) + fn(x - 2 * e)
        ) / (12 * step)
    return grad
