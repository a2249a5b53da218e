"""`tdstar.solve` on the paper's obstacle problem (kappa = 0.25) against scipy.

In one run, after compilation: the median time of a cold solve (from the documented
generic guess: the path bent below/right of the obstacle with consistent velocities
and zero costates, `lower_right_path` in examples/chaplygin_obstacle.py, Dogleg), of a
warm solve (from the kappa = 0.24 solution, Newton), and of
`scipy.integrate.solve_bvp(tol=1e-8)` from the same guess on 41 nodes; each checked
to reach a cost within 1e-8 (relative) of a tight reference (tdstar on 8 x 32 GL3
steps, which agrees with scipy at tol 1e-10). Compile times separately. Writes its
section of BENCHMARKS.md.

Run: `python benchmarks/bench_obstacle.py`.
"""

import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import tdstar


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
import chaplygin_obstacle as example  # noqa: E402
from _common import machine, solver_table, write_section  # noqa: E402
from chaplygin_obstacle import lower_right_path, obstacle_problem  # noqa: E402
from direct_convergence import bent_path  # noqa: E402
from helpers import obstacle_scipy  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

DOGLEG = optx.Dogleg(rtol=1e-10, atol=1e-10)
DIRECT_NODES = 64


def flow_jacobian_seconds(bvp, z0, rounds=5):
    """`(C, tdstar)`: the median seconds of the CasADi-generated C flow + Jacobian over
    the 64 DOP853 steps (bench_casadi.py's program, compiled with gcc here) and of
    tdstar's (`jax.jacfwd` of `tdstar.flow` with `RungeKutta`), interleaved over
    `rounds` rounds after compilation: the floor of one trust-region iteration of
    compiled code, and tdstar's, measured in this run."""
    import tempfile

    from bench_casadi import casadi_programs, median_seconds, STEPS

    args = {"kappa": jnp.asarray(0.25)}
    jac = jax.jit(jax.jacfwd(lambda z: tdstar.flow(
        bvp.hamiltonian, z, 0.0, 1.0, args, integrator=tdstar.RungeKutta(),
        steps=STEPS)))
    with tempfile.TemporaryDirectory() as workdir:
        c_fns, _, _ = casadi_programs(workdir)
        z0_np = np.asarray(z0)
        c, j = [], []
        for _ in range(rounds):
            c.append(median_seconds(lambda: c_fns["flow_jac"](z0_np, 0.25), 20))
            j.append(median_seconds(lambda: jax.block_until_ready(jac(z0)), 20))
        return statistics.median(c), statistics.median(j)


