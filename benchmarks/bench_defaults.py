"""`tdstar.solve` and `tdstar.sweep` with nothing named, against scipy and CasADi C.

Issue 32, goal 1: with no integrator and no root finder named, a warm solve at least
50x scipy's warm solve at equal accuracy, a 200-value continuation at least 100x a
warm scipy loop, the CVT cold at least 15x scipy, and compilation no slower than the
defaults before. In one run, medians after compilation (compile times apart, each in
a fresh process with `TDSTAR_CACHE=0`, so that no program of another configuration
or of the disk cache is reused):

- the warm obstacle solve (the README's problem: m = J = 1, b = 0.1) at kappa = 0.25
  from the kappa = 0.24 solution and at kappa = 0.01 from the kappa = 0.0096 one
  (4% steps), against `scipy.integrate.solve_bvp` started from its own solution at
  the previous kappa (each tolerance's own continuation from the 41-node bent path
  at 0.25, then 0.1, 0.05, 0.025, 0.0125, 0.0096);
- a 200-value continuation in kappa from 0.5 down to 0.01 (`tdstar.sweep` from the
  kappa = 0.5 solution) against a scipy loop, each solve from the previous solution;
- the CVT of examples/cvt.py solved cold from its straight guess, against
  `solve_bvp` from the same guess on 41 nodes, given the exact Jacobian;
- the CasADi-generated C program of bench_casadi.py (8 x 8 DOP853 segment flows and
  their Jacobians, Newton in C), warm from the same previous solutions.

Each configuration is timed twice: with nothing named ("defaults"), and with the
defaults before issue 32 named explicitly (`GaussLegendre(3)` with
`GlobalNewton(rtol=1e-8, atol=1e-8)` for solve; `GaussLegendre(3)` with
`ContinuationNewton()` for sweep).

Equal accuracy: every cost is compared with a fine reference (tdstar's DOP853 on
8 x 64 steps, itself checked against GL3 on 8 x 48 steps: printed); scipy's
tolerance is the loosest of a ladder whose cost error (relative; its cost the
adaptive quadrature of its own interpolant, not timed) is within
max(the tdstar defaults' error, 1e-8). So both are within the same error of the
reference, and neither is asked for more than 1e-8.

Run: `python benchmarks/bench_defaults.py [--benchmarks-md]` (writes its section of
BENCHMARKS.md with the flag).
"""

import argparse
import json
import os


os.environ.setdefault("TDSTAR_CACHE", "0")  # compile times without the disk cache

import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402
import scipy.integrate  # noqa: E402

import tdstar  # noqa: E402


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
from _common import machine, write_section  # noqa: E402
from bench_cvt import scipy_problem  # noqa: E402
from bench_sweep import scipy_loop  # noqa: E402
from chaplygin_obstacle import lower_right_path, obstacle_problem  # noqa: E402
from cvt import END, guess as cvt_guess, START  # noqa: E402
from helpers import obstacle_scipy  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

WARM = ((0.25, 0.24), (0.01, 0.0096))  # (kappa, the previous kappa)
SCIPY_CHAIN = (0.1, 0.05, 0.025, 0.0125)  # scipy's continuation from 0.25 to 0.0096
POINTS = 200
SCIPY_TOLS = (1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8)
FLOOR = 1e-8  # equal accuracy: within max(tdstar's error, FLOOR)
DOGLEG = optx.Dogleg(rtol=1e-10, atol=1e-10)


def before_solve():
    """The defaults of `tdstar.solve` before issue 32, named."""
    from tdstar._shooting.globalised import GlobalNewton

    return dict(integrator=tdstar.GaussLegendre(3),
                root_finder=GlobalNewton(rtol=1e-8, atol=1e-8))


def before_sweep():
    return dict(integrator=tdstar.GaussLegendre(3),
                root_finder=tdstar.ContinuationNewton())


def rk():
    return dict(integrator=tdstar.RungeKutta())


def tsit5():
    import diffrax as dfx

    return dict(integrator=tdstar.RungeKutta(dfx.Tsit5()), steps=16)


def tsit5_newton():
    """The default integrator with GlobalNewton's fresh Jacobian at every step (no
    chord steps): what the chord steps of the default root finder save."""
    from tdstar._shooting.globalised import GlobalNewton

    return dict(tsit5(), root_finder=GlobalNewton(rtol=1e-8, atol=1e-8))


