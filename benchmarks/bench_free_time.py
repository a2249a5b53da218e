"""The free-final-time sleigh (`tdstar.FreeTime`) against scipy's `solve_bvp` with
the horizon as unknown parameter.

The Chaplygin sleigh (m = J = 1, b = 0.1) from rest at the origin to rest at
(1, 1, 0), cost int_0^T (c + |u|^2/2) dt with c = 10, T free (T* = 1.44539). In one
run, after compilation: the median time of

- tdstar from nothing (`tdstar.solve` with no guess: `tdstar.direct` on the
  FreeTime guess's horizon 1, then shooting), 8 segments x 8 GL3 steps;
- tdstar from scipy's guess (below), Dogleg;
- tdstar warm from the c = 9.5 solution (a Solution as guess carries its T);
- scipy `solve_bvp` in the rescaled time s in [0, 1], z' = p f(z), with
  H(z(1)) = c, p = 1 and the bent path (consistent velocities, zero costates) on 41
  nodes, at the loosest tolerance (in decades) that reaches the accuracy below;
- the yardstick of issue 13's goal: the same sleigh with T fixed at T*, tdstar from
  nothing and from the bent path against scipy without the parameter;

each checked to give T and the cost within 1e-8 (relative) of a tight reference
(tdstar on 8 x 32 GL3 steps, which agrees with scipy at tol 1e-10 to 3e-13).
Compile times separately. The goal's ratios again in a child process with XLA's
small loops inline (`_common.SMALL_LOOPS`, a process-wide execution setting), from
its own rounds. Writes its section of BENCHMARKS.md.

Run: `python benchmarks/bench_free_time.py`.
"""

import os
import statistics
import sys
import time

import jax


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402
import scipy.integrate  # noqa: E402

import tdstar  # noqa: E402


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
from _common import (  # noqa: E402
    here_and_with_small_loops,
    machine,
    SMALL_LOOPS,
    write_section,
)
from helpers import lower_right_path, sleigh_H, sleigh_rhs  # noqa: E402


C = 10.0
ACCURACY = 1e-8
ROUNDS = 11  # interleaved rounds: each solver once per round (main)
DOGLEG = optx.Dogleg(rtol=1e-10, atol=1e-10)
START = np.zeros(5)
END = np.array([1.0, 1.0, 0.0, 0.0, 0.0])


def cost(q, y, u, args):
    return args["c"] + jnp.sum(u**2) / 2


def free_time_bvp():
    problem = tdstar.OptimalControlProblem(tdstar.chaplygin_sleigh_problem().system,
                                           cost, quadratic=True)
    return tdstar.BVP(problem, 0.0, tdstar.FreeTime(1.0),
                      tdstar.Fixed(q=START[:3], y=START[3:]),
                      tdstar.Fixed(q=END[:3], y=END[3:]))


def scipy_guess():
    s = np.linspace(0.0, 1.0, 41)
    q, y = jax.vmap(lower_right_path)(jnp.asarray(s))
    return s, np.concatenate([np.asarray(q), np.asarray(y), np.zeros((41, 5))],
                             axis=1).T


def ends(za, zb):
    return np.concatenate([za[:5] - START, zb[:5] - END])


def scipy_free_time(tol):
    """scipy's solution (the cost quadrature is not part of the timed solve)."""
    s, z = scipy_guess()
    return scipy.integrate.solve_bvp(
        lambda s, z, p: p[0] * sleigh_rhs(z),
        lambda za, zb, p: np.concatenate([ends(za, zb), [sleigh_H(zb) - C]]),
        s, z, p=[1.0], tol=tol, max_nodes=100000,
    )


def fixed_time_bvp(T):
    """`free_time_bvp` with the horizon fixed at `T`."""
    free = free_time_bvp()
    return tdstar.BVP(free.problem, 0.0, T, free.start, free.end)


def scipy_fixed_time(tol, T):
    """scipy on [0, T] from the bent path (time-scaled), no parameter."""
    s, z = scipy_guess()
    z = z.copy()
    z[3:5] /= T
    return scipy.integrate.solve_bvp(lambda t, z: sleigh_rhs(z), ends, T * s, z,
                                     tol=tol, max_nodes=100000)


def scipy_cost(ref, T=None):
    """The cost of scipy's solution: the free-time one (`T` its parameter `p`, on
    the rescaled s in [0, 1]), or with `T` given, the fixed-time one on [0, T]."""
    scale, end = (float(ref.p[0]), 1.0) if T is None else (1.0, T)
    return scale * scipy.integrate.quad(
        lambda t: (ref.sol(t)[9] ** 2 + (ref.sol(t)[8] / 0.1) ** 2) / 2 + C, 0.0, end,
        epsabs=1e-13, epsrel=1e-13, limit=500)[0]


