"""`tdstar.sweep` over 1000 values of kappa in [0.01, 0.5] on the paper's obstacle
problem, against a warm-started loop of `scipy.integrate.solve_bvp`.

In one run, after compilation (each tdstar figure is the median of later calls; the
compile time is the first call minus that median):

- continuation from kappa = 0.5 down to 0.01 (the default: `ContinuationNewton`, the
  quartic predictor), and with the secant predictor for comparison;
- independent solves, `tdstar.Independent()` ("map") and `Independent(vmap=True)`
  ("vmap"), from one guess (the kappa = 0.5
  solution) and from per-point guesses (each point from its neighbour's solution: the
  same work per point as continuation, without the loop-carried state);
- the RungeKutta (DOP853) continuations again in a child process under XLA's
  small-while-loop flag (`_common.SMALL_LOOPS`: process-wide, so not tdstar's default);
- scipy's collocation solver in a loop, each solve started from the previous point's
  solution, at the loosest tolerance whose costs are within 1e-8 (absolute) of the
  reference (checked on every 50th point; its time excludes the cost quadrature).

Accuracy: every tdstar cost is compared with a tight reference, the same continuation
on 8 x 48 GL3 steps. The default 8 x 8 steps are accurate to ~1e-9 for most of the
range but only to ~1e-5 at kappa = 0.01, where the path passes within 0.037 of the
obstacle centre; 8 x 16 steps meet 1e-8 everywhere, so the comparison with scipy at
equal accuracy uses those. Writes benchmarks/RESULTS_sweep.md (and its section of
BENCHMARKS.md with `--benchmarks-md`).

Run: `python benchmarks/bench_sweep.py [--points 1000] [--benchmarks-md]`.
"""

import argparse
import json
import os
import statistics
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np

import tdstar


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
from _common import (  # noqa: E402
    CHILD_FLAG,
    machine,
    run_small_loops_child,
    write_section,
)
from chaplygin_obstacle import obstacle_problem  # noqa: E402
from helpers import obstacle_scipy  # noqa: E402
from kappa_sweep import KAPPA_FIRST, KAPPA_LAST, start_solution  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

RESULTS_MD = os.path.join(HERE, "RESULTS_sweep.md")
COST_TOLERANCE = 1e-8  # absolute, "equal accuracy"
EQUAL_ACCURACY_STEPS = 16
RK_EQUAL_ACCURACY_STEPS = 12  # DOP853: 8 x 12 steps reach 3.6e-9, 8 x 10 1.5e-8
REFERENCE_STEPS = 48


def run_timed(fn, repeats):
    """`(first call, median of `repeats` later calls, last output)`."""
    start = time.perf_counter()
    out = fn()
    jax.block_until_ready(out.cost)
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        jax.block_until_ready(out.cost)
        times.append(time.perf_counter() - start)
    return first, (statistics.median(times) if times else first), out


def scipy_loop(kappas, start, tol):
    """solve_bvp over the kappas, each from the previous solution; returns the
    seconds, the solutions and their statuses."""
    t = np.linspace(0.0, 1.0, 41)
    x, y = t, np.asarray(start.states(jnp.asarray(t))).T
    sols = []
    begin = time.perf_counter()
    for kappa in kappas:
        sol, _ = obstacle_scipy(float(kappa), x, y, tol=tol, with_cost=False)
        sols.append(sol)
        if sol.status == 0:
            x, y = sol.x, sol.y
    return time.perf_counter() - begin, sols


def scipy_cost_errors(kappas, sols, reference, every, tol):
    errors = []
    # Every `every`-th point, and the last ten, nearest the obstacle (the hardest).
    n = len(kappas)
    for i in sorted(set(range(0, n, every)) | set(range(max(0, n - 10), n))):
        # The cost of scipy's solution: its interpolant, adaptive quadrature.
        _, cost = obstacle_scipy(float(kappas[i]), sols[i].x, sols[i].y, tol=tol)
        errors.append(abs(cost - float(reference.cost[i])))
    return np.asarray(errors)


