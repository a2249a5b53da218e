"""The second-order test on the obstacle extremal, against the solve that found it and
against one flow with its Jacobian.

The paper's obstacle problem at kappa = 0.25 (8 segments x 8 GL3 steps, the solver's
default). In one run, after compilation, interleaved: the median time of the warm solve
(Newton from the kappa = 0.24 solution) with and without `check_second_order=True`
(whose final pass computes the Jacobi fields along with the flows and the cost), of
`conjugate_points` on a converged extremal afterwards (default grid: the 65 step
points; it must flow the extremal again), of the cold solve (Dogleg from the bent path,
as in bench_obstacle.py), and of one flow over [0, 1] on the same 64 steps with its full
Jacobian (`jax.jacfwd` of `tdstar.flow`, jitted). Issue 14's goal: the test costs at
most one extra flow with its Jacobian. Compile times separately. Writes its section of
BENCHMARKS.md.

Run: `python benchmarks/bench_conjugate.py`.
"""

import json
import os
import subprocess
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

from tdstar._shooting.conjugate import _analyse_grid, _start_directions  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

DOGLEG = optx.Dogleg(rtol=1e-10, atol=1e-10)


def first_call(fn):
    """`(seconds of the first call (tracing and compilation included), output)`."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - start, out


def interleaved_times(fns, rounds):
    """Every function's times over `rounds` rounds, each round calling every function
    once in turn: on a machine whose load changes (this one is shared), every function
    sees the same load, so that their ratios stay meaningful. Shape `(len(fns),
    rounds)`."""
    times = np.zeros((len(fns), rounds))
    for r in range(rounds):
        for k, fn in enumerate(fns):
            start = time.perf_counter()
            jax.block_until_ready(fn())
            times[k, r] = time.perf_counter() - start
    return times


def interleaved_medians(fns, rounds):
    """The median of each function's `interleaved_times`."""
    return list(np.median(interleaved_times(fns, rounds), axis=1))


def measure():
    """Every row's median and first-call time, and the paired extras; a dict."""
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
    assert checked.conjugate_times.size == 0 and bool(checked.locally_optimal)

    # The same with the explicit DOP853 (fixed steps, 8 x 8): its flow's derivative
    # costs no stage solve, so the tangents are most of it.
    rk = tdstar.RungeKutta()
    warm_rk = lambda: tdstar.solve(bvp, kappa, guess=previous, integrator=rk)  # noqa: E731
    c_warm_rk, _ = first_call(warm_rk)
    check_rk = lambda: tdstar.solve(  # noqa: E731
        bvp, kappa, guess=previous, integrator=rk, check_second_order=True)
    c_check_rk, checked_rk = first_call(check_rk)
    assert checked_rk.conjugate_times.size == 0 and bool(checked_rk.locally_optimal)
    flow_jac_rk = jax.jit(jax.jacfwd(
        lambda z0, args: tdstar.flow(ham, z0, 0.0, 1.0, args, integrator=rk,
                                     steps=total_steps)
    ))
    c_flow_rk, _ = first_call(lambda: flow_jac_rk(sol.zs[0], sol.args))

    rounds = 60
    times = interleaved_times(
        [test, core, lambda: flow_jac(sol.zs[0], sol.args), warm, check, warm_rk,
         check_rk, lambda: flow_jac_rk(sol.zs[0], sol.args)], rounds)
    (t_cp, t_core, t_flow, t_warm, t_check, t_warm_rk, t_check_rk,
     t_flow_rk) = np.median(times, axis=1)
    # What the check adds, paired within each round (the load drifts between rounds
    # more than the difference measured), as a ratio to that round's flow with its
    # Jacobian: the medians over the rounds.
    extra = np.median(times[4] - times[3])
    extra_ratio = np.median((times[4] - times[3]) / times[2])
    extra_rk = np.median(times[6] - times[5])
    extra_ratio_rk = np.median((times[6] - times[5]) / times[7])
    (t_cold,) = interleaved_medians([cold], 10)
    warm = warm_sol

    assert np.all(np.asarray(cp.det_sign[1:]) == 1.0)
    return dict(
        t_cp=t_cp, t_core=t_core, t_flow=t_flow, t_warm=t_warm, t_check=t_check,
        t_warm_rk=t_warm_rk, t_check_rk=t_check_rk, t_flow_rk=t_flow_rk,
        t_cold=t_cold, c_cp=c_cp, c_flow=c_flow, c_cold=c_cold, c_warm=c_warm,
        c_check=c_check, c_flow_rk=c_flow_rk, c_warm_rk=c_warm_rk,
        c_check_rk=c_check_rk, extra=extra, extra_ratio=extra_ratio,
        extra_rk=extra_rk, extra_ratio_rk=extra_ratio_rk,
        cold_iterations=int(sol.iterations), warm_iterations=int(warm.iterations),
        grid_points=len(cp.ts), rounds=rounds,
    )