def loosest_tolerance(solve, error):
    """The loosest tolerance (in decades) at which `solve(tol)` succeeds with
    `error(solution) < ACCURACY`, and that solution."""
    for tol in (1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10):
        ref = solve(tol)
        if ref.status == 0 and error(ref) < ACCURACY:
            break
    return tol, ref


def fixed_time_from_nothing(T_ref, J_ref):
    """The yardstick of issue 13's goal: the sleigh with T fixed at `T_ref`, tdstar
    from nothing (GL3 with Newton; DOP853 with ContinuationNewton) and scipy from
    the bent path at the loosest tolerance reaching `ACCURACY` on the cost `J_ref`:
    `({name: thunk}, {name: (iterations, cost error)}, scipy tolerance, scipy's
    solution)`, every tdstar thunk compiled and checked (the second dict)."""
    fixed, args = fixed_time_bvp(T_ref), {"c": C}
    thunks = {
        "from nothing, 8 x 8 GL3": lambda: tdstar.solve(fixed, args),
        "from nothing (ContinuationNewton), 8 x 8 DOP853":
            lambda: tdstar.solve(fixed, args, integrator=tdstar.RungeKutta(),
                                 root_finder=tdstar.ContinuationNewton()),
    }
    checked = {name: fixed_time_check(name, solve, J_ref)
               for name, solve in thunks.items()}
    tol, ref = loosest_tolerance(
        lambda tol: scipy_fixed_time(tol, T_ref),
        lambda ref: abs(scipy_cost(ref, T_ref) - J_ref) / J_ref)
    thunks["scipy"] = lambda: scipy_fixed_time(tol, T_ref)
    return thunks, checked, tol, ref


def fixed_time_check(name, solve, J_ref):
    """Compile `solve` (a fixed-time solve), check its cost against `J_ref`:
    `(iterations, relative cost error)`."""
    sol = jax.block_until_ready(solve())
    err = abs(float(sol.cost) - J_ref) / J_ref
    assert err < ACCURACY, (name, err)
    return int(sol.iterations), err


def reference():
    """The free-time sleigh on 8 x 32 GL3 steps: `(T*, J*)`."""
    sol = tdstar.solve(free_time_bvp(), {"c": C}, steps=32)
    return float(sol.t1), float(sol.cost)