def rk_loose_sweeps(bvp, start, args):
    """The RungeKutta (DOP853) continuations with ContinuationNewton at 1e-10, at 8 x 8
    and at the equal-accuracy steps: `[(steps, sweep thunk)]`."""
    rk = tdstar.RungeKutta()
    loose = tdstar.ContinuationNewton(rtol=1e-10, atol=1e-10)
    return [(steps, lambda steps=steps: tdstar.sweep(
        bvp, args, guess=start, integrator=rk, root_finder=loose, steps=steps))
        for steps in (8, RK_EQUAL_ACCURACY_STEPS)]


def small_loops_child(n, repeats):
    """In the child process under SMALL_LOOPS: the RungeKutta rows, as JSON."""
    bvp = obstacle_problem()
    start = start_solution(bvp)
    args = {"kappa": jnp.asarray(np.linspace(KAPPA_FIRST, KAPPA_LAST, n))}
    out = []
    for steps, fn in rk_loose_sweeps(bvp, start, args):
        first, median, sol = run_timed(fn, repeats)
        out.append(dict(steps=steps, first=first, median=median,
                        cost=np.asarray(sol.cost).tolist(),
                        converged=np.asarray(sol.converged).tolist()))
    print(json.dumps(out))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--vmap-points", type=int, default=100,
                        help="vmap runs on every (points / vmap-points)-th value only")
    parser.add_argument("--benchmarks-md", action="store_true")
    parser.add_argument(CHILD_FLAG, action="store_true",
                        help=argparse.SUPPRESS)  # the child process, see SMALL_LOOPS
    options = parser.parse_args(argv)
    n = options.points
    if options.child_small_loops:
        return small_loops_child(n, options.repeats)

    bvp = obstacle_problem()
    start = start_solution(bvp)
    kappas = np.linspace(KAPPA_FIRST, KAPPA_LAST, n)
    args = {"kappa": jnp.asarray(kappas)}
    reference = tdstar.sweep(bvp, args, guess=start, steps=REFERENCE_STEPS)
    assert bool(np.all(np.asarray(reference.converged)))
    ref_cost = np.asarray(reference.cost)

    rows = []

    def record(name, first, median, sol, note="", index=None):
        converged = np.asarray(sol.converged)
        error = np.abs(np.asarray(sol.cost) - ref_cost[index if index is not None
                                                        else slice(None)])
        on_branch = int(np.sum(converged & (error <= 1e-4)))
        rows.append(dict(
            name=name, total=median, per_point=median / converged.size,
            compile=first - median, points=converged.size,
            converged=int(converged.sum()), on_branch=on_branch,
            max_error=float(np.max(error[converged])) if converged.any() else np.nan,
            note=note,
        ))
        print(rows[-1], flush=True)
        return sol

    sweep = lambda **kw: (lambda: tdstar.sweep(bvp, args, **kw))  # noqa: E731
    first, median, cont = run_timed(sweep(guess=start), options.repeats)
    record("continuation, 8 x 8 steps (defaults: quartic predictor)", first, median,
           cont)
    first, median, sol = run_timed(
        sweep(guess=start, mode=tdstar.Continuation(predictor="secant")), 2
    )
    record("continuation, 8 x 8 steps, secant predictor", first, median, sol)
    first, median, sol = run_timed(
        sweep(guess=start, steps=EQUAL_ACCURACY_STEPS), 2
    )
    record(f"continuation, 8 x {EQUAL_ACCURACY_STEPS} steps (equal accuracy)", first,
           median, sol)
    # The explicit DOP853 with fixed steps (a lockstep integrator: all segments in one
    # loop, no stage solves), at 8 x 8 and at the steps meeting the cost tolerance.
    rk = tdstar.RungeKutta()
    first, median, sol = run_timed(sweep(guess=start, integrator=rk), options.repeats)
    record("continuation, RungeKutta (DOP853), 8 x 8 steps", first, median, sol)
    first, median, sol = run_timed(
        sweep(guess=start, integrator=rk, steps=RK_EQUAL_ACCURACY_STEPS), 2
    )
    record(f"continuation, RungeKutta (DOP853), 8 x {RK_EQUAL_ACCURACY_STEPS} steps "
           "(equal accuracy)", first, median, sol)
    # The same with the corrector's tolerances at 1e-10 instead of 1e-12: far below
    # the discretisation error, and about half the corrections.
    for steps, fn in rk_loose_sweeps(bvp, start, args):
        first, median, sol = run_timed(fn, options.repeats if steps == 8 else 2)
        record(f"continuation, RungeKutta (DOP853), 8 x {steps} steps"
               f"{' (equal accuracy)' if steps != 8 else ''}, ContinuationNewton "
               "tolerances 1e-10", first, median, sol)

    # Independent solves. From one guess: far from kappa = 0.5 they converge to other
    # extremals or not at all. From the neighbour's solution: continuation's work
    # per point without its carried state (the same compiled program: guesses are
    # always a batch).
    # vmap runs on a subset: on this CPU it is so much slower (a vmapped loop runs
    # until its slowest lane: 1000 points from one guess took 496 s, every lane
    # waiting for the ones that never converge) that 1000 points would dominate the
    # benchmark's run time; per-point figures are comparable.
    neighbours = jnp.concatenate([start.zs[None], cont.zs[:-1]])
    stride = max(1, n // options.vmap_points)
    for name, mode in (("map", tdstar.Independent()),
                       ("vmap", tdstar.Independent(vmap=True))):
        index = np.arange(0, n, stride) if mode.vmap else np.arange(n)
        sub = {"kappa": args["kappa"][index]}
        subset = "" if index.size == n else f" ({index.size} of the points)"

        def sweep_sub(mode=mode, **kw):
            return lambda: tdstar.sweep(bvp, sub, mode=mode, **kw)

        first, median, sol = run_timed(sweep_sub(guess=start), 0)
        record(f"{name}, 8 x 8, one guess (the kappa = 0.5 solution){subset}", first,
               first, sol, note="one call, compile included", index=index)
        first, median, sol = run_timed(sweep_sub(guess=neighbours[index]), 2)
        # (The first call here reuses the compiled program: no compile to report.)
        record(f"{name}, 8 x 8, per-point guesses (the neighbour's solution){subset}",
               median, median, sol, index=index)

    # The same RungeKutta rows in a child process under SMALL_LOOPS.
    child = run_small_loops_child(__file__, "--points", str(n), "--repeats",
                                  str(options.repeats), CHILD_FLAG)
    small_loop_rows = []
    for r in child:
        sol = types.SimpleNamespace(cost=np.asarray(r["cost"]),
                                    converged=np.asarray(r["converged"]))
        record(f"continuation, RungeKutta (DOP853), 8 x {r['steps']} steps"
               f"{' (equal accuracy)' if r['steps'] != 8 else ''}, ContinuationNewton "
               "tolerances 1e-10, small loops inline (XLA_FLAGS, a child process)",
               r["first"], r["median"], sol)
        small_loop_rows.append(rows[-1])

    # scipy at the loosest tolerance meeting the cost tolerance.
    for tol in (1e-6, 1e-7, 1e-8):
        seconds, sols = scipy_loop(kappas, start, tol)
        errors = scipy_cost_errors(kappas, sols, reference, 25, tol)
        ok = sum(s.status == 0 for s in sols)
        print(f"scipy tol {tol}: {seconds:.1f} s, {ok} converged, max cost error "
              f"{errors.max():.1e}", flush=True)
        if errors.max() <= COST_TOLERANCE:
            break
    scipy_row = dict(name=f"scipy solve_bvp loop, warm, tol={tol:g}", total=seconds,
                     per_point=seconds / n, converged=ok, max_error=float(errors.max()),
                     nodes=int(sols[-1].x.size))

    c, equal = rows[0], rows[2]
    rk = min((rows[3], rows[5]), key=lambda r: r["total"])
    rk_equal = min((rows[4], rows[6]), key=lambda r: r["total"])
    lines = [
        f"## {n}-point kappa sweep (`benchmarks/bench_sweep.py`)",
        "",
        f"Machine: {machine()}. Command: `python benchmarks/bench_sweep.py"
        f"{'' if n == 1000 else f' --points {n}'} --benchmarks-md`. Medians of "
        f"{options.repeats} calls after compilation for the default continuation, "
        "2 for the others; every ratio below is from this one run (the machine is "
        "shared: timings vary by ~30% from run to run).",
        "",
        f"The obstacle problem of `examples/chaplygin_obstacle.py`, {n} values of "
        f"kappa from {KAPPA_FIRST} to {KAPPA_LAST}, 8 segments x 8 GL3 steps; the "
        "lower-right branch followed from the kappa = 0.5 solution (Dogleg, cold). "
        f"Reference: the same continuation on 8 x {REFERENCE_STEPS} GL3 steps. 'on "
        "branch': converged with the cost within 1e-4 of the reference (independent "
        "solves from one guess may converge to another extremal). 'max cost error': "
        "over the converged points, against the reference; 8 x 8 steps are accurate "
        "to ~1e-9 except near kappa = 0.01 (~1e-5, the path 0.037 from the obstacle "
        f"centre), so the equal-accuracy comparison uses 8 x {EQUAL_ACCURACY_STEPS}.",
        "",
        "| run | total | per point | compile | converged | on branch | "
        "max cost error |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        compile_s = "-" if r["compile"] < 0.5 else f"{r['compile']:.1f} s"
        note = f" ({r['note']})" if r["note"] else ""
        lines.append(
            f"| {r['name']}{note} | {r['total']:.2f} s | {1e3 * r['per_point']:.2f} ms "
            f"| {compile_s} | {r['converged']}/{r['points']} | "
            f"{r['on_branch']}/{r['points']} | "
            f"{r['max_error']:.1e} |"
        )
    lines.append(
        f"| {scipy_row['name']} ({scipy_row['nodes']} nodes at the end) | "
        f"{scipy_row['total']:.2f} s | {1e3 * scipy_row['per_point']:.2f} ms | - | "
        f"{scipy_row['converged']}/{n} | - | {scipy_row['max_error']:.1e} "
        "(every 25th point and the last 10) |"
    )
    ratio = scipy_row["total"] / equal["total"]
    lines += [
        "",
        f"Goals: the {n}-point continuation under 2 s after compilation: "
        f"{c['total']:.2f} s at 8 x 8 steps ({'met' if c['total'] < 2 else 'missed'}), "
        f"{equal['total']:.2f} s at 8 x {EQUAL_ACCURACY_STEPS}; at least 100x the "
        f"throughput of the scipy loop at equal accuracy: {ratio:.0f}x "
        f"({'met' if ratio >= 100 else 'missed'}; "
        f"{scipy_row['total'] / c['total']:.0f}x against 8 x 8 steps); compile under "
        f"10 s: {c['compile']:.1f} s ({'met' if c['compile'] < 10 else 'missed'}).",
        "",
        f"Issue 11's goals, with the explicit DOP853 (`integrator=tdstar.RungeKutta()`):"
        f" the {n}-point continuation under 0.3 s after compilation: "
        f"{rk['total']:.3f} s at 8 x 8 steps ({rk['name']}) "
        f"({'met' if rk['total'] < 0.3 else 'missed'}), max cost error "
        f"{rk['max_error']:.1e}; at least 100x the scipy loop at equal accuracy: "
        f"{scipy_row['total'] / rk_equal['total']:.0f}x at 8 x "
        f"{RK_EQUAL_ACCURACY_STEPS} ({rk_equal['total']:.3f} s; "
        f"{'met' if scipy_row['total'] / rk_equal['total'] >= 100 else 'missed'}); "
        f"compile {rk['compile']:.1f} s (GL3: {c['compile']:.1f} s).",
        "",
        "With small loops inline (the XLA flag `xla_cpu_small_while_loop_byte_threshold`"
        ", process-wide, set by the user; the rows above from a child process of this "
        f"run): {small_loop_rows[0]['total']:.3f} s at 8 x 8 "
        f"({'met' if small_loop_rows[0]['total'] < 0.3 else 'missed'}), "
        f"{scipy_row['total'] / small_loop_rows[1]['total']:.0f}x the scipy loop at "
        f"8 x {RK_EQUAL_ACCURACY_STEPS} ({small_loop_rows[1]['total']:.3f} s; "
        f"{'met' if scipy_row['total'] / small_loop_rows[1]['total'] >= 100 else 'missed'}"
        f"); compile {small_loop_rows[0]['compile']:.1f} s.",
        "",
        "Default mode: continuation, the fastest here for an ordered sweep; for "
        "independent solves `map` beats `vmap` on this CPU (a vmapped while loop runs "
        "until its slowest lane and turns the early exits and `lax.cond`s of the "
        "Newton and stage iterations into run-every-branch selects).",
    ]
    text = "\n".join(lines)
    with open(RESULTS_MD, "w") as f:
        f.write(text + "\n")
    if options.benchmarks_md:
        write_section("bench_sweep", text)
    print(text)


if __name__ == "__main__":
    main()
