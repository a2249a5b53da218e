"""The barrier homotopy (issue 13) against scipy's `solve_bvp`: minimum time for the
double integrator with |u| <= 1, free final time.

From rest at 0 to rest at d = 1 (T* = 2), cost int (1 + epsilon b(u)) dt with the
box's log-barrier b(u) = -log(1 - u^2) and the closed-form maximiser
u = pv / (epsilon + sqrt(epsilon^2 + pv^2)); epsilon from 1 to 1e-4 over 9 values
(half-decades). In one run, after compilation, the median time of

- tdstar: one `tdstar.sweep` (Continuation) from the epsilon = 1 solution, compiled
  once for all epsilons: 8 segments x 16 GL3 steps and 8 x 8 DOP853 steps at the
  defaults, and 8 x 4 DOP853 steps with looser corrections and the tangent
  predictor, set for the accuracy asked;
- scipy: `solve_bvp` in s in [0, 1] with p = T, the same epsilons in order, each
  started from the previous solution (scipy's own continuation), at the loosest
  tolerance (in decades) that reaches the accuracy below on every epsilon;
- the yardstick of issue 13's goal: the fixed-time sleigh of bench_free_time.py,
  tdstar from nothing against scipy, timed in the same rounds;

each checked to give T(epsilon) within 3e-7 (relative) of a tight reference (scipy
at tol 1e-9; tdstar's fixed steps converge slowly at the sharp switch of small
epsilon: 8 x 16 GL3 steps are 2.3e-7 off at epsilon = 1e-4). Then the exact limit
by `tdstar.multi_arc` from the last point: its time and its error against T* = 2.
The compiled reference: the same shooting and continuation as CasADi-generated C
(_casadi_homotopy.py), in the same rounds. Compile times separately. All of it again
in a child process with XLA's small loops inline (`_common.SMALL_LOOPS`, a
process-wide execution setting), each setting's ratios from its own rounds. Writes
its section of BENCHMARKS.md.

Run: `python benchmarks/bench_bounds.py`.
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
from _casadi_homotopy import CasadiHomotopy  # noqa: E402
from _common import (  # noqa: E402
    here_and_with_small_loops,
    machine,
    SMALL_LOOPS,
    write_section,
)
from bench_free_time import (  # noqa: E402
    fixed_time_from_nothing,
    reference as free_time_reference,
)


D = 1.0
EPSILONS = np.geomspace(1.0, 1e-4, 9)
ACCURACY = 3e-7
REPEATS = 7  # multi-arc calls
ROUNDS = 11  # interleaved rounds of the sweeps, scipy and the yardstick


def problem():
    system = tdstar.NonholonomicSystem(lambda q, a: jnp.eye(1),
                                       lambda q, a: jnp.eye(1), nq=1, ny=1)
    return tdstar.OptimalControlProblem(system, lambda q, y, u, a: jnp.ones(()),
                                        quadratic=True, bounds=(-1.0, 1.0),
                                        saturation="barrier")


def path(t, T=2.5):
    s = t / T
    return jnp.array([D * (3 * s**2 - 2 * s**3)]), jnp.array(
        [D * (6 * s - 6 * s**2) / T])


def scipy_homotopy(first, tol):
    """scipy's continuation in epsilon from tdstar's epsilon = 1 solution."""
    s = np.linspace(0.0, 1.0, 41)
    T = float(first.t1)
    z = np.asarray(first.states(s * T)).T
    times = []
    for eps in EPSILONS:
        def u_of(pv):
            return pv / (eps + np.sqrt(eps**2 + pv**2))

        def rhs(s_, z_, p):
            x, v, px, pv = z_
            u = u_of(pv)
            return p[0] * np.vstack([v, u, np.zeros_like(px), -px])

        def bc(a, b, p):
            x, v, px, pv = b
            u = u_of(pv)
            H = px * v + pv * u - 1 + eps * np.log(1 - u**2)
            return np.array([a[0], a[1], b[0] - D, b[1], H])

        res = scipy.integrate.solve_bvp(rhs, bc, s, z, p=[T], tol=tol,
                                        max_nodes=100000)
        if not res.success:
            print(f"  scipy tol {tol:g}: failed at epsilon {eps:g}: {res.message}")
            return None
        s, z, T = res.x, res.y, float(res.p[0])
        times.append(T)
    return np.array(times)


def measure():
    """Everything timed in this process: `{"rows", "lead", "fixed_lead",
    "fixed_tol", "multi_arc", "limit", "switch_error", "names", "load"}`, as JSON-able
    values (the child process under SMALL_LOOPS prints them)."""
    prob = problem()
    bvp = tdstar.BVP(prob, 0.0, tdstar.FreeTime(2.5), tdstar.Fixed([0.0], [0.0]),
                     tdstar.Fixed([D], [0.0]))
    first = tdstar.solve(bvp, {"epsilon": 1.0}, guess=path, steps=16,
                         root_finder=optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12))
    args = {"epsilon": jnp.asarray(EPSILONS)}
    # The reference: scipy's collocation at tol 1e-9 (an independent method; at
    # epsilon = 1e-4 the switch is ~1e-4 wide and tdstar's fixed steps converge
    # slowly there: 8 x 16, 32, 64 GL3 steps are 2.3e-7, 5.2e-8, 1.5e-8 off).
    reference = scipy_homotopy(first, 1e-9)

    # The sweeps: Gauss-Legendre and DOP853 at the defaults, and DOP853 set for the
    # accuracy asked (as scipy's tolerance is below): 8 segments x 4 steps (the
    # segments are stepped together, so 4 steps in sequence; 2.0e-7 off, against
    # 5.2e-8 for 8 x 8), the corrections to 1e-8 instead of 1e-12, the tangent
    # predictor.
    sweeps = {
        "tdstar.sweep, 8 x 16 GL3 (defaults)":
            lambda: tdstar.sweep(bvp, args, guess=first, steps=16),
        "tdstar.sweep, 8 x 8 DOP853 (defaults)":
            lambda: tdstar.sweep(bvp, args, guess=first, steps=8,
                                 integrator=tdstar.RungeKutta()),
        "tdstar.sweep, 8 x 4 DOP853, tangent predictor, corrections to 1e-8":
            lambda: tdstar.sweep(bvp, args, guess=first, steps=4,
                                 integrator=tdstar.RungeKutta(),
                                 mode=tdstar.Continuation(predictor="tangent"),
                                 root_finder=tdstar.ContinuationNewton(rtol=1e-8,
                                                                       atol=1e-8)),
    }
    rows, thunks = [], {}
    for name, run in sweeps.items():
        start = time.perf_counter()
        sweep = jax.block_until_ready(run())
        compile_s = time.perf_counter() - start
        err = np.max(np.abs(np.asarray(sweep.t1) - reference) / reference)
        assert bool(np.all(sweep.converged)) and err < ACCURACY, (name, err)
        rows.append([name, None, err, f"{compile_s:.1f} s",
                     int(np.sum(sweep.iterations))])
        thunks[name] = run
    last = sweep[-1]  # the last sweep's (8 x 4 DOP853): multi-arc starts there

    tol, err_sp = None, None
    for tol_try in 10.0 ** -np.arange(3, 11):
        T_sp = scipy_homotopy(first, tol_try)
        if T_sp is not None:
            err = np.max(np.abs(T_sp - reference) / reference)
            print(f"  scipy tol {tol_try:g}: T error {err:.1e}")
            if err < ACCURACY:
                tol, err_sp = tol_try, err
                break
    scipy_name = f"scipy solve_bvp, continuation in epsilon, tol {tol:g}"
    rows.append([scipy_name, None, err_sp, "", "-"])
    thunks[scipy_name] = lambda: scipy_homotopy(first, tol)

    # The compiled reference: the same 8 x 4 DOP853 multiple shooting and
    # continuation as CasADi-generated C (_casadi_homotopy.py), from the same first
    # solution, timed in the same rounds.
    start = time.perf_counter()
    compiled = CasadiHomotopy(D, tol=1e-8)
    compile_c = time.perf_counter() - start
    u0 = compiled.unknowns(first.zs, first.t1)
    T_c, iters_c = compiled(u0, EPSILONS)
    err_c = np.max(np.abs(T_c - reference) / reference)
    assert err_c < ACCURACY, err_c
    c_name = ("CasADi-generated C (gcc -O3): the same 8 x 4 DOP853 shooting, Newton "
              "with a fresh Jacobian each iteration from the previous epsilon's "
              "solution, to 1e-8")
    rows.append([c_name, None, err_c, f"{compile_c:.1f} s", int(np.sum(iters_c))])
    thunks[c_name] = lambda: compiled(u0, EPSILONS)[0]

    # The yardstick of the goal, in the same rounds: the fixed-time sleigh solve
    # from nothing against scipy (bench_free_time.py's fixed-time rows).
    T_ref, J_ref = free_time_reference()
    yardstick, _, fixed_tol, _ = fixed_time_from_nothing(T_ref, J_ref)
    thunks.update({"fixed: " + name: f for name, f in yardstick.items()})

    times = {name: [] for name in thunks}
    for _ in range(ROUNDS):
        for name, fn in thunks.items():
            t = time.perf_counter()
            out = fn()
            jax.block_until_ready(getattr(out, "t1", getattr(out, "cost", out)))
            times[name].append(time.perf_counter() - t)
    median = {name: statistics.median(ts) for name, ts in times.items()}
    for row in rows:
        row[1] = median[row[0]]
    sp = median[scipy_name]
    lead = {name: sp / median[name] for name in sweeps}
    lead[c_name] = sp / median[c_name]
    fixed_lead = {name: median["fixed: scipy"] / median["fixed: " + name]
                  for name in yardstick if name != "scipy"}

    start = time.perf_counter()
    arcs = tdstar.multi_arc(bvp, last)
    compile_ma = time.perf_counter() - start
    rows_ma = []
    for _ in range(REPEATS):
        t = time.perf_counter()
        jax.block_until_ready(tdstar.multi_arc(bvp, last).t1)
        rows_ma.append(time.perf_counter() - t)
    ma = statistics.median(rows_ma)

    gl3, rk_default, rk_set = sweeps
    return dict(
        rows=rows, lead=lead, fixed_lead=fixed_lead, fixed_tol=fixed_tol,
        multi_arc=[ma, abs(float(arcs.t1) - 2), compile_ma],
        limit=float(last.t1) - 2,
        switch_error=abs(float(arcs.switching_times[0]) - 1),
        names=dict(gl3=gl3, rk_default=rk_default, rk_set=rk_set, c=c_name,
                   fixed_gl3=next(n for n in yardstick if "GL3" in n),
                   fixed_rk=next(n for n in yardstick if "DOP853" in n)),
        load=os.getloadavg()[0],
    )


def table(m):
    """The markdown table of one setting's `measure()`."""
    lines = [f"| {name} | {1e3 * t:.1f} ms | {its} | {err:.1e} | {comp} |"
             for name, t, err, comp, its in m["rows"]]
    ma, ma_err, ma_compile = m["multi_arc"]
    lines.append("| tdstar.multi_arc from the epsilon = 1e-4 point of the last sweep "
                 f"(exact limit) | {1e3 * ma:.1f} ms | - | T - T* = {ma_err:.1e} | "
                 f"{ma_compile:.1f} s |")
    return "\n".join(lines)


