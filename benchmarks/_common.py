"""Shared benchmark helpers: timing medians after compilation, and BENCHMARKS.md
sections that each benchmark script rewrites between its own markers."""

import os
import platform
import statistics
import subprocess
import time

import jax


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCHMARKS_MD = os.path.join(ROOT, "BENCHMARKS.md")


def compile_and_median(fn, *args, repeats=20):
    """`(first-call seconds, median seconds of `repeats` later calls)`.

    The first call includes tracing and XLA compilation; the later ones are steady
    state. Every call is synchronised with `jax.block_until_ready`.
    """
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return first, statistics.median(times)


def solver_table(rows, digits: int = 1) -> list[str]:
    """A markdown table of solves: `rows` of `(name, median seconds, iterations,
    cost relative error, compile seconds or nan)`, times in ms to `digits`."""
    lines = ["| solver | median time | iterations | cost rel. error | compile |",
             "| --- | --- | --- | --- | --- |"]
    for name, t, iterations, error, compile_s in rows:
        c = "-" if compile_s != compile_s else f"{compile_s:.1f} s"  # nan: none
        lines.append(f"| {name} | {1e3 * t:.{digits}f} ms | {iterations} | "
                     f"{error:.1e} | {c} |")
    return lines


def machine() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                             capture_output=True, text=True).stdout.strip()
    except OSError:
        rev = "?"
    return (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"Python {platform.python_version()}, jax {jax.__version__}, commit {rev}")


def write_section(name: str, text: str) -> None:
    """Replace the section `name` of BENCHMARKS.md (appended if absent)."""
    begin, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    block = f"{begin}\n{text.rstrip()}\n{end}\n"
    if os.path.exists(BENCHMARKS_MD):
        content = open(BENCHMARKS_MD).read()
    else:
        content = "# Benchmarks\n\nEach section is written by the script it names.\n\n"
    if begin in content and end in content:
        head, rest = content.split(begin, 1)
        _, tail = rest.split(end, 1)
        content = head + block + tail.lstrip("\n")
    else:
        content = content.rstrip() + "\n\n" + block
    with open(BENCHMARKS_MD, "w") as f:
        f.write(content)


# XLA's small-while-loop threshold: loops run inline rather than through the thunk
# executor (README, "The first call, and the execution settings"). XLA reads its flags
# once per process and refuses this one as a per-program option (its
# `xla_backend_extra_options` is a map, which `compiler_options` cannot set: "not a
# valid message value", jax 0.10.2), so the rows under it run in a child process.
SMALL_LOOPS = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=1000000000"


def run_small_loops_child(script: str, *argv: str):
    """Run `python script *argv` in a child process with `SMALL_LOOPS` added to
    XLA_FLAGS; returns the JSON its last line of output holds."""
    import json
    import sys

    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " "
                                      + SMALL_LOOPS).strip())
    child = subprocess.run([sys.executable, os.path.abspath(script), *argv], env=env,
                           capture_output=True, text=True)
    if child.returncode:
        raise RuntimeError(f"{script} {' '.join(argv)} failed:\n{child.stderr}")
    return json.loads(child.stdout.strip().splitlines()[-1])


CHILD_FLAG = "--child-small-loops"


def here_and_with_small_loops(measure, script: str, argv=None):
    """`measure()` in this process and again in a child process under `SMALL_LOOPS`:
    `(here, child)`, both JSON-able. Called as that child (`CHILD_FLAG` the only
    argument), it prints its own `measure()` as JSON and returns `None`."""
    import json
    import sys

    argv = sys.argv[1:] if argv is None else argv
    if argv == [CHILD_FLAG]:
        print(json.dumps(measure()))
        return None
    here = measure()
    return here, run_small_loops_child(script, CHILD_FLAG)