CONFIGS = {"defaults": (dict, dict), "before": (before_solve, before_sweep)}
LABELS = {"defaults": "defaults (nothing named)",
          "before": "GaussLegendre(3), GlobalNewton (the defaults before)",
          "rk": "RungeKutta() (DOP853) named, 8 x 8, default root finder",
          "tsit5": "RungeKutta(Tsit5()) named, 8 x 16, default root finder",
          "newton": "RungeKutta(Tsit5()), 8 x 16, GlobalNewton without chord steps"}
# `--with rk,tsit5`: candidate defaults, named, timed beside the others.
CANDIDATES = {"rk": (rk, rk), "tsit5": (tsit5, tsit5), "newton": (tsit5_newton, tsit5)}


def median_seconds(fn, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def interleaved(fns, rounds=5, repeats=10):
    """Medians of `fns` (a dict of thunks), over `rounds` interleaved rounds."""
    times = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            times[name].append(median_seconds(fn, repeats))
    return {name: statistics.median(t) for name, t in times.items()}


def cvt_bvp():
    H = tdstar.cvt(J1=1.0, J2=1.0, m=1.0)
    return tdstar.BVP(H, 0.0, 1.0, tdstar.Fixed(**START), tdstar.Fixed(**END))


# ---------------------------------------------------------------------------------
# Compile times: a fresh process per configuration and case.
# ---------------------------------------------------------------------------------


def compile_child(config, case, guess_file):
    """In a fresh process: the seconds of the first call of `case` with `config`
    (tracing, lowering, XLA), from a guess given as node states (so that nothing
    else is compiled before it), then of the second call."""
    solve_kw, sweep_kw = (f() for f in CONFIGS[config])
    guesses = np.load(guess_file)
    if case == "cvt":
        bvp, fn = cvt_bvp(), None
        fn = lambda: tdstar.solve(bvp, guess=cvt_guess, **solve_kw)  # noqa: E731
    elif case == "warm":
        bvp = obstacle_problem()
        nodes = jnp.asarray(guesses["warm"])
        fn = lambda: tdstar.solve(bvp, {"kappa": 0.25}, guess=nodes,  # noqa: E731
                                  **solve_kw)
    else:
        bvp = obstacle_problem()
        nodes = jnp.asarray(guesses["sweep"])
        kappas = {"kappa": jnp.asarray(np.linspace(0.5, 0.01, POINTS))}
        fn = lambda: tdstar.sweep(bvp, kappas, guess=nodes, **sweep_kw)  # noqa: E731
    start, cpu = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn().cost)
    first, cpu_first = time.perf_counter() - start, time.process_time() - cpu
    cpu = time.process_time()
    second = median_seconds(lambda: fn().cost, 3)
    cpu_second = (time.process_time() - cpu) / 3
    # CPU seconds beside the wall clock: on a shared machine the wall clock of a
    # compilation moves by 30% with the other processes' load, its CPU time less.
    print(json.dumps(dict(first=first, second=second, cpu_first=cpu_first,
                          cpu_second=cpu_second)))


def compile_times(guess_file, rounds=2):
    """`{(config, case): (wall, CPU)}`: the smallest of `rounds` interleaved fresh
    processes each (the wall clock and CPU seconds of the first call less those of
    a later call)."""
    out = {}
    for _ in range(rounds):
        for config in CONFIGS:
            for case in ("warm", "sweep", "cvt"):
                run = subprocess.run(
                    [sys.executable, __file__, "--compile-child", config, case,
                     guess_file], capture_output=True, text=True,
                    env={**os.environ, "TDSTAR_CACHE": "0"})
                if run.returncode:
                    raise RuntimeError(run.stderr[-3000:])
                res = json.loads(run.stdout.strip().splitlines()[-1])
                wall = res["first"] - res["second"]
                cpu = res["cpu_first"] - res["cpu_second"]
                best = out.get((config, case), (np.inf, np.inf))
                out[config, case] = (min(best[0], wall), min(best[1], cpu))
                print("compile", config, case, res, flush=True)
    return out


# ---------------------------------------------------------------------------------
# scipy
# ---------------------------------------------------------------------------------