def timed(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        jax.block_until_ready(out.cost if hasattr(out, "cost") else out)
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def first_and_timed(fn, repeats):
    """`(seconds of the first call, median of `repeats` more, last output)`."""
    start = time.perf_counter()
    jax.block_until_ready(fn().cost)
    first = time.perf_counter() - start
    return (first, *timed(fn, repeats))


def main():
    bvp = obstacle_problem()
    kappa = {"kappa": 0.25}
    reference = tdstar.solve(bvp, kappa, guess=lower_right_path, steps=32,
                             root_finder=DOGLEG)
    ref_cost = float(reference.cost)

    cold = lambda: tdstar.solve(bvp, kappa, guess=lower_right_path,  # noqa: E731
                                root_finder=DOGLEG)
    compile_cold, t_cold, sol_cold = first_and_timed(cold, 10)

    # The first Newton solve compiles (Dogleg and Newton are different programs).
    start = time.perf_counter()
    previous = tdstar.solve(bvp, {"kappa": 0.24}, guess=sol_cold)
    jax.block_until_ready(previous.cost)
    compile_warm = time.perf_counter() - start
    warm = lambda: tdstar.solve(bvp, kappa, guess=previous)  # noqa: E731
    t_warm, sol_warm = timed(warm, 20)

    # The explicit DOP853 on the same 8 x 8 steps: cold (Dogleg) and warm (chord).
    rk = tdstar.RungeKutta()
    cold_rk = lambda: tdstar.solve(bvp, kappa, guess=lower_right_path,  # noqa: E731
                                   root_finder=DOGLEG, integrator=rk)
    compile_cold_rk, t_cold_rk, sol_cold_rk = first_and_timed(cold_rk, 10)
    chord = tdstar.ContinuationNewton(rtol=1e-10, atol=1e-10)
    warm_rk = lambda: tdstar.solve(bvp, kappa, guess=previous,  # noqa: E731
                                   root_finder=chord, integrator=rk)
    compile_warm_rk, t_warm_rk, sol_warm_rk = first_and_timed(warm_rk, 20)

    # Another design for the cold solve: fewer shooting iterations from a better
    # start. `tdstar.direct` (the midpoint transcription, 64 nodes) from a
    # configuration path only (`bent_path`, bench_direct.py's start: no velocities,
    # no costates, cruder than the hand-made path above), then Newton shooting with
    # DOP853; the two calls timed
    # together, and the direct solve alone.
    problem_bvp = tdstar.BVP(
        tdstar.chaplygin_obstacle_problem(m=example.M, J=example.J, b=example.B,
                                          x_C=example.CENTRE[0],
                                          y_C=example.CENTRE[1]),
        0.0, 1.0, bvp.start, bvp.end)
    newton = optx.Newton(rtol=1e-10, atol=1e-10)

    def direct_seed():
        return tdstar.direct(problem_bvp, kappa, nodes=DIRECT_NODES, guess=bent_path)

    def seeded():
        return tdstar.solve(problem_bvp, kappa, guess=direct_seed(), root_finder=newton,
                            integrator=rk)

    compile_seeded, t_seeded, sol_seeded = first_and_timed(seeded, 20)
    t_seed, seed = timed(direct_seed, 20)

    # After every tdstar solve, so that both see the machine as the solves did.
    c_flow_jacobian, rk_flow_jacobian = flow_jacobian_seconds(bvp, reference.zs[0])

    t = np.linspace(0.0, 1.0, 41)
    q, y = jax.vmap(lower_right_path)(jnp.asarray(t))
    z = np.concatenate([np.asarray(q), np.asarray(y), np.zeros((41, 5))], axis=1).T
    times = []
    for _ in range(3):
        start = time.perf_counter()
        ref_sol, scipy_cost = obstacle_scipy(0.25, t, z, tol=1e-8, with_cost=False)
        times.append(time.perf_counter() - start)
    t_scipy = statistics.median(times)
    _, scipy_cost = obstacle_scipy(0.25, t, z, tol=1e-8)

    rel = lambda c: abs(c - ref_cost) / ref_cost  # noqa: E731
    rows = [
        ("tdstar cold (Dogleg, 8 x 8 GL3 steps)", t_cold, int(sol_cold.iterations),
         rel(float(sol_cold.cost)), compile_cold),
        ("tdstar warm from kappa = 0.24 (Newton)", t_warm, int(sol_warm.iterations),
         rel(float(sol_warm.cost)), compile_warm),
        ("tdstar cold (Dogleg, 8 x 8 DOP853 steps)", t_cold_rk,
         int(sol_cold_rk.iterations), rel(float(sol_cold_rk.cost)), compile_cold_rk),
        ("tdstar warm from kappa = 0.24 (ContinuationNewton, 8 x 8 DOP853 steps)",
         t_warm_rk, int(sol_warm_rk.iterations), rel(float(sol_warm_rk.cost)),
         compile_warm_rk),
        (f"tdstar cold from a configuration path: direct ({DIRECT_NODES} nodes, "
         f"{int(seed.iterations)} iterations, {1e3 * t_seed:.1f} ms), then Newton, "
         "8 x 8 DOP853 steps", t_seeded, int(sol_seeded.iterations),
         rel(float(sol_seeded.cost)), compile_seeded),
        (f"scipy solve_bvp(tol=1e-8), {ref_sol.x.size} final nodes", t_scipy,
         int(ref_sol.niter), rel(scipy_cost), float("nan")),
    ]
    lines = [
        "## The obstacle problem, kappa = 0.25 (`benchmarks/bench_obstacle.py`)",
        "",
        f"Machine: {machine()}. Command: `python benchmarks/bench_obstacle.py`.",
        "",
        f"Reference cost {ref_cost:.12f} (tdstar, 8 x 32 GL3 steps). Medians: tdstar cold "
        "of 10 runs, warm of 20, scipy of 3 (its time excludes the cost quadrature).",
        "",
        *solver_table(rows),
    ]
    lines += [
        "",
        f"Cold speed-up over scipy: {t_scipy / t_cold:.0f}x with GL3, "
        f"{t_scipy / t_cold_rk:.0f}x with DOP853, {t_scipy / t_seeded:.0f}x seeded by "
        "`tdstar.direct` (issue 11's goal: at least 50x; "
        f"{'met' if t_scipy / min(t_cold, t_cold_rk, t_seeded) >= 50 else 'missed'})"
        ". The Dogleg "
        f"solve takes {int(sol_cold_rk.iterations)} trust-region iterations from the "
        "bent path, each a residual and the shooting Jacobian. The 64 steps' flow "
        f"and Jacobian take {1e3 * c_flow_jacobian:.2f} ms in CasADi-generated C "
        f"(bench_casadi.py's program, timed in this run) against tdstar's "
        f"{1e3 * rk_flow_jacobian:.2f} ms: at the C code's cost the same iterations "
        f"would take at least {1e3 * c_flow_jacobian * int(sol_cold_rk.iterations):.0f}"
        f" ms, {t_scipy / (c_flow_jacobian * int(sol_cold_rk.iterations)):.0f}x "
        "scipy, so "
        "50x needs fewer iterations, not faster ones. With fewer (the direct "
        f"seed, then {int(sol_seeded.iterations)} Newton iterations): "
        f"{1e3 * t_seeded:.1f} ms, {t_scipy / t_seeded:.0f}x scipy, of which the "
        f"direct solve {1e3 * t_seed:.1f} ms; the shooting part alone at the C "
        "code's flow and Jacobian would still take "
        f"{1e3 * c_flow_jacobian * int(sol_seeded.iterations):.1f} ms, so that even "
        "a seed that cost nothing would leave tdstar at "
        f"{t_scipy / (t_seeded - t_seed):.0f}x and C at "
        f"{t_scipy / (c_flow_jacobian * int(sol_seeded.iterations)):.0f}x. Warm "
        f"solve: {1e3 * t_warm:.1f} ms with GL3 and Newton, {1e3 * t_warm_rk:.1f} ms "
        "with DOP853 and the chord (goal: under 2 ms). Compile: "
        f"{compile_cold:.1f} s cold (Dogleg), {compile_warm:.1f} s warm (Newton), "
        f"{compile_cold_rk:.1f} s and {compile_warm_rk:.1f} s with DOP853 (goal: under "
        "5 s).",
    ]
    write_section("bench_obstacle", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
