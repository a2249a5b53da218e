"""tdstar against CasADi-generated C on the obstacle problem: the compiled reference.

The obstacle Hamiltonian of section 3.3 (m = J = 1, b = 0.1, centre (0.5, 0.5),
kappa = 0.25) is written in CasADi's symbolic language, Hamilton's equations by its
autodiff, and three programs are code-generated to C and compiled with the system
compiler (`gcc -O3`):

- the flow over unit time by DOP853 with 64 fixed steps (the same Butcher tableau as
  diffrax's `Dopri8`, read from diffrax), and the flow with its 10 x 10 Jacobian;
- one shooting segment (8 DOP853 steps) with its Jacobian, from which the
  multiple-shooting residual (8 segments, start and end fixed) and its block
  Jacobian are assembled, driven by Newton's method written in C beside it (dense
  Gaussian elimination), from the kappa = 0.24 solution to kappa = 0.25 (a warm
  solve), one call from Python. CasADi's own `rootfinder("newton")` cannot be
  code-generated.

Beside them, in the same process and interleaved, tdstar's counterparts: the flow and
`jax.jacfwd` of it with `tdstar.RungeKutta()` (DOP853, 64 steps) and
`tdstar.GaussLegendre(4)` (64 steps), and warm solves with `tdstar.solve` (the default
Gauss-Legendre 3 on 8 x 8 steps, and DOP853 on 8 x 8). Medians after compilation;
compile times separately; the accuracy of each against a converged reference.

Needs `pip install casadi` (a benchmark-only dependency). Run:
`python benchmarks/bench_casadi.py` (writes the `casadi` section of BENCHMARKS.md).
"""

import os
import statistics
import subprocess
import sys
import tempfile
import time

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import tdstar


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
from _casadi_homotopy import dop853_tableau, generate_c, LU_SOLVE_C  # noqa: E402
from _common import machine, write_section  # noqa: E402
from chaplygin_obstacle import lower_right_path, obstacle_problem  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

M, J, B, XC, YC = 1.0, 1.0, 0.1, 0.5, 0.5
STEPS = 64
SEGMENTS, SEGMENT_STEPS = 8, 8
REPEATS = 200


def obstacle_hamiltonian(ca, z, kappa):
    """The obstacle Hamiltonian of section 3.3 in CasADi's symbols."""
    x, y, th, y1, y2, px, py, pth, p1, p2 = (z[i] for i in range(10))
    r2 = (x - XC) ** 2 + (y - YC) ** 2
    return (J**2 * p1**2 / (2 * B**2) + M**2 * p2**2 / 2 + px * ca.cos(th) * y2 / M
            + py * ca.sin(th) * y2 / M + pth * y1 / J - kappa / (2 * r2))


# The obstacle's ends: rest at (0, 0, 0) and at (1, 1, 0).
OBSTACLE_START, OBSTACLE_END = (0.0,) * 5, (1.0, 1.0, 0.0, 0.0, 0.0)