def measure():
    """Everything timed in this process, as JSON-able values: the rows of both
    tables, the medians of the goal's pairs and the fixed-time scipy run (the child
    process under SMALL_LOOPS prints them)."""
    bvp = free_time_bvp()
    args = {"c": C}
    T_ref, J_ref = reference()

    def error(T, J):
        return max(abs(T - T_ref) / T_ref, abs(J - J_ref) / J_ref)

    # Every timed call is compiled and checked first, then all of them (tdstar's,
    # free and fixed time, and scipy's) are timed in interleaved rounds, so that a
    # slow spell of the shared machine hits each alike: the ratios below are between
    # medians of the same rounds.
    rows, thunks = [], {}

    def measure(name, solve, first_call=True):
        """Compile `solve` (its first call, unless it reuses a compiled program),
        check its accuracy, add its row (timed later)."""
        compile_s = "shared"
        start = time.perf_counter()
        sol = jax.block_until_ready(solve())
        if first_call:
            compile_s = f"{time.perf_counter() - start:.1f} s"
        err = error(float(sol.t1), float(sol.cost))
        assert err < ACCURACY, err
        rows.append([name, None, int(sol.iterations), err, compile_s])
        thunks[name] = solve
        return name

    cold = measure(
        "tdstar from nothing (direct seed, T free from 1, then Newton), 8 x 8 GL3",
        lambda: tdstar.solve(bvp, args))
    # The same seed, then the explicit DOP853 with chord iterations (one Jacobian).
    cold_rk = measure(
        "tdstar from nothing (the same seed, then ContinuationNewton), 8 x 8 DOP853",
        lambda: tdstar.solve(bvp, args, integrator=tdstar.RungeKutta(),
                             root_finder=tdstar.ContinuationNewton()))
    # From scipy's guess: the bent path, zero costates, on the FreeTime guess's
    # horizon (Dogleg: plain Newton from zero costates overshoots T).
    bent = measure(
        "tdstar from the bent path, zero costates (Dogleg), 8 x 8 GL3",
        lambda: tdstar.solve(bvp, args, guess=lower_right_path, root_finder=DOGLEG))
    # The same with the explicit DOP853 (a lockstep integrator: no stage solves, the
    # segments stepped together).
    bent_rk = measure(
        "tdstar from the bent path, zero costates (Dogleg), 8 x 8 DOP853",
        lambda: tdstar.solve(bvp, args, guess=lower_right_path, root_finder=DOGLEG,
                             integrator=tdstar.RungeKutta()))
    previous = tdstar.solve(bvp, {"c": 9.5})
    # The same compiled program as the solve from nothing's shooting.
    warm = measure("tdstar warm from c = 9.5 (Newton), 8 x 8 GL3",
                   lambda: tdstar.solve(bvp, args, guess=previous), first_call=False)

    # scipy: the loosest tolerance whose T and cost are within ACCURACY of the
    # reference, then timed at it.
    scipy_error = lambda ref: error(float(ref.p[0]), scipy_cost(ref))  # noqa: E731
    tol, ref = loosest_tolerance(scipy_free_time, scipy_error)
    err = scipy_error(ref)
    scipy_name = (f"scipy solve_bvp(tol={tol:g}) with p = T from the bent path, "
                  f"{ref.x.size} final nodes")
    rows.append([scipy_name, None, int(ref.niter), err, "-"])
    thunks[scipy_name] = lambda: scipy_free_time(tol)

    # The fixed-time counterpart in the same run: the same sleigh and cost with the
    # horizon fixed at T*, tdstar from nothing and from the bent path (time-scaled
    # to [0, T*]), scipy without the parameter; its ratios are the goal's yardstick.
    fixed = fixed_time_bvp(T_ref)

    def fixed_guess(t):
        q, y = lower_right_path(t / T_ref)
        return q, y / T_ref

    yardstick, checked, fixed_tol, fixed_ref = fixed_time_from_nothing(T_ref, J_ref)
    fixed_solves = {name: solve for name, solve in yardstick.items()
                    if name != "scipy"}
    fixed_solves.update({
        "from the bent path (Dogleg), 8 x 8 GL3":
            lambda: tdstar.solve(fixed, args, guess=fixed_guess, root_finder=DOGLEG),
        "from the bent path (Dogleg), 8 x 8 DOP853":
            lambda: tdstar.solve(fixed, args, guess=fixed_guess, root_finder=DOGLEG,
                                 integrator=tdstar.RungeKutta()),
    })
    fixed_rows = []
    for name, solve in fixed_solves.items():
        if name not in checked:  # (the yardstick's were compiled and checked)
            checked[name] = fixed_time_check(name, solve, J_ref)
        fixed_rows.append([name, None, *checked[name]])
        thunks["fixed: " + name] = solve
    thunks["fixed: scipy"] = yardstick["scipy"]

    times = {name: [] for name in thunks}
    for _ in range(ROUNDS):
        for name, fn in thunks.items():
            start = time.perf_counter()
            out = fn()
            jax.block_until_ready(getattr(out, "cost", out))
            times[name].append(time.perf_counter() - start)
    median = {name: statistics.median(ts) for name, ts in times.items()}
    for row in rows:
        row[1] = median[row[0]]
    for row in fixed_rows:
        row[1] = median["fixed: " + row[0]]
    t_cold, t_cold_rk, t_bent, t_bent_rk, t_warm, t_scipy = (
        median[k] for k in (cold, cold_rk, bent, bent_rk, warm, scipy_name))
    t_scipy_fixed = median["fixed: scipy"]
    return dict(
        rows=rows, fixed_rows=fixed_rows, T_ref=T_ref, J_ref=J_ref,
        fixed_tol=fixed_tol, fixed_nodes=int(fixed_ref.x.size),
        t_cold=t_cold, t_cold_rk=t_cold_rk, t_bent=t_bent, t_bent_rk=t_bent_rk,
        t_warm=t_warm, t_scipy=t_scipy, t_scipy_fixed=t_scipy_fixed,
        load=os.getloadavg()[0],
    )


