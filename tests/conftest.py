"""Test configuration: float64 everywhere (tdstar also enables it on import)."""

import jax

jax.config.update("jax_enable_x64", True)
