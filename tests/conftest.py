"""Test configuration: float64 everywhere, and strict rank promotion.

tdstar does not switch JAX to float64 itself (entry points refuse float32), so the
tests do it here. Implicit rank promotion (adding a `(n,)` array to an `(m, n)` one
without saying so) is an error in the tests, so that no broadcast in tdstar happens by
accident.
"""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