def casadi_programs(workdir, hamiltonian=obstacle_hamiltonian, start=OBSTACLE_START,
                    end=OBSTACLE_END):
    """The flow, the flow with its Jacobian and the multiple-shooting Newton in C
    for `hamiltonian(casadi, z, kappa)` (10 states: 3 q, 2 y and their costates),
    from `start` to `end` (the 5 states (q, y) at each end); the C Newton's unknowns
    are the initial costates and the inner nodes' states."""
    import casadi as ca

    z = ca.SX.sym("z", 10)
    kappa = ca.SX.sym("kappa")
    H = hamiltonian(ca, z, kappa)
    g = ca.gradient(H, z)
    field = ca.Function("field", [z, kappa], [ca.vertcat(g[5:], -g[:5])])

    c, a, b = dop853_tableau()
    h = ca.SX.sym("h")
    ks = []
    for ci, row in zip(c, a):
        zi = z
        for j, aij in row:
            zi = zi + h * aij * ks[j]
        ks.append(field(zi, kappa))
    z_next = z
    for i, bi in b:
        z_next = z_next + h * bi * ks[i]
    step = ca.Function("step", [z, kappa, h], [z_next])

    def flow(z0, kap, t0, t1, n):
        zz = z0
        for _ in range(n):
            zz = step(zz, kap, (t1 - t0) / n)
        return zz

    Z0 = ca.MX.sym("z0", 10)
    K = ca.MX.sym("kappa")
    z1 = flow(Z0, K, 0.0, 1.0, STEPS)
    flow_fn = ca.Function("flow", [Z0, K], [z1])
    flow_jac = ca.Function("flow_jac", [Z0, K], [z1, ca.jacobian(z1, Z0)])

    # Multiple shooting, as tdstar does it: one compiled segment flow with its 10 x 10
    # Jacobian, and the block-bidiagonal shooting matrix assembled around it. (CasADi's
    # `rootfinder("newton")` cannot be code-generated, and its Jacobian of the whole
    # residual in the 75 unknowns does not see the blocks: measured 2 ms an iteration.)
    T0, T1 = ca.MX.sym("t0"), ca.MX.sym("t1")
    zs = flow(Z0, K, T0, T1, SEGMENT_STEPS)
    # Dense, so that the generated code writes all 100 entries (column-major).
    segment = ca.Function("segment", [Z0, K, T0, T1],
                          [zs, ca.densify(ca.jacobian(zs, Z0))])
    n_u = 5 + 10 * (SEGMENTS - 1)
    programs = {"flow": flow_fn, "flow_jac": flow_jac, "segment": segment}
    compiled, compile_seconds = {}, {}
    for name, fn in programs.items():
        c_file = generate_c(workdir, f"{name}.c", fn)
        so_file = os.path.join(workdir, f"{name}.so")
        start_t = time.perf_counter()
        sources = [c_file]
        if name == "segment":
            driver = os.path.join(workdir, "newton.c")
            with open(driver, "w") as f:
                f.write(NEWTON_C % {"start": ", ".join(map(repr, map(float, start))),
                                    "end": ", ".join(map(repr, map(float, end)))})
            sources.append(driver)
        subprocess.run(["gcc", "-O3", "-march=native", "-fPIC", "-shared", *sources,
                        "-o", so_file, "-lm"], check=True)
        compile_seconds[name] = time.perf_counter() - start_t
        compiled[name] = ca.external(fn.name(), so_file)
        if name == "segment":
            import ctypes

            lib = ctypes.CDLL(so_file)
            lib.newton.restype = ctypes.c_int
            lib.newton.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.c_double,
                                   ctypes.c_double, ctypes.c_int]
            compiled["newton_c"] = lib.newton
    return compiled, compile_seconds, n_u


NEWTON_C = r"""
/* Multiple-shooting Newton around the generated `segment` (8 segments, start and
   end fixed): the block-bidiagonal Jacobian assembled densely, solved by Gaussian
   elimination with partial pivoting, as a compiled counterpart of tdstar.solve. */
#include <math.h>
#include <string.h>
typedef long long int casadi_int;
int segment(const double** arg, double** res, casadi_int* iw, double* w, int mem);
int segment_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw,
                 casadi_int* sz_w);
#define SEG %(segments)d
#define NU (5 + 10 * (SEG - 1))
static double work[100000];
static casadi_int iwork[10000];

/* The generated code uses `arg` and `res` beyond the inputs and outputs as scratch
   for its inner calls: both arrays are sized by `segment_work`. */
static const double* arg[1000];
static double* res[1000];

static int segment_flow(const double* z, double kappa, double t0, double t1,
                        double* z1, double* jac) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  segment_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  if (sz_arg > 1000 || sz_res > 1000 || sz_iw > 10000 || sz_w > 100000) return 1;
  arg[0] = z; arg[1] = &kappa; arg[2] = &t0; arg[3] = &t1;
  res[0] = z1; res[1] = jac;  /* jac column-major, 10 x 10 */
  return segment(arg, res, iwork, work, 0);
}

%(lu_solve)s
int newton(double* u, double kappa, double tol, int max_iter) {
  static double A[NU * NU], r[NU], z[10], z1[10], jac[100];
  const double start[5] = {%%(start)s}, end[5] = {%%(end)s};
  for (int it = 0; it < max_iter; it++) {
    memset(A, 0, sizeof(A));
    for (int k = 0; k < SEG; k++) {
      const double* node;
      if (k == 0) { memcpy(z, start, 5 * sizeof(double)); memcpy(z + 5, u, 5 * sizeof(double)); node = z; }
      else node = u + 5 + 10 * (k - 1);
      if (segment_flow(node, kappa, (double)k / SEG, (double)(k + 1) / SEG, z1, jac))
        return -2;
      int col0 = k == 0 ? 0 : 5 + 10 * (k - 1), ncols = k == 0 ? 5 : 10, skip = k == 0 ? 5 : 0;
      int nrows = k < SEG - 1 ? 10 : 5, row0 = 10 * k;
      for (int i = 0; i < nrows; i++) {
        r[row0 + i] = k < SEG - 1 ? z1[i] - u[5 + 10 * k + i] : z1[i] - end[i];
        for (int j = 0; j < ncols; j++) A[(row0 + i) * NU + col0 + j] = jac[(skip + j) * 10 + i];
        if (k < SEG - 1) A[(row0 + i) * NU + 5 + 10 * k + i] -= 1.0;
      }
    }
    if (lu_solve(A, r, NU)) return -1;
    double step = 0, size = 0;
    for (int i = 0; i < NU; i++) { u[i] -= r[i]; step = fmax(step, fabs(r[i])); size = fmax(size, fabs(u[i])); }
    if (step <= tol * (1 + size)) return it + 1;
  }
  return max_iter;
}
""" % {"segments": SEGMENTS, "lu_solve": LU_SOLVE_C}  # noqa: UP031 (C code: braces)


