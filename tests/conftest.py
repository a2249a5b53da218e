"""Test configuration: float64 everywhere, and strict rank promotion.

tdstar does not switch JAX to float64 itself (entry points refuse float32), so the
tests do it here. Implicit rank promotion (adding a `(n,)` array to an `(m, n)` one
without saying so) is an error in the tests, so that no broadcast in tdstar happens by
accident.
"""

import os


# XLA's older LLVM-IR emitters instead of its MLIR fusion emitters: the suite is
# compilation-bound, and they compile tdstar's programs in about half the time with
# the same numbers (BENCHMARKS.md, "execution"). XLA reads its flags once, when the
# backend starts, so this comes before anything runs on it.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"
).strip()

import jax  # noqa: E402


jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# One persistent compilation cache for the test run, inside the checkout: the two
# pytest-xdist workers (and a later run) reuse each other's compiled programs where
# their files solve the same configuration. Entries are keyed by the program and the
# JAX version, so a hit is the same executable a fresh compile would give.
jax.config.update(
    "jax_compilation_cache_dir",
    os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                 ".pytest_cache", "jax"),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
