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

# No persistent compilation cache: writing an entry costs about as much as the compile
# it saves (tests/test_shooting.py alone: 69 s with the cache in the checkout, even
# with only its 12 programs over 1 s written, against 39-41 s without), and the two
# pytest-xdist workers, each taking whole files, rarely compile the same program.