def verdicts(m):
    """One setting's leads over scipy against its yardstick, in words."""
    n, lead, fixed = m["names"], m["lead"], m["fixed_lead"]

    def verdict(ours, theirs):
        return "met" if ours >= theirs else "missed"

    rk = max(lead[n["rk_default"]], lead[n["rk_set"]])
    return (f"GL3 at the defaults {lead[n['gl3']]:.2f}x against "
            f"{fixed[n['fixed_gl3']]:.1f}x "
            f"({verdict(lead[n['gl3']], fixed[n['fixed_gl3']])}); DOP853 at the "
            f"defaults {lead[n['rk_default']]:.2f}x and set for the accuracy asked "
            f"{lead[n['rk_set']]:.2f}x, against {fixed[n['fixed_rk']]:.1f}x "
            f"({verdict(rk, fixed[n['fixed_rk']])})")


def c_ms(m):
    """The C homotopy's median, in ms, from one setting's `measure()`."""
    return f"{1e3 * next(t for name, t, *_ in m['rows'] if name == m['names']['c']):.2f} ms"


def c_per_iteration(m):
    """The C homotopy's median over its Newton iterations, in us."""
    row = next(r for r in m["rows"] if r[0] == m["names"]["c"])
    return f"{1e6 * row[1] / row[4]:.0f}"