def scipy_warm(kappa, previous, tol):
    """scipy's warm solve at `kappa` from its own solution at `previous` (this
    tolerance's continuation from the 41-node bent path): `(seconds, cost, nodes)`."""
    t = np.linspace(0.0, 1.0, 41)
    q, y = jax.vmap(lower_right_path)(jnp.asarray(t))
    z = np.concatenate([np.asarray(q), np.asarray(y), np.zeros((41, 5))], axis=1).T
    sol, _ = obstacle_scipy(0.25, t, z, tol=tol, with_cost=False)
    chain = [k for k in SCIPY_CHAIN if k > previous] + [previous]
    if previous >= 0.25:
        chain = [previous]
    for k in chain:
        sol, _ = obstacle_scipy(k, sol.x, sol.y, tol=tol, with_cost=False)
        assert sol.status == 0, (k, tol, sol.message)
    times = []
    for _ in range(3):
        start = time.perf_counter()
        warm, _ = obstacle_scipy(kappa, sol.x, sol.y, tol=tol, with_cost=False)
        times.append(time.perf_counter() - start)
    assert warm.status == 0
    _, cost = obstacle_scipy(kappa, sol.x, sol.y, tol=tol)
    return statistics.median(times), cost, warm.x.size


def checked_points(n):
    return sorted(set(range(0, n, 10)) | set(range(n - 5, n)))


def scipy_cvt(tol):
    fun, fun_jac, bc, cost = scipy_problem(cvt_bvp().hamiltonian)
    nodes = np.linspace(0.0, 1.0, 41)
    q, y = jax.vmap(cvt_guess)(jnp.asarray(nodes))
    z = np.concatenate([np.asarray(q), np.asarray(y), np.zeros((nodes.size, 5))],
                       axis=1).T
    run = lambda: scipy.integrate.solve_bvp(  # noqa: E731
        fun, bc, nodes, z, fun_jac=fun_jac, tol=tol, max_nodes=100000)
    run()  # compiles the jitted field and Jacobian
    times = []
    for _ in range(3):
        start_t = time.perf_counter()
        out = run()
        times.append(time.perf_counter() - start_t)
    assert out.success, out.message
    c = scipy.integrate.quad(lambda t: cost(out.sol(t)), 0.0, 1.0,
                             epsabs=1e-13, epsrel=1e-13, limit=500,
                             points=list(out.x[1:-1])[:400])[0]
    return statistics.median(times), c, out.x.size


def x(ratio):
    """A speed-up as printed: two digits below 10."""
    return f"{ratio:.1f}x" if ratio < 10 else f"{ratio:.0f}x"


def loosest(results, target):
    """The loosest tolerance of `results` (`{tol: (seconds, error, ...)}`) whose
    error is within `target`, else the tightest tried."""
    for tol in SCIPY_TOLS:
        if tol in results and results[tol][1] <= target:
            return tol
    return min(results)


# ---------------------------------------------------------------------------------
# CasADi C
# ---------------------------------------------------------------------------------


def casadi_warm(fine, workdir):
    """The C Newton's warm solves (`{kappa: seconds}`, iterations, gcc seconds)."""
    import ctypes

    from bench_casadi import casadi_programs

    c_fns, c_compile, n_u = casadi_programs(workdir)
    newton_c = c_fns["newton_c"]

    def c_newton(u, kappa, tol=1e-12, max_iter=20):
        u = np.ascontiguousarray(u, dtype=float).copy()
        its = newton_c(u.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), kappa, tol,
                       max_iter)
        return u, its

    out = {}
    for kappa, previous in WARM:
        ref = fine[previous]
        u_guess = np.concatenate([np.asarray(ref.zs[0, 5:]),
                                  np.asarray(ref.zs[1:-1]).ravel()])
        u_prev, _ = c_newton(u_guess, previous)
        u, its = c_newton(u_prev, kappa)
        assert 0 < its < 20, its
        # The costates at t = 0 against the fine reference's (C has no cost pass).
        err = float(np.max(np.abs(u[:5] - np.asarray(fine[kappa].zs[0, 5:]))))
        out[kappa] = (lambda u_prev=u_prev, kappa=kappa: c_newton(u_prev, kappa),
                      its, err)
    return out, c_compile["segment"]


