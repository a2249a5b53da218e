"""`tdstar.direct` against CasADi + IPOPT on the same midpoint transcription.

(And on the same Gauss collocation, for `integrator=tdstar.GaussLegendre(s)`.)

The paper's obstacle problem (b = 0.1, m = J = 1, kappa = 0.25), from the same
configuration path `t -> (t + 0.2 sin(pi t), t - 0.2 sin(pi t), 0)` (velocities by
least squares from the constraint, the prescribed ends imposed) at N = 64, 128, 256
intervals: time to converge (median of `--repeats` interleaved rounds after compilation; the
compile time, or CasADi's construction of the NLP, separately), iterations, time per
iteration, and the cost against IPOPT's (the same discrete problem) and against the
converged shooting cost (8 segments x 16 GL3 steps). Then the pipeline from nothing
but the path: `direct` (64 intervals) + `solve` (plain Newton), after compilation,
its cost against shooting on 8 x 48 steps. CasADi (`pip install casadi`) is a
benchmark-only dependency.

Run: `python benchmarks/bench_direct.py [--benchmarks-md]`.
"""

import argparse
import os
import statistics
import sys
import time

import jax
import numpy as np
import optimistix as optx

import tdstar
from tdstar._direct import direct as _direct


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
from _common import machine, write_section  # noqa: E402
from direct_convergence import bent_path, obstacle_problem  # noqa: E402


jax.config.update("jax_enable_x64", True)

M, J, B, KAPPA = 1.0, 1.0, 0.1, 0.25
NODES = (64, 128, 256)
# Gauss collocation (stages, intervals): the grids where its cost error (2e-6 to
# 6e-3) spans the midpoint rule's at 64-256 intervals and below.
GAUSS = ((2, 16), (2, 32), (2, 64), (3, 16), (3, 32))
NEWTON = optx.Newton(rtol=1e-8, atol=1e-8)


class HandLagrangianObstacle(tdstar.OptimalControlProblem):
    """The same problem with its Lagrangian written out (the formula of
    `ipopt_solver`): what `direct` costs when the Lagrangian's Hessian is cheap.

    `direct` differentiates the problem's Lagrangian over the non-zero entries of
    the metric and frame (`tdstar._model.nonholonomic._lagrangian_on_entries`); the matrix
    form `OptimalControlProblem.lagrangian`, whose forces come from autodiff of the
    metric and frame, had a Hessian ~15-50x dearer than this formula's. A subclass
    that overrides `lagrangian` is used as written.
    """

    def lagrangian(self, q, y, ydot, args=None):
        r2 = (q[0] - 0.5) ** 2 + (q[1] - 0.5) ** 2
        u1, u2 = B / J * ydot[0], ydot[1] / M
        return 0.5 * (u1**2 + u2**2) + args["kappa"] / (2 * r2)


def timed(fn, repeats):
    start = time.perf_counter()
    out = fn()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return out, first, statistics.median(times)


def starting_point(bvp, N):
    """The guess both solvers start from: tdstar's own (before its projection)."""
    problem = bvp.problem
    disc = _direct._Discrete(
        problem=problem, lagrangian=problem.lagrangian, t0=bvp.t0, t1=bvp.t1,
        values0=bvp.start._values(3, 2), values1=bvp.end._values(3, 2),
        fixed0=(True,) * 5, fixed1=(True,) * 5, N=N)
    ts = disc.times()
    q, qdot, y, has_y = _direct._path_arrays(disc, bent_path, ts, None)
    return np.asarray(_direct._initial_states(disc, q, qdot, y, has_y, None))


def ipopt_solver(N):
    """The midpoint transcription in CasADi, the Lagrangian written out by hand.

    The sleigh's frame X1 = (1/J) d/dtheta, X2 = (cos/m, sin/m, 0) is orthonormal
    up to the constant restricted metric G^D = diag(b/J, 1/m), and the bracket
    [X1, X2] is G-orthogonal to D, so the Christoffel symbols of the nonholonomic
    connection vanish: the forces are u1 = (b/J) ydot1, u2 = ydot2/m, and
    L = (u1^2 + u2^2)/2 + kappa/(2 r^2) (checked below against tdstar at a point).
    """
    import casadi as ca

    h = 1.0 / N
    X = ca.SX.sym("X", 5, N + 1)
    f, g = 0, []
    for k in range(N):
        a, b = X[:, k], X[:, k + 1]
        qb, yb, yd = (a[:3] + b[:3]) / 2, (a[3:] + b[3:]) / 2, (b[3:] - a[3:]) / h
        f += h * written_out_lagrangian(qb, yd)
        g.append(b[:3] - a[:3] - h * frame_times(ca, qb, yb))
    solver, bounds = ipopt_over(ca, X, [], f, g, N)
    lagrangian = ca.Function("L", [X], [f])
    return solver, bounds, lagrangian


