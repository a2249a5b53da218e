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


def first_call(fn):
    """`(seconds of the first call (tracing and compilation included), output)`."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - start, out


def interleaved_medians(fns, rounds):
    """The median time of each function over `rounds` rounds, each round calling every
    function once in turn: on a machine whose load changes (this one is shared), every
    function sees the same load, so that their ratios stay meaningful."""
    times = [[] for _ in fns]
    for _ in range(rounds):
        for k, fn in enumerate(fns):
            start = time.perf_counter()
            jax.block_until_ready(fn())
            times[k].append(time.perf_counter() - start)
    return [statistics.median(t) for t in times]


def main():
    bvp = obstacle_problem()
    kappa = {"kappa": 0.25}

    cold = lambda: tdstar.solve(  # noqa: E731
        bvp, kappa, guess=lower_right_path, root_finder=DOGLEG)
    c_cold, sol = first_call(cold)
    # The first Newton solve compiles (Dogleg and Newton are different programs).
    c_warm, previous = first_call(
        lambda: tdstar.solve(bvp, {"kappa": 0.24}, guess=sol))
    warm = lambda: tdstar.solve(bvp, kappa, guess=previous)  # noqa: E731
    warm_sol = warm()
    assert bool(sol.converged) and bool(warm_sol.converged)

    test = lambda: tdstar.conjugate_points(bvp, sol)  # noqa: E731
    c_cp, cp = first_call(test)
    assert cp.conjugate_times.size == 0 and bool(cp.locally_optimal)

    # The compiled part alone (fields, test function, Legendre eigenvalues), without
    # the input checks, the search on the host and the dispatch around it.
    E = _start_directions(bvp)
    core = lambda: _analyse_grid(  # noqa: E731
        bvp.problem, sol, sol.args, E, sol.steps, 1)
    core()

    ham = bvp.hamiltonian
    total_steps = (len(sol.ts) - 1) * sol.steps
    flow_jac = jax.jit(jax.jacfwd(
        lambda z0, args: tdstar.flow(ham, z0, 0.0, 1.0, args, steps=total_steps)
    ))
    c_flow, _ = first_call(lambda: flow_jac(sol.zs[0], sol.args))

    check = lambda: tdstar.solve(  # noqa: E731
        bvp, kappa, guess=previous, check_second_order=True)
    c_check, checked = first_call(check)
    assert checked.conjugate_times.size == 0

    t_cp, t_core, t_flow, t_warm, t_check = interleaved_medians(
        [test, core, lambda: flow_jac(sol.zs[0], sol.args), warm, check], 30)
    (t_cold,) = interleaved_medians([cold], 10)
    warm = warm_sol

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
conjugate time, so no root finding). Medians of 30 rounds after compilation, each
round calling every row once in turn (cold solve: 10 calls).

| what | median time | compile (first call) |
| --- | --- | --- |
{table}

The test costs {t_cp / t_flow:.2f}x one flow with its Jacobian (goal: at most 1x), its
compiled program {t_core / t_flow:.2f}x (it pushes forward the 5 costate directions, not
all 10, but most of a step's cost is its stage solve, which the tangents share); the
rest is the input checks and the dispatch on the host. Against the solves:
{t_cp / t_warm:.2f}x the warm solve, {t_cp / t_cold:.2f}x the cold one. (On this shared
machine repeated runs differ by up to 2x in absolute times.)
"""
    print(text)
    write_section("bench_conjugate", text)
    np.testing.assert_equal(np.asarray(cp.det_sign[1:]), 1.0)


if __name__ == "__main__":
    main()