def main():
    if "--json" in sys.argv:  # the one-core run, as a child process
        print("RESULT " + json.dumps(measure()))
        return
    m = measure()
    # The same on one core (`taskset -c 0`, a fresh process): XLA:CPU's two threads
    # slow these small programs down, the fused final pass most (measured here).
    child = subprocess.run(
        ["taskset", "-c", "0", sys.executable, os.path.abspath(__file__), "--json"],
        capture_output=True, text=True, check=True)
    one = json.loads(child.stdout.split("RESULT ", 1)[1])
    ms = lambda s: f"{1e3 * s:.1f} ms"  # noqa: E731
    names = [
        ("`tdstar.conjugate_points(bvp, sol)`", "t_cp", "c_cp"),
        ("of which its compiled program (fields, test function, Legendre)", "t_core",
         None),
        ("one flow over [0, 1] (64 steps) with its full Jacobian, jitted", "t_flow",
         "c_flow"),
        (f"`tdstar.solve`, cold (Dogleg, {m['cold_iterations']} iterations)", "t_cold",
         "c_cold"),
        (f"`tdstar.solve`, warm from kappa = 0.24 (Newton, {m['warm_iterations']} "
         "iterations)", "t_warm", "c_warm"),
        ("the same warm solve with `check_second_order=True`", "t_check", "c_check"),
        ("RungeKutta (DOP853), 8 x 8: one flow over [0, 1] (64 steps) with its full "
         "Jacobian, jitted", "t_flow_rk", "c_flow_rk"),
        ("RungeKutta (DOP853), 8 x 8: the warm solve (Newton)", "t_warm_rk",
         "c_warm_rk"),
        ("RungeKutta (DOP853), 8 x 8: the same with `check_second_order=True`",
         "t_check_rk", "c_check_rk"),
    ]
    table = "\n".join(
        f"| {name} | {ms(m[t])} | {ms(one[t])} | "
        f"{'-' if c is None else f'{m[c]:.1f} s'} |"
        for name, t, c in names
    )

    def verdict(r):
        return "met" if r <= 1 else "missed"

    title = "Conjugate points on the obstacle extremal"
    text = f"""## {title} (`benchmarks/bench_conjugate.py`)

Machine: {machine()}; load average {os.getloadavg()[0]:.1f} at the end of the run.
Command: `python benchmarks/bench_conjugate.py` (it runs itself again under
`taskset -c 0` for the one-core column).

kappa = 0.25, 8 segments x 8 GL3 steps; `conjugate_points` on the default grid (the
{m['grid_points']} step points: Jacobi fields, test function, Legendre condition; no
conjugate time, so no root finding). Medians of {m['rounds']} rounds after compilation,
each round calling every row once in turn (cold solve: 10 calls); the one-core column
is the same script in a process pinned to one core.

| what | median, two threads (default) | median, one core | compile (first call) |
| --- | --- | --- | --- |
{table}

What `check_second_order=True` adds to the warm solve (the median of the paired
differences within each round), against one flow with its Jacobian (issue 14's goal:
at most 1x):

| integrator | two threads | one core |
| --- | --- | --- |
| GaussLegendre(3) | {ms(m['extra'])}, {m['extra_ratio']:.2f}x ({verdict(m['extra_ratio'])}) | {ms(one['extra'])}, {one['extra_ratio']:.2f}x ({verdict(one['extra_ratio'])}) |
| RungeKutta (DOP853) | {ms(m['extra_rk'])}, {m['extra_ratio_rk']:.2f}x ({verdict(m['extra_ratio_rk'])}) | {ms(one['extra_rk'])}, {one['extra_ratio_rk']:.2f}x ({verdict(one['extra_ratio_rk'])}) |

That is {m['extra'] / m['t_warm']:.2f}x the GL3 solve itself ({one['extra'] / one['t_warm']:.2f}x on one core). The
solve's final pass computes the fields with the flows and the cost: each segment's
fundamental matrix at its step points (10 tangents pushed through all the segments at
once; with DOP853 all the segments are stepped together), chained from segment to
segment, then the test function and the Legendre condition on the grid, and a flag
for whether the grid brackets anything; with nothing bracketed the host reads three
numbers and locates nothing. These programs compile with XLA:CPU's default kernel
order: the sequential order they once had (it halved the check's cost on two threads
when the Gauss-Legendre program had many more kernels) no longer helps
(`bench_schedule`: the checked warm solve 0.98-1.06x with it). `conjugate_points` on the extremal afterwards costs {m['t_cp'] / m['t_flow']:.2f}x one flow with its
Jacobian (its compiled program {m['t_core'] / m['t_flow']:.2f}x: it must flow the extremal again; the rest
is the input checks and the dispatch on the host): {m['t_cp'] / m['t_warm']:.2f}x the warm solve,
{m['t_cp'] / m['t_cold']:.2f}x the cold one. (On this shared machine repeated runs differ by up to 2x in
absolute times.)
"""
    print(text)
    write_section("bench_conjugate", text)


if __name__ == "__main__":
    main()