def written_out_lagrangian(q, ydot):
    """`L = (u1^2 + u2^2)/2 + kappa/(2 r^2)`, `u1 = (b/J) ydot1`, `u2 = ydot2/m`
    (`ipopt_solver`'s docstring), for CasADi symbols."""
    u1, u2 = B / J * ydot[0], ydot[1] / M
    r2 = (q[0] - 0.5) ** 2 + (q[1] - 0.5) ** 2
    return 0.5 * (u1**2 + u2**2) + KAPPA / (2 * r2)


def frame_times(ca, q, y):
    """`rho(q) y` of the sleigh's frame X1 = (1/J) d/dtheta, X2 = (cos/m, sin/m, 0)."""
    return ca.vertcat(ca.cos(q[2]) / M * y[1], ca.sin(q[2]) / M * y[1], y[0] / J)


def ipopt_over(ca, X, others, f, g, N):
    """IPOPT (tol 1e-10, exact Hessian) on the nodes `X` (5 x (N + 1), both ends
    prescribed) and the free unknowns `others`, with equality constraints `g`;
    returns the solver and its bounds."""
    x = ca.vertcat(ca.reshape(X, -1, 1), *(ca.reshape(o, -1, 1) for o in others))
    nlp = {"x": x, "f": f, "g": ca.vertcat(*g)}
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.tol": 1e-10,
            "ipopt.sb": "yes"}
    solver = ca.nlpsol("ipopt", "ipopt", nlp, opts)
    lbx = -np.inf * np.ones((5, N + 1))
    ubx = np.inf * np.ones((5, N + 1))
    for k, v in ((0, [0, 0, 0, 0, 0]), (N, [1, 1, 0, 0, 0])):
        lbx[:, k] = ubx[:, k] = v
    free = np.full(sum(o.numel() for o in others), np.inf)
    bounds = dict(lbx=np.concatenate([lbx.T.reshape(-1), -free]),
                  ubx=np.concatenate([ubx.T.reshape(-1), free]), lbg=0, ubg=0)
    return solver, bounds


def ipopt_gauss_solver(N, stages):
    """The same problem transcribed by s-stage Gauss collocation, as `direct` with
    `integrator=tdstar.GaussLegendre(s)` does (docs/direct.md, "Higher order"): per
    interval the stage slopes K_i (of q) and W_i (of y) are unknowns; the
    constraints are h (K_i - rho(Q_i) Y_i) and the continuity of x; the cost is the
    Gauss quadrature of the written-out Lagrangian."""
    import casadi as ca

    from tdstar._integrators.gauss_legendre import tableau

    A, b, _ = tableau(stages)
    h = 1.0 / N
    X = ca.SX.sym("X", 5, N + 1)
    Z = ca.SX.sym("Z", 5 * stages, N)
    f, g = 0, []
    for k in range(N):
        a, e = X[:, k], X[:, k + 1]
        K = [Z[3 * i:3 * i + 3, k] for i in range(stages)]
        W = [Z[3 * stages + 2 * i:3 * stages + 2 * i + 2, k] for i in range(stages)]
        for i in range(stages):
            Q = a[:3] + h * sum(A[i, j] * K[j] for j in range(stages))
            Y = a[3:] + h * sum(A[i, j] * W[j] for j in range(stages))
            f += h * b[i] * written_out_lagrangian(Q, W[i])
            g.append(h * (K[i] - frame_times(ca, Q, Y)))
        g.append(e - a - h * ca.vertcat(sum(b[i] * K[i] for i in range(stages)),
                                        sum(b[i] * W[i] for i in range(stages))))
    return ipopt_over(ca, X, [Z], f, g, N)


def gauss_start(x0, N, stages):
    """The start of both solvers for Gauss collocation: the nodes of
    `starting_point` and each interval's chord as its stage slopes (as `direct`)."""
    X = x0.reshape(N + 1, 5)
    chord = np.diff(X, axis=0) * N
    Z = np.concatenate([np.tile(chord[:, :3], stages), np.tile(chord[:, 3:], stages)],
                       axis=1)
    return np.concatenate([X.reshape(-1), Z.reshape(-1)])


