"""Neighbouring-extremal feedback and receding horizon on the paper's sleigh
(issue 37).

The sleigh of section 3.2 (m = J = 1, b = 0.1), rest to rest in unit time, 8
segments x 8 GL3 steps (the solver's default). Measured in one run: the time of
`tdstar.feedback(sol)` (first call with compilation, then the median of warm calls:
the backward fields on the 65 step points and the host's conjugate-time check), of
one gain `K(t)` (jitted), and of `tdstar.simulate` of the closed loop; the final
distance to the target from a start 0.01-0.03 off rest under the open loop and the
feedback; under a persistent disturbance, the final distance and cost of the open
loop, the feedback and `tdstar.receding_horizon` (re-solving every 0.05,
`examples/sleigh_receding_horizon.py`); and the warm re-solves of that loop,
replayed from its measured states, by four designs: `tdstar.solve` warm-started
from the previous Solution (the default solver, and RungeKutta with
ContinuationNewton) and `RecedingHorizon.resolve` (its default 4 x 8 DOP853, and 8
x 8), each with its compile time (first call) and the accuracy of its plans
against a fine solve (GL3, 8 x 64 steps) from the same states. Writes its section
of BENCHMARKS.md.

Run: `TDSTAR_CACHE=0 python benchmarks/bench_feedback.py` (without tdstar's
persistent cache, so that the first calls include their compilation).
"""

import os
import statistics
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import tdstar


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
from _common import machine, write_section  # noqa: E402
from sleigh_receding_horizon import (  # noqa: E402
    _bvp,
    compare,
    DISTURBANCE,
    DT,
    END,
    MIN_HORIZON,
    report,
    START,
)


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

PERTURBED = np.array([0.02, -0.01, 0.03, 0.01, -0.02])


def timed(fn, repeats):
    """`(first-call seconds, median of `repeats` later calls, output)`."""
    tic = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - tic
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - tic)
    return first, statistics.median(times), out


def designs(problem, sol, run):
    """The loop's re-solves replayed by each design: rows of `(name, compile s,
    median warm ms, max warm ms, iterations, costate error, cost error)`, the
    errors the largest relative ones against fine solves from the same states."""
    ts = np.asarray(run.ts)
    at = [int(np.argmin(np.abs(ts - t))) for t in np.asarray(run.resolve_ts)]
    states = [(float(ts[i]), np.concatenate([np.asarray(run.q[i]),
                                             np.asarray(run.y[i])])) for i in at]
    fine = []
    for t, x in states:
        fine.append(tdstar.solve(_bvp(problem, t, x), guess=sol, steps=64))

    def by_solve(**kw):
        def one(t, x, plan):
            return tdstar.solve(_bvp(problem, t, x), guess=plan, throw=False, **kw)
        return one

    def by_resolve(mpc):
        def one(t, x, plan):
            return mpc.resolve(jnp.asarray(t), jnp.asarray(x[:3]), jnp.asarray(x[3:]),
                               plan)
        return one

    bvp = _bvp(problem, 0.0, START)
    rows = []
    for name, one in (
        ("`tdstar.solve`, default (GL3, 8 x 8, GlobalNewton)", by_solve()),
        ("`tdstar.solve`, RungeKutta + ContinuationNewton, 8 x 8",
         # (Its default tolerances, 1e-12 on the unknowns, stalled at round-off
         # here: residual 3.6e-15, but no step under them in 64 iterations.)
         by_solve(integrator=tdstar.RungeKutta(),
                  root_finder=tdstar.ContinuationNewton(rtol=1e-10, atol=1e-10))),
        ("`RecedingHorizon.resolve`, default (DOP853, 4 x 8, chord Newton)",
         by_resolve(tdstar.RecedingHorizon(bvp, DT, min_horizon=MIN_HORIZON))),
        ("`RecedingHorizon.resolve`, 4 x 8, chord Newton to 1e-8",
         by_resolve(tdstar.RecedingHorizon(
             bvp, DT, min_horizon=MIN_HORIZON,
             root_finder=tdstar.ContinuationNewton(rtol=1e-8, atol=1e-8)))),
        ("`RecedingHorizon.resolve`, DOP853, 8 x 8",
         by_resolve(tdstar.RecedingHorizon(bvp, DT, min_horizon=MIN_HORIZON,
                                           segments=8))),
    ):
        # The first re-solve from the solver's Solution (another node count for
        # the 4-segment designs: compiled for it), then the first from its own
        # plan (compiled for the shape of every later plan): "compile" is both.
        tic = time.perf_counter()
        plan0 = one(*states[0], sol)
        jax.block_until_ready(one(*states[1], plan0).zs)
        first = time.perf_counter() - tic
        times, iterations, e_p, e_c, failed = [], [], 0.0, 0.0, 0
        for repeat in range(3):
            plan = plan0
            for (t, x), ref in zip(states[1:], fine[1:]):
                tic = time.perf_counter()
                plan = one(t, x, plan)
                jax.block_until_ready(plan.zs)
                times.append(time.perf_counter() - tic)
                if repeat == 0:
                    failed += not bool(plan.converged)
                    iterations.append(int(plan.iterations))
                    p, p_ref = np.asarray(plan.zs[0, 5:]), np.asarray(ref.zs[0, 5:])
                    e_p = max(e_p, float(np.max(np.abs(p - p_ref))
                                         / np.max(np.abs(p_ref))))
                    e_c = max(e_c, abs(float(plan.cost) / float(ref.cost) - 1))
        rows.append((name, first, 1e3 * statistics.median(times),
                     1e3 * min(times), 1e3 * max(times), f"{min(iterations)}-{max(iterations)}",
                     e_p, e_c, failed))
    return rows


