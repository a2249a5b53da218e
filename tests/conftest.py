"""Test configuration: float64 everywhere, and strict rank promotion.

tdstar does not switch JAX to float64 itself (entry points refuse float32), so the
tests do it here. Implicit rank promotion (adding a `(n,)` array to an `(m, n)` one
without saying so) is an error in the tests, so that no broadcast in tdstar happens by
accident.
"""

import atexit
import gc
import os
import shutil
import tempfile

import pytest


# The suite is compilation-bound, so XLA is asked to compile quickly:
# - its older LLVM-IR emitters instead of its MLIR fusion emitters, which compile
#   tdstar's programs in about half the time with the same numbers (BENCHMARKS.md,
#   "execution");
# - LLVM at -O0 (XLA's HLO optimisations are unchanged, and without fast-math the
#   machine code computes the same IEEE operations): half the backend compile, for
#   slower runs (README, "The first call, and the execution settings");
# - the LLVM module of a program generated in one piece rather than split into parts
#   for parallel code generation: with two workers on two cores there are no idle
#   threads to take the parts, and at -O0 the splitting costs more than it saves
#   (tests/test_free_time.py alone, two runs each: backend compile 27.1 and 25.6 s
#   split, 22.7 and 22.9 s whole; the file 59.2 and 55.7 s against 53.2 and 52.8 s).
# XLA reads its flags once, when the backend starts, so this comes before anything
# runs on it. The benchmarks and the examples run at XLA's defaults.
#
# Users run at XLA's defaults (fusion emitters, -O2 or so, vectorised code), where the
# last bits may differ: the tests marked `user_xla` (those that claim bit-for-bit or
# tight agreement) run a second time in a child process with the flags the suite was
# started with (tests/test_user_xla.py), which sets TDSTAR_TEST_USER_XLA=1. The flags
# the suite was started with are kept in TDSTAR_TEST_XLA_FLAGS_BEFORE (set once: the
# xdist workers inherit the changed XLA_FLAGS).
os.environ.setdefault("TDSTAR_TEST_XLA_FLAGS_BEFORE", os.environ.get("XLA_FLAGS", ""))
if os.environ.get("TDSTAR_TEST_USER_XLA") != "1":
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + " --xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
        + " --xla_cpu_parallel_codegen_split_count=1"
    ).strip()

import jax  # noqa: E402


jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# tdstar's persistent compilation cache (src/tdstar/_core/cache.py, on by default) in a
# folder of this run's own, made by the first process (pytest itself, before it starts
# the xdist workers, which inherit it with the environment, as do the tests' child
# processes) and removed when that process exits: a run never reads the programs of an
# earlier run or the user's own cache (~/.cache/tdstar), which would make a second run
# on the same machine faster than CI's from a fresh clone, and leaves nothing behind.
# Within the run the two workers, and the files of one worker, load what another
# compiled (an equal BVP built again in another file, the sharded and user_xla child
# processes): the whole suite, 2-core machine, loaded by other work, workers' CPU time
# 303 s with it against 325 s with TDSTAR_CACHE=0 (writing the ~100 MB of entries
# costs less than the compilations it saves). TDSTAR_CACHE=0 still turns it off.
# (JAX's own persistent cache stays off: writing its entries cost about as much as
# the compiles they saved.)
if "TDSTAR_TEST_CACHE_DIR" not in os.environ:
    os.environ["TDSTAR_TEST_CACHE_DIR"] = tempfile.mkdtemp(prefix="tdstar-tests-")
    atexit.register(shutil.rmtree, os.environ["TDSTAR_TEST_CACHE_DIR"],
                    ignore_errors=True)
os.environ["TDSTAR_CACHE_DIR"] = os.environ["TDSTAR_TEST_CACHE_DIR"]
# A program found by its call key (src/tdstar/_core/fingerprint.py: loaded without
# tracing) is traced anyway in the tests, and its text key compared with the entry
# found: an unequal one fails the test that called it. The whole suite thus checks
# that equal call keys are equal programs, at the cost of the tracing the call keys
# save elsewhere (tests/test_call_keys.py and tests/test_cache.py test the path
# without the check).
os.environ.setdefault("TDSTAR_CACHE_CHECK_CALLS", "1")


# Python's cyclic garbage collector, at its default thresholds (700, 10, 10), ran a
# full collection 25-27 times in each worker, each traversing the worker's growing
# heap of compiled programs, traces and caches (3 GB): 18-23 s of CPU per worker.
# Collected less often (a young collection per 10000 allocations, a full one after
# 2000 young ones), 3-5 s, for the same peak memory (the whole suite, two runs each:
# GC's CPU 41 and 42 s over both workers against 9 and 7 s; workers' CPU 429 and 450 s
# against 412 and 338 s, the machine shared with other work). Garbage is still
# collected: this changes when, not what.
gc.set_threshold(10_000, 20, 100)


# The files, heaviest first, by the CPU time of each in an xdist worker (2-core
# machine, 2026-12-24, the whole suite with this run's compilation cache, the machine
# shared with other work): nonholonomic 70 s, direct 58, sweeps 49 (and its 4-device
# child process beside it), symplectic 28, free_time 28, block_linear 25,
# shooting 21, bounds 20, arcs_conjugate 20, conjugate 17, errors 16, then those that
# wait for child processes (user_xla 14 s, cache 8 s of wall time), compile_once 11,
# interrupts 11, arclength 8, files 6, hamiltonians 2; the files of 2026-12-24's
# second session by their CPU time alone (constraints ~54 s, control ~49, kinematic
# ~35, terminal_cost ~29, globalised ~15; docs and layers read files only).
# pytest-xdist hands whole files to the two workers in collection order
# (`--dist loadfile --no-loadscope-reorder` in pyproject.toml), each worker holding
# its next file while it runs one: the longest first, the short ones last fill in,
# so that both workers finish together. A file not listed runs last.
HEAVIEST_FIRST = ("test_nonholonomic.py", "test_direct.py", "test_sweeps.py",
                  "test_constraints.py", "test_receding_horizon.py",
                  "test_boundary_arcs.py", "test_control.py", "test_kinematic.py",
                  "test_symplectic.py", "test_free_time.py", "test_terminal_cost.py",
                  "test_block_linear.py", "test_cost_error.py", "test_globalised.py",
                  "test_shooting.py", "test_bounds.py", "test_arcs_conjugate.py",
                  "test_conjugate.py", "test_errors.py", "test_user_xla.py",
                  "test_cache.py", "test_compile_once.py", "test_interrupts.py",
                  "test_arclength.py", "test_files.py", "test_hamiltonians.py",
                  "test_structure.py", "test_constraint_limits.py",
                  "test_call_keys.py", "test_docs.py", "test_layers.py")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "user_xla: also run at XLA's default flags (tests/test_user_xla.py)")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVIEST_FIRST)}
    # A stable sort: the tests of a file keep their order.
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session):
    # An xdist worker's last act, after its results are sent, is pytest's final
    # garbage collection (two passes, `_pytest/unraisableexception.py`) over its heap:
    # 2-6 s on the last worker to finish, on the run's critical path. Its only use is
    # a warning printed after the summary for an exception raised in the `__del__` of
    # cyclic garbage, which never changes the outcome (the exit status stays 0). So the
    # worker's objects are frozen (`gc.freeze`: left out of every later collection).
    # A run without xdist keeps the final collection.
    if os.environ.get("PYTEST_XDIST_WORKER"):
        gc.freeze()