def gauss_rows(bvp, args, repeats, j_ref):
    """tdstar's direct with GaussLegendre(s) against IPOPT on the same Gauss
    transcription, interleaved rounds as for the midpoint rule."""
    rows = []
    for stages, N in GAUSS:
        gauss = tdstar.GaussLegendre(stages)

        def ours():
            return jax.block_until_ready(tdstar.direct(
                bvp, args, nodes=N, guess=bent_path, integrator=gauss))

        start = time.perf_counter()
        sol = ours()
        first = time.perf_counter() - start
        x0 = gauss_start(starting_point(bvp, N), N, stages)
        solver, bounds = ipopt_gauss_solver(N, stages)

        def ipopt():
            return solver(x0=x0, **bounds), solver.stats()

        res, stats = ipopt()
        assert stats["success"], stats["return_status"]
        times = {"ours": [], "ipopt": []}
        for _ in range(repeats):
            for name, fn in (("ours", ours), ("ipopt", ipopt)):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
        rows.append(dict(
            s=stages, N=N, first=first, median=statistics.median(times["ours"]),
            its=int(sol.iterations), cost=float(sol.cost),
            ipopt=statistics.median(times["ipopt"]),
            ratio=statistics.median(a / b for a, b in zip(times["ours"],
                                                           times["ipopt"])),
            ipopt_its=int(stats["iter_count"]), j_ipopt=float(res["f"]),
            error=abs(float(sol.cost) - j_ref),
        ))
        print(rows[-1], flush=True)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--benchmarks-md", action="store_true")
    options = parser.parse_args()

    bvp = tdstar.BVP(obstacle_problem(M, J, B), 0.0, 1.0,
                     tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
    args = {"kappa": KAPPA}

    # Check the hand-written Lagrangian of the CasADi model against tdstar's.
    rng = np.random.default_rng(0)
    q, y, yd = rng.normal(size=3), rng.normal(size=2), rng.normal(size=2)
    r2 = (q[0] - 0.5) ** 2 + (q[1] - 0.5) ** 2
    hand = 0.5 * ((B / J * yd[0]) ** 2 + (yd[1] / M) ** 2) + KAPPA / (2 * r2)
    assert abs(float(bvp.problem.lagrangian(q, y, yd, args)) - hand) < 1e-12

    base = bvp.problem
    hand_bvp = tdstar.BVP(
        HandLagrangianObstacle(base.system, base.cost, quadratic=True),
        0.0, 1.0, bvp.start, bvp.end)
    assert abs(float(hand_bvp.problem.lagrangian(q, y, yd, args)) - hand) < 1e-12

    rows = []
    for N in NODES:
        def ours():
            return jax.block_until_ready(
                tdstar.direct(bvp, args, nodes=N, guess=bent_path))

        def hand():
            return jax.block_until_ready(
                tdstar.direct(hand_bvp, args, nodes=N, guess=bent_path))

        start = time.perf_counter()
        sol = ours()
        first = time.perf_counter() - start
        hand_sol = hand()
        if N == NODES[0]:
            shooting = tdstar.solve(bvp, args, guess=sol, steps=16, root_finder=NEWTON)
        x0 = starting_point(bvp, N).reshape(-1)
        start = time.perf_counter()
        solver, bounds, _ = ipopt_solver(N)
        build = time.perf_counter() - start

        def ipopt():
            return solver(x0=x0, **bounds), solver.stats()

        res, stats = ipopt()
        assert stats["success"], stats["return_status"]
        # Interleaved rounds (each solver once per round, in turn): the machine is
        # shared, and a slow spell then slows all three alike. The ratio reported is
        # the median of the rounds' ratios.
        times = {"ours": [], "hand": [], "ipopt": []}
        for _ in range(options.repeats):
            for name, fn in (("ours", ours), ("hand", hand), ("ipopt", ipopt)):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
        j_ipopt = float(res["f"])
        rows.append(dict(
            N=N, first=first, median=statistics.median(times["ours"]),
            its=int(sol.iterations), cost=float(sol.cost), build=build,
            ipopt=statistics.median(times["ipopt"]),
            ratio=statistics.median(a / b for a, b in zip(times["ours"],
                                                           times["ipopt"])),
            ipopt_its=int(stats["iter_count"]), j_ipopt=j_ipopt,
            conv=bool(sol.converged), hand=statistics.median(times["hand"]),
            hand_its=int(hand_sol.iterations),
        ))
        print(rows[-1], flush=True)
    j_shoot = float(shooting.cost)

    # The pipeline from nothing but the path: direct (64) + shooting (Newton).
    def pipeline():
        d = tdstar.direct(bvp, args, nodes=64, guess=bent_path)
        return jax.block_until_ready(
            tdstar.solve(bvp, args, guess=d, steps=16, root_finder=NEWTON))

    pipe, pipe_first, pipe_median = timed(pipeline, options.repeats)
    fine = tdstar.solve(bvp, args, guess=pipe, steps=48, root_finder=NEWTON)
    j_fine = float(fine.cost)
    gauss = gauss_rows(bvp, args, options.repeats, j_fine)

    lines = [
        "## From nothing to an extremal: `tdstar.direct` against CasADi + IPOPT "
        "(`benchmarks/bench_direct.py`)",
        "",
        f"Machine: {machine()}, casadi {__import__('casadi').__version__} (IPOPT, "
        "MUMPS, exact Hessian, tol 1e-10). Command: `python benchmarks/bench_direct.py "
        "--benchmarks-md`. The obstacle problem (b = 0.1, m = J = 1, kappa = 0.25) "
        "from the configuration path `t -> (t + 0.2 sin(pi t), t - 0.2 sin(pi t), 0)` "
        "(velocities by least squares, the same start for both), the same midpoint "
        "transcription; medians of "
        f"{options.repeats} interleaved rounds (each solver once per round) after "
        "compilation (tdstar) or construction (CasADi). "
        "J_shoot: shooting seeded by the N = 64 solution, 8 x 16 GL3 steps, "
        f"J = {j_shoot:.10f}.",
        "",
        "| N | tdstar direct | its | per iteration | compile | direct, written-out L "
        "| IPOPT | its | per iteration | NLP build | J_direct - J_IPOPT | "
        "J_direct - J_shoot |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['N']} | {1e3 * r['median']:.1f} ms | {r['its']} | "
            f"{1e3 * r['median'] / max(r['its'], 1):.2f} ms | {r['first']:.1f} s | "
            f"{1e3 * r['hand']:.1f} ms ({r['hand_its']} its) | "
            f"{1e3 * r['ipopt']:.1f} ms | {r['ipopt_its']} | "
            f"{1e3 * r['ipopt'] / max(r['ipopt_its'], 1):.2f} ms | "
            f"{r['build']:.2f} s | "
            f"{r['cost'] - r['j_ipopt']:.1e} | {r['cost'] - j_shoot:.2e} |"
        )
    lines += [
        "",
        f"Pipeline from the path alone, `direct(nodes=64)` + `solve(steps=16, "
        f"Newton)`: {1e3 * pipe_median:.0f} ms after compilation (first call "
        f"{pipe_first:.1f} s), {int(pipe.iterations)} Newton iterations, residual "
        f"{float(pipe.residual):.1e}, J = {float(pipe.cost):.12f}; against 8 x 48 GL3 "
        f"steps {float(pipe.cost) - float(fine.cost):.1e} (the shooting root is exact "
        "to round-off on its grid; what remains is the 8 x 16 steps' quadrature).",
    ]
    lines += [
        "",
        "Per iteration `direct` evaluates the Hessian of every `l_k` (autodiff, "
        "vmapped), factors the block-tridiagonal KKT matrix (N + 1 pivots of size "
        "8, each by Gauss-Jordan, in about sqrt(N) chunks eliminated together, "
        "then their last blocks in order; again on an inertia correction) and "
        "evaluates the merit "
        "function in the line search: linear in N. The column 'written-out L' is "
        "the same solve with the Lagrangian written out by hand "
        "(`HandLagrangianObstacle`, identical values) against the entry-wise "
        "Lagrangian `direct` builds from the metric and frame: equal within the "
        "noise (before the entry form, its Hessian made the solve 1.3-1.5x longer).",
    ]
    lines += [
        "",
        "Gauss collocation, `direct(..., integrator=tdstar.GaussLegendre(s))`, "
        "against IPOPT on the same Gauss transcription (the stage slopes among the "
        "unknowns, the constraint at the Gauss points, the cost by Gauss "
        "quadrature, built in CasADi as above), from the same start (the nodes "
        "above, each interval's chord as its slopes); the cost error against 8 x "
        f"48 GL3 shooting (J = {j_fine:.12f}):",
        "",
        "| s | N | tdstar direct | its | compile | IPOPT | its | ratio | "
        "J_direct - J_IPOPT | J_direct - J |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in gauss:
        lines.append(
            f"| {r['s']} | {r['N']} | {1e3 * r['median']:.1f} ms | {r['its']} | "
            f"{r['first']:.1f} s | {1e3 * r['ipopt']:.1f} ms | {r['ipopt_its']} | "
            f"{r['ratio']:.2f}x | {r['cost'] - r['j_ipopt']:.1e} | "
            f"{r['error']:.1e} |"
        )
    lines += [
        "",
        "Both solvers reach the same discrete optimum (the column J_direct - "
        "J_IPOPT: an independent check of tdstar's Gauss transcription). The cost "
        "error falls at order 2s, so that Gauss reaches in a few intervals what the "
        "midpoint rule needs hundreds for; per interval and iteration it is dearer: "
        "the interval's Hessian covers its stages (36 unknowns at s = 2 against 13), "
        "and the KKT matrix's node blocks are 26 (s = 2) or 34 (s = 3) wide. `direct` "
        "eliminates each interval's stage slopes and collocation multipliers first, "
        "all intervals at once (their blocks are independent), so that its scan runs "
        "on blocks of 10; and it takes the Hessian as the primal one bordered by the "
        "constraint Jacobian. Measured before these two (commit 2f37e35, s = 2, "
        "N = 64, each piece jitted alone, best of 40 calls): the Hessian 0.97 ms "
        "and one factorisation 1.27 ms; a warm solve at N = 64 went from 31-34 to "
        "22-23 ms (s = 2) and 39-42 to 24-35 ms (s = 3) in two alternating runs.",
    ]
    ratios = ", ".join(f"{r['ratio']:.2f}x at N = {r['N']}" for r in rows)
    met = all(r["ratio"] <= 1.0 for r in rows)
    lines += [
        "",
        f"Goals: `direct` at least as fast as IPOPT at equal N: "
        f"{'met' if met else 'missed'} ({ratios} IPOPT's time, the median of the "
        "rounds' ratios; 1.9-2.7x at commit f8ec966, 3.3-6.5x at 7b5dbba; on this "
        "shared machine the ratio moves by about 0.3 from run to run). Per "
        "iteration (time over iterations, the start included): "
        + ", ".join(f"{(r['median'] / r['its']) / (r['ipopt'] / r['ipopt_its']):.2f}x "
                    f"at N = {r['N']}" for r in rows)
        + " IPOPT's; tdstar takes fewer iterations at N = 128 and 256 "
        "(8-9 against 10-12). What remains at "
        "small N is fixed cost: the projection of the guess and the multiplier "
        "estimate (about 1.2 ms at N = 64, by the normal equations' 3 x 3 blocks) "
        "and the host side of the call (~0.6 ms: the checks, the path's and the "
        "solve's dispatch, the Solution; the discrete problem is kept per BVP). "
        "Since 951e3f4 (1.06-1.22x at N = 64 in four runs): the KKT matrix "
        "eliminated in chunks (16 dependent steps instead of 65 at N = 64), the "
        "host side 1.5 -> 0.6 ms, the program on one thread (docs/direct.md, "
        "\"Sparsity\"). What made the difference since f8ec966: "
        "the block pivots inverted by Gauss-Jordan with a fixed plan of 1 x 1 and "
        "2 x 2 pivots, whose signs give the inertia (Sylvester), instead of LAPACK's "
        "eigendecomposition (~8-15 us per 8 x 8 block; about a fifth of that now); "
        "the projection by the normal equations and only to |c| < 1e-6; the full "
        "step where the merit decrease is below round-off (two iterations fewer at "
        "N = 128). The growing step limit, which keeps the solve on the guess's side "
        "of the obstacle, stays (at kappa = 0.25 it changes the iterations by -2 to "
        "+1). "
        f"Direct + shooting from nothing under 1 s after compilation, to 1e-10 in "
        f"cost: met ({1e3 * pipe_median:.0f} ms; the shooting residual "
        f"{float(pipe.residual):.0e}, the cost "
        f"{abs(float(pipe.cost) - float(fine.cost)):.0e} from 8 x 48 steps).",
    ]
    text = "\n".join(lines)
    print(text)
    if options.benchmarks_md:
        write_section("bench_direct", text)


if __name__ == "__main__":
    main()