# ---------------------------------------------------------------------------------


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--benchmarks-md", action="store_true")
    parser.add_argument("--compile-child", nargs=3, help=argparse.SUPPRESS)
    parser.add_argument("--no-compile", action="store_true",
                        help="skip the fresh-process compile times")
    parser.add_argument("--compile-rounds", type=int, default=2)
    parser.add_argument("--with", default="", dest="candidates",
                        help="candidate defaults to time beside, e.g. rk,tsit5")
    options = parser.parse_args(argv)
    for name in filter(None, options.candidates.split(",")):
        CONFIGS[name] = CANDIDATES[name]
    if options.compile_child and options.compile_child[0] in CANDIDATES:
        CONFIGS.update(CANDIDATES)
    if options.compile_child:
        return compile_child(*options.compile_child)

    bvp = obstacle_problem()
    # Fine references: DOP853 on 8 x 64 steps (error ~1e-15 here), checked
    # against GL3 on 8 x 48.
    start = tdstar.solve(bvp, {"kappa": 0.5}, guess=lower_right_path,
                         root_finder=DOGLEG, integrator=tdstar.GaussLegendre(3))
    fine_kw = dict(integrator=tdstar.RungeKutta(), steps=64)
    fine, check = {}, {}
    previous = start
    for kappa in (0.25, 0.24, 0.1, 0.05, 0.025, 0.0125, 0.01, 0.0096):
        previous = tdstar.solve(bvp, {"kappa": kappa}, guess=previous, **fine_kw)
        fine[kappa] = previous
        check[kappa] = tdstar.solve(bvp, {"kappa": kappa}, guess=previous, steps=48,
                                    integrator=tdstar.GaussLegendre(3))
    ref = {k: float(s.cost) for k, s in fine.items()}
    ref_check = {k: abs(float(check[k].cost) - ref[k]) / ref[k] for k in ref}
    print("reference vs GL3 8 x 48:", ref_check, flush=True)
    rel = lambda c, k: abs(float(c) - ref[k]) / ref[k]  # noqa: E731

    cvt = cvt_bvp()
    cvt_fine = tdstar.solve(cvt, guess=cvt_guess, **fine_kw)
    cvt_ref = float(cvt_fine.cost)
    cvt_check = abs(float(tdstar.solve(cvt, guess=cvt_guess, steps=48,
                                       integrator=tdstar.GaussLegendre(3)).cost)
                    - cvt_ref) / abs(cvt_ref)

    # --- the warm solves, tdstar -------------------------------------------------
    warm = {}  # (config, kappa) -> (thunk, solution)
    for config, (solve_kw, _) in CONFIGS.items():
        kw = solve_kw()
        for kappa, prev_kappa in WARM:
            prev = tdstar.solve(bvp, {"kappa": prev_kappa}, guess=fine[prev_kappa],
                                **kw)
            fn = lambda kw=kw, prev=prev, kappa=kappa: tdstar.solve(  # noqa: E731
                bvp, {"kappa": kappa}, guess=prev, **kw)
            warm[config, kappa] = (fn, fn())
    with tempfile.TemporaryDirectory() as workdir:
        c_warm, c_gcc = casadi_warm(fine, workdir)
        fns = {key: (lambda fn=fn: fn().cost) for key, (fn, _) in warm.items()}
        fns.update({("C", kappa): fn for kappa, (fn, _, _) in c_warm.items()})
        warm_t = interleaved(fns)
    print("warm", warm_t, flush=True)

    # --- the continuation, tdstar ------------------------------------------------
    kappas = np.linspace(0.5, 0.01, POINTS)
    args = {"kappa": jnp.asarray(kappas)}
    sweep_ref = tdstar.sweep(bvp, args, guess=start, integrator=tdstar.RungeKutta(),
                             steps=32)
    sweep_ref_cost = np.asarray(sweep_ref.cost)
    sweeps = {}
    for config, (_, sweep_kw) in CONFIGS.items():
        kw = sweep_kw()
        fn = lambda kw=kw: tdstar.sweep(bvp, args, guess=start, **kw)  # noqa: E731
        sol = fn()
        assert bool(np.all(np.asarray(sol.converged))), config
        sweeps[config] = (fn, sol, float(np.max(
            np.abs(np.asarray(sol.cost) - sweep_ref_cost) / sweep_ref_cost)))
    sweep_t = interleaved({c: (lambda fn=fn: fn().cost)
                           for c, (fn, _, _) in sweeps.items()}, rounds=3, repeats=3)
    print("sweep", sweep_t, flush=True)

    # --- the CVT, tdstar ---------------------------------------------------------
    cvts = {}
    for config, (solve_kw, _) in CONFIGS.items():
        kw = solve_kw()
        fn = lambda kw=kw: tdstar.solve(cvt, guess=cvt_guess, **kw)  # noqa: E731
        cvts[config] = (fn, fn())
    cvt_t = interleaved({c: (lambda fn=fn: fn().cost) for c, (fn, _) in cvts.items()})
    print("cvt", cvt_t, flush=True)

    # --- scipy: its tolerances loosest first, down to an error within FLOOR -----
    scipy_w = {}
    for kappa, prev_kappa in WARM:
        scipy_w[kappa] = {}
        for tol in SCIPY_TOLS:
            seconds, cost, nodes = scipy_warm(kappa, prev_kappa, tol)
            scipy_w[kappa][tol] = (seconds, rel(cost, kappa), nodes)
            print("scipy warm", kappa, tol, scipy_w[kappa][tol], flush=True)
            if scipy_w[kappa][tol][1] <= FLOOR:
                break
    scipy_s = {}
    for tol in SCIPY_TOLS:
        seconds, sols = scipy_loop(kappas, start, tol)
        errors = []
        for i in checked_points(POINTS):
            _, cost = obstacle_scipy(float(kappas[i]), sols[i].x, sols[i].y, tol=tol)
            errors.append(abs(cost - sweep_ref_cost[i]) / sweep_ref_cost[i])
        ok = sum(s.status == 0 for s in sols)
        # A loop with a failed point is not at any accuracy.
        scipy_s[tol] = (seconds, max(errors) if ok == POINTS else np.inf,
                        sols[-1].x.size)
        print("scipy loop", tol, scipy_s[tol], ok, flush=True)
        if scipy_s[tol][1] <= FLOOR:
            break
    scipy_c = {}
    for tol in SCIPY_TOLS:
        seconds, cost, nodes = scipy_cvt(tol)
        scipy_c[tol] = (seconds, abs(cost - cvt_ref) / abs(cvt_ref), nodes)
        print("scipy cvt", tol, scipy_c[tol], flush=True)
        if scipy_c[tol][1] <= FLOOR:
            break

    # --- compile times, fresh processes ------------------------------------------
    compiles = {}
    if not options.no_compile:
        with tempfile.TemporaryDirectory() as tmp:
            guess_file = os.path.join(tmp, "guesses.npz")
            np.savez(guess_file, warm=np.asarray(fine[0.24].zs),
                     sweep=np.asarray(start.zs))
            compiles = compile_times(guess_file, options.compile_rounds)
    comp = lambda config, case: (  # noqa: E731
        "{:.1f} s ({:.1f} s CPU)".format(*compiles[config, case]) if compiles
        else "-")

    # --- the section ---------------------------------------------------------------
    lines = [
        "## The defaults against scipy and CasADi C (`benchmarks/bench_defaults.py`)",
        "",
        f"Machine: {machine()}; load average {os.getloadavg()[0]:.1f} at the end of "
        "the run. Command: `python benchmarks/bench_defaults.py "
        f"{' '.join(sys.argv[1:] if argv is None else argv)}`.",
        "",
        "Medians after compilation, the tdstar configurations and the C program "
        "interleaved (5 rounds of 10 calls; the sweeps 3 of 3); scipy medians of 3. "
        "Compile: first call minus a later one, in a fresh process with "
        "`TDSTAR_CACHE=0` from a guess given as node states, the least of "
        f"{options.compile_rounds} interleaved processes (wall clock, and CPU seconds of all threads). Errors: relative in "
        "the cost against DOP853 on 8 x 64 steps (which GL3 on 8 x 48 steps matches "
        f"to {max(ref_check.values()):.0e} on the obstacle, {cvt_check:.0e} on the "
        "CVT); the C program's: max error of its initial costates. Ratio to "
        "scipy: scipy's time at the loosest of its tolerances (in brackets; tried "
        "loosest first, from "
        f"{', '.join(f'{t:g}' for t in SCIPY_TOLS)}, down to an error within "
        f"{FLOOR:g}) whose cost error is within max(that row's error, {FLOOR:g}).",
        "",
        "| case | solver | time | ratio to scipy | iterations | error | compile |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    summary = {}

    def versus(results, error, t):
        """`(ratio, tol)`: scipy's time at the loosest tolerance within
        max(error, FLOOR), over `t`."""
        tol = loosest(results, max(error, FLOOR))
        return results[tol][0] / t, tol

    def scipy_rows(case, results, unit):
        for tol, (s_t, s_err, s_nodes) in results.items():
            t_s = f"{s_t:.2f} s" if unit == "s" else f"{1e3 * s_t:.1f} ms"
            lines.append(f"| {case} | scipy solve_bvp(tol={tol:g}), {s_nodes} nodes "
                         f"| {t_s} | - | - | {s_err:.1e} | - |")

    for kappa, prev_kappa in WARM:
        results = scipy_w[kappa]
        case = f"warm obstacle, kappa {prev_kappa:g} -> {kappa:g}"
        for config in CONFIGS:
            _, sol = warm[config, kappa]
            t = warm_t[config, kappa]
            ratio, tol = versus(results, rel(sol.cost, kappa), t)
            lines.append(f"| {case} | tdstar, {LABELS[config]} | {1e3 * t:.2f} ms | "
                         f"{x(ratio)} ({tol:g}) | {int(sol.iterations)} | "
                         f"{rel(sol.cost, kappa):.1e} | {comp(config, 'warm')} |")
            summary[config, "warm", kappa] = ratio
        _, its, err = c_warm[kappa]
        t = warm_t["C", kappa]
        # The C program is DOP853 on the same 8 x 8 steps: the DOP853 error.
        ratio, tol = versus(results, rel(warm.get(("rk", kappa), warm["defaults", kappa])
                                         [1].cost, kappa), t)
        lines.append(f"| {case} | CasADi C, 8 x 8 DOP853, Newton in C | "
                     f"{1e3 * t:.2f} ms | {x(ratio)} ({tol:g}) | {its} | "
                     f"{err:.1e} (costates) | {c_gcc:.1f} s (gcc) |")
        summary["C", "warm", kappa] = ratio
        scipy_rows(case, results, "ms")
    case = f"continuation, {POINTS} kappas 0.5 -> 0.01"
    for config in CONFIGS:
        _, sol, err = sweeps[config]
        t = sweep_t[config]
        ratio, tol = versus(scipy_s, err, t)
        lines.append(f"| {case} | tdstar.sweep, {LABELS[config]} | {t:.3f} s | "
                     f"{x(ratio)} ({tol:g}) | - | {err:.1e} (max) | "
                     f"{comp(config, 'sweep')} |")
        summary[config, "sweep"] = ratio
    scipy_rows(case + f" (a warm loop; error: max of {len(checked_points(POINTS))} "
               "points)", scipy_s, "s")
    for config in CONFIGS:
        _, sol = cvts[config]
        t = cvt_t[config]
        err = abs(float(sol.cost) - cvt_ref) / abs(cvt_ref)
        ratio, tol = versus(scipy_c, err, t)
        lines.append(f"| CVT cold | tdstar, {LABELS[config]} | {1e3 * t:.2f} ms | "
                     f"{x(ratio)} ({tol:g}) | {int(sol.iterations)} | "
                     f"{err:.1e} | {comp(config, 'cvt')} |")
        summary[config, "cvt"] = ratio
    scipy_rows("CVT cold (exact Jacobian)", scipy_c, "ms")
    goals = lambda c: (  # noqa: E731
        f"warm {x(summary[c, 'warm', 0.25])} and {x(summary[c, 'warm', 0.01])} "
        f"(goal 50x: {'met' if min(summary[c, 'warm', k] for k, _ in WARM) >= 50 else 'missed'}), "  # noqa: E501
        f"continuation {x(summary[c, 'sweep'])} (goal 100x: "
        f"{'met' if summary[c, 'sweep'] >= 100 else 'missed'}), CVT cold "
        f"{x(summary[c, 'cvt'])} (goal 15x: "
        f"{'met' if summary[c, 'cvt'] >= 15 else 'missed'})")
    lines += [
        "",
        "Goals (issue 32, goal 1), in this run: "
        + "; ".join(f"{LABELS[c]}: {goals(c)}" for c in CONFIGS)
        + ". The C program: warm "
        f"{x(summary['C', 'warm', 0.25])} and {x(summary['C', 'warm', 0.01])}; "
        "tdstar's defaults at "
        f"{warm_t['defaults', 0.25] / warm_t['C', 0.25]:.2f}x and "
        f"{warm_t['defaults', 0.01] / warm_t['C', 0.01]:.2f}x the C program's time.",
    ]
    text = "\n".join(lines)
    print(text)
    if options.benchmarks_md:
        write_section("bench_defaults", text)


if __name__ == "__main__":
    main()