def goal(m):
    """The goal's verdicts of one setting's `measure()`, in words."""
    fixed_time = {name: t for name, t, _, _ in m["fixed_rows"]}
    t_scipy, t_scipy_fixed = m["t_scipy"], m["t_scipy_fixed"]
    # Like for like: each start and integrator against its fixed-time counterpart.
    pairs = (("from nothing, GL3", m["t_cold"], "from nothing, 8 x 8 GL3"),
             ("from nothing, DOP853", m["t_cold_rk"],
              "from nothing (ContinuationNewton), 8 x 8 DOP853"),
             ("from the bent path, GL3", m["t_bent"],
              "from the bent path (Dogleg), 8 x 8 GL3"),
             ("from the bent path, DOP853", m["t_bent_rk"],
              "from the bent path (Dogleg), 8 x 8 DOP853"))
    verdicts = []
    for label, t, key in pairs:
        fixed_ratio = t_scipy_fixed / fixed_time[key]
        verdicts.append(
            f"{label}: {t_scipy / t:.1f}x against {fixed_ratio:.1f}x "
            f"({'met' if t_scipy / t >= fixed_ratio else 'missed'}; tdstar free / "
            f"fixed {t / fixed_time[key]:.2f}, scipy {t_scipy / t_scipy_fixed:.2f})")
    return "; ".join(verdicts)


def main(argv=None):
    measured = here_and_with_small_loops(measure, __file__, argv)
    if measured is None:
        return  # (the child process: it printed its numbers)
    m, child = measured
    rows, fixed_rows, T_ref, J_ref = m["rows"], m["fixed_rows"], m["T_ref"], m["J_ref"]
    fixed_tol, t_scipy_fixed = m["fixed_tol"], m["t_scipy_fixed"]
    t_cold, t_cold_rk, t_bent, t_bent_rk, t_warm, t_scipy = (
        m[k] for k in ("t_cold", "t_cold_rk", "t_bent", "t_bent_rk", "t_warm",
                       "t_scipy"))

    lines = [
        "## Free final time: the sleigh, T free (`benchmarks/bench_free_time.py`)",
        "",
        f"Machine: {machine()}; 1-minute load average {m['load']:.1f} at "
        "the end of the run"
        + (" (above the core count: other jobs shared the cores, and the times are "
           "noisy)" if m["load"] > os.cpu_count() else "")
        + ". Command: `python benchmarks/bench_free_time.py`.",
        "",
        f"Sleigh from rest at 0 to rest at (1, 1, 0), cost int (c + |u|^2/2) dt, "
        f"c = {C:g}: reference T* = {T_ref:.12f}, J* = {J_ref:.12f} (tdstar, 8 x 32 "
        "GL3 steps). Every solver reaches T and J to 1e-8 (relative). Medians of "
        f"{ROUNDS} interleaved rounds, each solver once per round (scipy's time "
        "excludes the cost quadrature).",
        "",
        "| solver | median time | iterations | T, J rel. error | compile |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, t, it, err, comp in rows:
        lines.append(f"| {name} | {1e3 * t:.1f} ms | {it} | {err:.1e} | {comp} |")
    lines += [
        "",
        f"The same sleigh with T fixed at T* (scipy without the parameter, at "
        f"tol={fixed_tol:g}, {m['fixed_nodes']} final nodes: "
        f"{1e3 * t_scipy_fixed:.1f} ms), in this run:",
        "",
        "| tdstar, T fixed | median time | iterations | J rel. error | vs scipy |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, t, it, err in fixed_rows:
        lines.append(f"| {name} | {1e3 * t:.1f} ms | {it} | {err:.1e} | "
                     f"{t_scipy_fixed / t:.1f}x |")
    verdict, verdict_small = goal(m), goal(child)
    lines += [
        "",
        "Goal of issue 13, on the same problem in one run: the free-time solve as far "
        "ahead of scipy as the fixed-time one (each start and integrator against its "
        "own fixed-time counterpart). At XLA's defaults: " + verdict + ". With small "
        "loops inline (a child process of this run, `XLA_FLAGS` with "
        f"`{SMALL_LOOPS}`, the README's execution setting: process-wide, so a user's "
        "choice, not tdstar's default; its own rounds, load average "
        f"{child['load']:.1f}): " + verdict_small + ".",
    ]
    lines += ["", f"Speed-up over scipy: {t_scipy / t_cold:.1f}x from nothing (the "
              f"direct seed included; {t_scipy / t_cold_rk:.1f}x with DOP853 and the "
              f"chord), {t_scipy / t_bent:.1f}x from the same guess "
              f"({t_scipy / t_bent_rk:.1f}x with DOP853), {t_scipy / t_warm:.1f}x "
              "warm (T free). The seed is `tdstar.direct` with the horizon free (64 "
              "intervals; 6 iterations, its horizon searched along the straight line "
              "first: 7 without the search), after which the shooting takes 3 "
              "Newton iterations (6 from the fixed-horizon seed it replaced)."]
    text = "\n".join(lines)
    print(text)
    write_section("bench_free_time", text)


if __name__ == "__main__":
    main()