def median_seconds(fn, repeats=REPEATS):
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    bvp = obstacle_problem()
    dogleg = optx.Dogleg(rtol=1e-10, atol=1e-10)
    fine = {k: tdstar.solve(bvp, {"kappa": k}, guess=lower_right_path, steps=48,
                            root_finder=dogleg) for k in (0.24, 0.25)}
    ref_cost = float(fine[0.25].cost)
    z0 = fine[0.25].zs[0]
    args = {"kappa": jnp.asarray(0.25)}
    exact_z1 = np.asarray(tdstar.flow(
        bvp.hamiltonian, z0, 0.0, 1.0, args,
        integrator=tdstar.Adaptive(dfx.Dopri8(), rtol=1e-14, atol=1e-14)))

    rows = []
    with tempfile.TemporaryDirectory() as workdir:
        c_fns, c_compile, n_u = casadi_programs(workdir)
        z0_np = np.asarray(z0)
        c_flow = c_fns["flow"]
        c_flow_jac = c_fns["flow_jac"]
        z0_np = np.asarray(z0)
        c_flow, c_flow_jac = c_fns["flow"], c_fns["flow_jac"]
        c_z1 = np.asarray(c_flow(z0_np, 0.25)).ravel()
        c_err = np.max(np.abs(c_z1 - exact_z1)) / np.max(np.abs(exact_z1))

        newton_c = c_fns["newton_c"]

        def c_newton(u, kappa, tol=1e-12, max_iter=20):
            """Newton in C (one ctypes call); returns the unknowns and iterations."""
            import ctypes

            u = np.ascontiguousarray(u, dtype=float).copy()
            its = newton_c(u.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), kappa,
                           tol, max_iter)
            return u, its

        # tdstar's flows.
        def jitted(integrator):
            f = jax.jit(lambda z: tdstar.flow(bvp.hamiltonian, z, 0.0, 1.0, args,
                                              integrator=integrator, steps=STEPS))
            return f, jax.jit(jax.jacfwd(f))

        flows = {"tdstar RungeKutta (DOP853)": jitted(tdstar.RungeKutta()),
                 "tdstar GaussLegendre(4)": jitted(tdstar.GaussLegendre(4))}
        compile_t = {}
        for name, (f, jf) in flows.items():
            t = time.perf_counter()
            jax.block_until_ready(jf(z0))
            compile_t[name] = time.perf_counter() - t
            jax.block_until_ready(f(z0))
        times = {name: ([], []) for name in list(flows) + ["CasADi C (DOP853)"]}
        for _ in range(5):  # interleaved rounds
            for name, (f, jf) in flows.items():
                times[name][0].append(median_seconds(
                    lambda: jax.block_until_ready(f(z0)), REPEATS // 5))
                times[name][1].append(median_seconds(
                    lambda: jax.block_until_ready(jf(z0)), REPEATS // 5))
            times["CasADi C (DOP853)"][0].append(median_seconds(
                lambda: c_flow(z0_np, 0.25), REPEATS // 5))
            times["CasADi C (DOP853)"][1].append(median_seconds(
                lambda: c_flow_jac(z0_np, 0.25), REPEATS // 5))
        c_flow_s = statistics.median(times["CasADi C (DOP853)"][0])
        c_jac_s = statistics.median(times["CasADi C (DOP853)"][1])
        for name, (f, _) in flows.items():
            err = float(np.max(np.abs(np.asarray(f(z0)) - exact_z1))
                        / np.max(np.abs(exact_z1)))
            fs, js = (statistics.median(x) for x in times[name])
            rows.append((name, err, fs, js, js / c_jac_s, compile_t[name]))
        rows.append(("CasADi C (DOP853)", c_err, c_flow_s, c_jac_s, 1.0,
                     c_compile["flow_jac"]))

        # Warm solves, kappa 0.24 -> 0.25.
        solve_rows = []
        warm_configs = {
            "tdstar.solve, GaussLegendre(3), 8 x 8 (default)": dict(),
            "tdstar.solve, RungeKutta (DOP853), 8 x 8":
                dict(integrator=tdstar.RungeKutta()),
            "tdstar.solve, RungeKutta (DOP853), 8 x 8, ContinuationNewton (chord)":
                dict(integrator=tdstar.RungeKutta(),
                     root_finder=tdstar.ContinuationNewton()),
        }
        warm_fns = {}
        for name, kw in warm_configs.items():
            t = time.perf_counter()  # the first solve of this configuration compiles
            guess = tdstar.solve(bvp, {"kappa": 0.24}, guess=fine[0.24], **kw)
            jax.block_until_ready(guess.cost)
            first = time.perf_counter() - t
            fn = lambda kw=kw, guess=guess: tdstar.solve(  # noqa: E731
                bvp, {"kappa": 0.25}, guess=guess, **kw)
            warm_fns[name] = (fn, first, fn())
        # CasADi's warm start: its own kappa = 0.24 solution.
        u_guess = np.zeros(n_u)
        u_guess[:5] = np.asarray(fine[0.24].zs[0, 5:])
        u_guess[5:] = np.asarray(fine[0.24].zs[1:-1]).ravel()
        u24, _ = c_newton(u_guess, 0.24)
        u25, c_iterations = c_newton(u24, 0.25)
        c_cost_z0 = np.concatenate([[0, 0, 0, 0, 0], u25[:5]])
        c_cost_err = np.max(np.abs(c_cost_z0[5:] - np.asarray(fine[0.25].zs[0, 5:])))
        warm_times = {name: [] for name in list(warm_fns) + ["CasADi C Newton"]}
        for _ in range(5):
            for name, (fn, _, _) in warm_fns.items():
                warm_times[name].append(median_seconds(
                    lambda fn=fn: jax.block_until_ready(fn().cost), 10))
            warm_times["CasADi C Newton"].append(median_seconds(
                lambda: c_newton(u24, 0.25), 40))
        c_warm = statistics.median(warm_times["CasADi C Newton"])
        for name, (fn, first, sol) in warm_fns.items():
            s = statistics.median(warm_times[name])
            solve_rows.append((name, abs(float(sol.cost) - ref_cost) / ref_cost,
                               int(sol.iterations), s, s / c_warm, first))
        solve_rows.append(("CasADi C segment flow + Jacobian, Newton in C, 8 x 8 DOP853",
                           c_cost_err, c_iterations, c_warm, 1.0,
                           c_compile["segment"]))

    lines = [
        "## tdstar against CasADi-generated C (obstacle, kappa = 0.25)",
        "",
        f"Machine: {machine()}; CasADi code generated to C, `gcc -O3 -march=native`.",
        "Medians after compilation over 5 interleaved rounds; compile = first call",
        "(tdstar: tracing + XLA; CasADi: gcc on the generated file).",
        "",
        "Flow over unit time from the extremal's initial state, 64 steps; error",
        "relative to an adaptive Dopri8 at 1e-14:",
        "",
        "| integrator | rel. error | flow | flow + Jacobian | vs C | compile |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, err, fs, js, ratio, comp in rows:
        lines.append(f"| {name} | {err:.1e} | {fs * 1e3:.3f} ms | {js * 1e3:.3f} ms "
                     f"| {ratio:.1f}x | {comp:.2f} s |")
    lines += [
        "",
        "Warm solve from the kappa = 0.24 solution (error: relative in the cost "
        "against 8 x 48 GL3 steps; for CasADi, max error of the initial costates):",
        "",
        "| solve | error | iterations | time | vs C | compile + first solve |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, err, its, s, ratio, first in solve_rows:
        its_s = "-" if its is None else str(its)
        lines.append(f"| {name} | {err:.1e} | {its_s} | {s * 1e3:.2f} ms | "
                     f"{ratio:.1f}x | {first:.2f} s |")
    best_flow = min(rows[:-1], key=lambda r: r[4])
    best_solve = min(solve_rows[:-1], key=lambda r: r[4])
    lines += [
        "",
        "Goals (issue 11), in this run: flow + Jacobian at most 2x the C: "
        f"{best_flow[4]:.2f}x ({best_flow[0]}; "
        f"{'met' if best_flow[4] <= 2 else 'missed'}); warm solve at most 2x the C "
        f"Newton: {best_solve[4]:.2f}x ({best_solve[0]}; "
        f"{'met' if best_solve[4] <= 2 else 'missed'}).",
    ]
    lines += ["", "Reproduce: `python benchmarks/bench_casadi.py`."]
    text = "\n".join(lines)
    print(text)
    write_section("casadi", text)


if __name__ == "__main__":
    main()