def distance(m, key):
    """A tdstar row's time over the C homotopy's, in one setting's rounds."""
    times = {name: t for name, t, *_ in m["rows"]}
    return f"{times[m['names'][key]] / times[m['names']['c']]:.0f}"


def main(argv=None):
    measured = here_and_with_small_loops(measure, __file__, argv)
    if measured is None:
        return  # (the child process: it printed its numbers)
    here, child = measured
    n = here["names"]
    text = f"""## Bounded controls: the barrier homotopy against scipy (bench_bounds.py)

`python benchmarks/bench_bounds.py` on {machine()}, load average {here["load"]:.1f}
(and {child["load"]:.1f} at the end of the child process).
Minimum time for the double integrator (d = 1, |u| <= 1, T* = 2), the log-barrier
homotopy over 9 values of epsilon from 1 to 1e-4, free final time, every T(epsilon)
within {ACCURACY:g} (relative) of a tight reference (scipy at tol 1e-9). Medians of
{ROUNDS} interleaved rounds after compilation (multi-arc: {REPEATS} calls after
them). Iterations: the corrections summed over the 9 points. Everything is measured
twice: at XLA's defaults, and again in a child process with small loops inline
(`XLA_FLAGS` with `{SMALL_LOOPS}`, the execution setting of the README's "The first
call, and the execution settings": process-wide, so a user's choice, not tdstar's
default), each setting with its own yardstick and scipy in its own rounds.

At XLA's defaults:

| what | median | iterations | accuracy reached | compile |
| --- | --- | --- | --- | --- |
{table(here)}

With small loops inline (the child process):

| what | median | iterations | accuracy reached | compile |
| --- | --- | --- | --- | --- |
{table(child)}

The yardstick of issue 13's goal, in the same rounds: the sleigh with T fixed at T*
(bench_free_time.py), tdstar from nothing against scipy at tol {here["fixed_tol"]:g}:
{here["fixed_lead"][n["fixed_gl3"]]:.1f}x with GL3,
{here["fixed_lead"][n["fixed_rk"]]:.1f}x with DOP853 at XLA's defaults;
{child["fixed_lead"][n["fixed_gl3"]]:.1f}x and {child["fixed_lead"][n["fixed_rk"]]:.1f}x
with small loops inline.

The homotopy's lead over scipy, against the yardstick with the same integrator and
setting. At XLA's defaults: {verdicts(here)}. With small loops inline:
{verdicts(child)}. The barrier's limit T(1e-4) - T* = {here["limit"]:.2e}
(O(epsilon)); multi-arc shooting gives the exact limit and the switch at T*/2
(error {here["switch_error"]:.1e}).

The distance to compiled code, in the same rounds: the CasADi-generated C of the same
shooting and continuation (_casadi_homotopy.py) takes {c_ms(here)} at XLA's defaults
({c_ms(child)} in the child), {here["lead"][n["c"]]:.0f}x ahead of scipy; tdstar's
DOP853 sweep set for the accuracy is {distance(here, "rk_set")}x its time at XLA's
defaults and {distance(child, "rk_set")}x with small loops inline (at the defaults
{distance(here, "rk_default")}x and {distance(child, "rk_default")}x). C spends
{c_per_iteration(here)} us per Newton iteration (8 segments x 4 steps with their
Jacobians, the 31 x 31 elimination); tdstar's
programs, made of XLA:CPU kernels each run on arrays of 4 to 40 numbers, spend most
of theirs on launching kernels and loop iterations rather than on arithmetic.

Where the DOP853 sweep's time goes at XLA's defaults (2026-12-22, measured apart on
the 8 x 4 configuration at commit 91d169a): a sweep of one point costs ~1.9 ms (the
guess, the dispatch of the one compiled program, its first residual and Jacobian,
the Solution), each further point ~0.2 ms (at 68a28e6: ~3.8-4.8 ms and ~1.1-1.9 ms).
On XLA:CPU at its defaults such programs cost about the number of kernels they run
(~145 ns each, one after another, on arrays this small), and three changes cut that
number: the maximised Hamiltonian's derivative holds u at the maximiser (the
envelope theorem, a custom JVP) instead of differentiating through the solve of the
maximum condition, the vector field differentiates H in its four parts instead of
the flat state, and the DOP853 step multiplies each stage's combination by h once:
183 -> 53 -> 14 kernels per step (counted in the optimised HLO). Tried and not kept:
unrolling the lockstep loop (compile 75-86 s, the sweep 28-40 ms against 13-15 ms
before these changes). Before them, neither more segments with fewer steps (16 x 2,
32 x 1) nor looser corrections or a Jacobian refreshed less often made the sweep
faster, and Gauss-Legendre's segments stepped together (lockstep, as DOP853 is) took
68 instead of 124 ms, bit for bit the same numbers (not adopted: on the obstacle, 10
states, lockstep GL3 was measured slower than the loop).
"""
    print(text)
    write_section("bench_bounds", text)


if __name__ == "__main__":
    main()
