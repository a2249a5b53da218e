"""The second-order test (`tdstar.conjugate_points`) on the obstacle extremal, against
the solve that found it and against one flow with its Jacobian.

The paper's obstacle problem at kappa = 0.25 (8 segments x 8 GL3 steps, the solver's
default). In one run, after compilation: the median time of `conjugate_points` on the
converged extremal (default grid: the 65 step points), of the cold solve (Dogleg from
the bent path, as in bench_obstacle.py), of the warm solve (Newton from the
kappa = 0.24 solution), and of one flow over [0, 1] on the same 64 steps with its full
Jacobian (`jax.jacfwd` of `tdstar.flow`, jitted): the goal is that the test costs at
most that. Compile times separately. Writes its section of BENCHMARKS.md.

Run: `python benchmarks/bench_conjugate.py`.
"""

import os
import statistics
import sys
import time

import jax
import numpy as np
import optimistix as optx

import tdstar


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
from _common import machine, write_section  # noqa: E402
from chaplygin_obstacle import lower_right_path, obstacle_problem  # noqa: E402

from tdstar._conjugate import _analyse_grid, _start_directions  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

DOGLEG = optx.Dogleg(rtol=1e-10, atol=1e-10)


def first_and_median(fn, repeats):
    """`(first call seconds, median of `repeats` later calls, last output)`."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return first, statistics.median(times), out


def main():
    bvp = obstacle_problem()
    kappa = {"kappa": 0.25}

    c_cold, t_cold, sol = first_and_median(
        lambda: tdstar.solve(bvp, kappa, guess=lower_right_path, root_finder=DOGLEG),
        10,
    )
    # The first Newton solve compiles (Dogleg and Newton are different programs).
    start = time.perf_counter()
    previous = jax.block_until_ready(tdstar.solve(bvp, {"kappa": 0.24}, guess=sol))
    c_warm = time.perf_counter() - start
    _, t_warm, warm = first_and_median(
        lambda: tdstar.solve(bvp, kappa, guess=previous), 20
    )
    assert bool(sol.converged) and bool(warm.converged)

    c_cp, t_cp, cp = first_and_median(lambda: tdstar.conjugate_points(bvp, sol), 20)
    assert cp.conjugate_times.size == 0 and bool(cp.locally_optimal)

    # The compiled part alone (fields, test function, Legendre eigenvalues), without
    # the input checks, the search on the host and the dispatch around it.
    E = _start_directions(bvp)
    _, t_core, _ = first_and_median(
        lambda: _analyse_grid(bvp.problem, sol, sol.args, E, sol.steps, 1), 20
    )

    ham = bvp.hamiltonian
    total_steps = (len(sol.ts) - 1) * sol.steps
    flow_jac = jax.jit(jax.jacfwd(
        lambda z0, args: tdstar.flow(ham, z0, 0.0, 1.0, args, steps=total_steps)
    ))
    c_flow, t_flow, _ = first_and_median(lambda: flow_jac(sol.zs[0], sol.args), 20)

    c_check, t_check, checked = first_and_median(
        lambda: tdstar.solve(bvp, kappa, guess=previous, check_second_order=True), 20
    )
    assert checked.conjugate_times.size == 0

    ms = lambda s: f"{1e3 * s:.1f} ms"  # noqa: E731
    rows = [
        ("`tdstar.conjugate_points(bvp, sol)`", t_cp, c_cp),
        ("of which its compiled program (fields, test function, Legendre)", t_core,
         float("nan")),
        ("one flow over [0, 1] (64 steps) with its full Jacobian, jitted", t_flow,
         c_flow),
        (f"`tdstar.solve`, cold (Dogleg, {int(sol.iterations)} iterations)", t_cold,
         c_cold),
        (f"`tdstar.solve`, warm from kappa = 0.24 (Newton, {int(warm.iterations)} "
         "iterations)", t_warm, c_warm),
        ("the same warm solve with `check_second_order=True`", t_check, c_check),
    ]
    table = "\n".join(
        f"| {name} | {ms(t)} | {'-' if np.isnan(c) else f'{c:.1f} s'} |"
        for name, t, c in rows
    )
    title = "Conjugate points on the obstacle extremal"
    text = f"""## {title} (`benchmarks/bench_conjugate.py`)

Machine: {machine()}; load average {os.getloadavg()[0]:.1f} at the end of the run (above
the core count, other processes shared the cores: absolute times are inflated, the
ratios less so). Command: `python benchmarks/bench_conjugate.py`.

kappa = 0.25, 8 segments x 8 GL3 steps; `conjugate_points` on the default grid (the
{len(cp.ts)} step points: Jacobi fields, test function, Legendre condition; no
conjugate time, so no root finding). Medians of 20 calls after compilation (cold
solve: 10).

| what | median time | compile (first call) |
| --- | --- | --- |
{table}

The test costs {t_cp / t_flow:.2f}x one flow with its Jacobian (goal: at most 1x), its
compiled program {t_core / t_flow:.2f}x: it pushes forward the 5 costate directions,
not all 10, but a step's cost is mostly its stage solve and the factorisation that the
tangents share, so fewer tangents save little; the rest is the input checks and the
dispatch on the host. Against the solves: {t_cp / t_warm:.2f}x the warm solve,
{t_cp / t_cold:.2f}x the cold one.
"""
    print(text)
    write_section("bench_conjugate", text)
    np.testing.assert_equal(np.asarray(cp.det_sign[1:]), 1.0)


if __name__ == "__main__":
    main()