def main() -> None:
    problem = tdstar.chaplygin_sleigh_problem()
    sol = tdstar.solve(_bvp(problem, 0.0, START))
    fb_first, fb_median, fb = timed(lambda: tdstar.feedback(sol), 10)
    gain = eqx.filter_jit(lambda f, t: f.gain(t))
    K_first, K_median, _ = timed(lambda: gain(fb, jnp.asarray(0.4)), 50)

    def run(controller):
        return tdstar.simulate(problem, 0.0, 1.0, PERTURBED[:3], PERTURBED[3:],
                               controller)

    sim_first, sim_median, closed = timed(lambda: run(fb), 3)
    open_loop = run(fb.open_loop())
    err = lambda r: float(np.linalg.norm(  # noqa: E731
        np.concatenate([np.asarray(r.q[-1]), np.asarray(r.y[-1])]) - END))
    e_open, e_closed = err(open_loop), err(closed)

    out = compare()
    rows = designs(problem, sol, out["receding horizon loop"][2])
    lines = [
        "## Neighbouring-extremal feedback and receding horizon "
        "(`benchmarks/bench_feedback.py`)",
        "",
        "Command: `TDSTAR_CACHE=0 python benchmarks/bench_feedback.py` (from a "
        f"snapshot of the repository). Machine: {machine()}. The sleigh rest to "
        "rest, 8 x 8 GL3 steps. Times in one run on a shared machine (first call "
        f"with compilation, TDSTAR_CACHE={os.environ.get('TDSTAR_CACHE', '1')}, "
        "then the median of warm calls).",
        "",
        "| what | first call | warm (median) |",
        "| --- | --- | --- |",
        f"| `tdstar.feedback(sol)` (fields on 65 step points) | {fb_first:.1f} s | "
        f"{1e3 * fb_median:.1f} ms |",
        f"| one gain `fb.gain(t)`, jitted | {K_first:.1f} s | "
        f"{1e6 * K_median:.0f} us |",
        f"| `tdstar.simulate`, closed loop, Tsit5 at 1e-10 "
        f"({int(closed.num_steps)} steps) | {sim_first:.1f} s | "
        f"{sim_median:.2f} s |",
        "",
        f"From the start {tuple(float(v) for v in PERTURBED)} off rest: final "
        f"distance to the target {e_open:.3e} open loop, {e_closed:.2e} with the "
        f"feedback ({100 * e_closed / e_open:.2f}% of the open loop's; the goal "
        "was at most 1%).",
        "",
        f"Under the persistent disturbance d = {tuple(float(v) for v in DISTURBANCE)}"
        " added to the controls, from rest; `tdstar.receding_horizon` re-solves "
        f"every {DT} on the remaining horizon (none under {MIN_HORIZON}: there the "
        "last plan's feedback runs, or with `final=\"plan\"` its open loop), warm "
        "from the previous plan; cost is the controller's `int |u|^2 / 2` "
        "(integrated with the plant for the receding horizon, the trapezoidal rule "
        "on 801 output times for the others):",
        "",
    ]
    lines += report(out)
    lines += [
        "",
        "The loop's warm re-solves replayed from its measured states, one design "
        "per row (3 passes over the 18 re-solves after the first; compile: the first call; errors: "
        "the largest over the re-solves, relative, of the initial costate and the "
        "cost against a GL3 8 x 64 solve from the same state; on a machine shared "
        "with other work the median moves by several times between runs, the "
        "minimum is the unloaded cost):",
        "",
        "| design | compile | warm median | warm min | warm max | iterations | "
        "costate error | cost error | not converged |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, first, med, best, worst, its, e_p, e_c, failed in rows:
        lines.append(f"| {name} | {first:.1f} s | {med:.2f} ms | {best:.2f} ms | "
                     f"{worst:.2f} ms | {its} | {e_p:.1e} | {e_c:.1e} | {failed} |")
    lines += [
        "",
        "`tdstar.solve` pays per call for its Python (argument checks, BVP and "
        "guess preparation on the host: ~2 ms for the guess alone) and for what "
        "its compiled solve does beyond the root find (the cost-error pass, the "
        "globalised root finder's branches). `RecedingHorizon.resolve` is one "
        "`jax.jit` of arrays: the warm start (the previous plan flowed to the new "
        "nodes), the chord-Newton root find and the final pass, nothing else.",
        "",
        "Compile: the default `tdstar.solve` row reuses the program the loop's "
        "first solve compiled; the 4-segment designs compile twice (for the "
        "solver's 9-node Solution, then for their own 5-node plans), the "
        "8-segment one once. On a machine shared with other work compare the "
        "rows' minima and their ratios within one run.",
    ]
    text = "\n".join(lines)
    print(text)
    write_section("bench_feedback", text)


if __name__ == "__main__":
    main()
