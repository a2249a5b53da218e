"""Higher order for the direct solver: s-stage Gauss collocation on D.

`tdstar.direct(..., integrator=tdstar.GaussLegendre(s))` imposes the constraint
`qdot = rho(q) y` at the s Gauss points of each interval, with the stage slopes of q
and y as unknowns and the cost by Gauss quadrature; `s = 1` is the paper's midpoint
rule (section 6). Its optimality conditions are GaussLegendre(s) on Hamilton's
equations (docs/direct.md, "Higher order"), so the cost converges at order 2s. On the
obstacle problem (kappa = 0.25, from the bent configuration path) this example
measures, for s = 1, 2, 3: the cost error against the number of intervals, and
against the time of a warm direct solve (median of 9 calls after compilation, on
this machine). Reference: shooting with 8 segments x 32 GaussLegendre(3) steps
seeded by a GaussLegendre(3) direct solution. It also checks, on 16 intervals for
each s, that shooting with GaussLegendre(s), one step per interval, reproduces the
direct extremal. (On 4 intervals shooting's stage Newton iteration does not converge
from its extrapolated start near the obstacle, while direct, which has the stages
among its unknowns, does.)

Run: `python examples/direct_gauss.py` (about 4 minutes, most of it compiling one
program per (s, N); writes docs/figures/direct_gauss.png).
"""

import pathlib
import sys
import time

import jax
import numpy as np
import optimistix as optx

import tdstar


sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from direct_convergence import bent_path, obstacle_problem  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

NODES = {1: (16, 32, 64, 128, 256), 2: (4, 8, 16, 32, 64, 128), 3: (4, 8, 16, 32, 64)}
ARGS = {"kappa": 0.25}
OUT = pathlib.Path(__file__).resolve().parents[1] / "docs" / "figures" / (
    "direct_gauss.png")


def warm_time(f, calls=9):
    f()
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main():
    bvp = tdstar.BVP(obstacle_problem(), 0.0, 1.0,
                     tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
    newton = optx.Newton(rtol=1e-10, atol=1e-10)
    seed = tdstar.direct(bvp, ARGS, nodes=32, guess=bent_path,
                         integrator=tdstar.GaussLegendre(3))
    reference = tdstar.solve(bvp, ARGS, guess=seed, segments=8, steps=32,
                             root_finder=newton)
    J = float(reference.cost)
    print(f"reference cost {J:.12f} (8 x 32 GL3 shooting)")
    results = {}
    for s, nodes in NODES.items():
        gauss = tdstar.GaussLegendre(s)
        rows = []
        for N in nodes:
            def solve(N=N):
                return tdstar.direct(bvp, ARGS, nodes=N, guess=bent_path,
                                     integrator=gauss)
            t = time.perf_counter()
            sol = solve()
            first = time.perf_counter() - t
            warm = warm_time(solve)
            err = abs(float(sol.cost) - J)
            rows.append((N, err, warm))
            print(f"s {s}  N {N:4}  cost {float(sol.cost):.12f}  |dJ| {err:.2e}  "
                  f"iterations {int(sol.iterations):2}  first call {first:5.1f} s  "
                  f"warm {1e3 * warm:6.2f} ms", flush=True)
            if N == 16:
                shot = tdstar.solve(bvp, ARGS, guess=sol, segments=N, steps=1,
                                    integrator=gauss, root_finder=newton)
                print(f"      GaussLegendre({s}) shooting, {N} x 1 steps: |dJ| "
                      f"{abs(float(shot.cost) - float(sol.cost)):.1e}, max |dz| at "
                      f"the nodes {float(np.max(np.abs(shot.zs - sol.zs))):.1e}")
        results[s] = np.array(rows)
    for s, r in results.items():
        # The coarse grids are not yet asymptotic (h = 1/4 against the obstacle's
        # radius of influence): the order is fitted on the three finest.
        order = np.polyfit(np.log(1 / r[-3:, 0]), np.log(r[-3:, 1]), 1)[0]
        pairs = np.log2(r[:-1, 1] / r[1:, 1])
        print(f"s {s}: order {order:.2f} on the three finest grids (expected "
              f"{2 * s}); between successive grids {np.round(pairs, 2)}")

    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for s, r in results.items():
        label = "midpoint (paper, s = 1)" if s == 1 else f"Gauss, s = {s}"
        line, = left.loglog(1 / r[:, 0], r[:, 1], "o-", label=label)
        h = 1 / r[:, 0]
        left.loglog(h, r[-1, 1] * (h / h[-1]) ** (2 * s), "--", lw=0.8,
                    color=line.get_color(), label=f"h^{2 * s}")
        right.loglog(1e3 * r[:, 2], r[:, 1], "o-", color=line.get_color(),
                     label=label)
        for N, err, warm in r:
            right.annotate(f"{int(N)}", (1e3 * warm, err), fontsize=7,
                           textcoords="offset points", xytext=(3, 3))
    left.set(xlabel="h = 1/N", ylabel="|J_direct - J|",
             title="cost error against the step")
    right.set(xlabel="warm direct solve [ms]", ylabel="|J_direct - J|",
              title="cost error against time (labels: N)")
    right.set_xticks([3, 5, 10, 20, 50])
    right.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    right.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("tdstar.direct with GaussLegendre(s): obstacle problem, "
                 "kappa = 0.25, b = 0.1, m = J = 1")
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print("wrote", OUT)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(OUT.parent),
                        help="folder for the figure (default docs/figures)")
    OUT = pathlib.Path(parser.parse_args().out) / OUT.name
    sys.exit(main())
