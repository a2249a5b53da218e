"""The obstacle problem swept over kappa by continuation (paper, section 3.3).

The paper chooses the obstacle strength kappa by solving for a few values and comparing
costs. Here `tdstar.sweep` follows the lower-right branch (the extremal passing below
and to the right of the obstacle) through 1000 values of kappa from 0.5 down to 0.01 in
one compiled continuation, then `tdstar.sensitivity` gives dJ/dkappa along it by
implicit differentiation of the shooting equations. An independent check is printed
beside it: by the envelope theorem dJ/dkappa is the integral of the running cost's
partial derivative, int_0^1 1 / (2 r^2) dt, along the optimal path.

The problem is the one of `examples/chaplygin_obstacle.py` (m = J = 1, b = 0.1, from
rest at (0, 0, 0) to rest at (1, 1, 0) in unit time, obstacle at (0.5, 0.5)). kappa =
0.5 is solved cold from the bent path with a trust-region method; continuation takes
it from there (its predictor and halved steps keep it on the branch as the path closes
in on the obstacle).

Accuracy: 8 segments x 16 GL3 steps (as examples/chaplygin_obstacle.py), accurate to
~1e-8 in the cost everywhere (benchmarks/RESULTS_sweep.md). `--steps 8` (the
solver's default before it took Tsit5 x 16) is ~20% faster and accurate to ~1e-9
for most of the range but only to ~1e-5 at kappa = 0.01, where the path passes
within 0.037 of the obstacle centre. The two derivatives agree to round-off either
way: the envelope identity holds exactly for the discretised problem.

Run: `python examples/kappa_sweep.py [--points 1000] [--steps 16] [--out output]
[--no-figures]`.
"""

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from chaplygin_obstacle import (  # noqa: E402
    CENTRE,
    COLD_ROOT_FINDER,
    INTEGRATOR,
    lower_right_path,
    obstacle_problem,
    PAPER_COSTS,
)


KAPPA_FIRST, KAPPA_LAST = 0.5, 0.01


def start_solution(bvp):
    """kappa = 0.5, cold from the path bent below/right of the obstacle (Dogleg)."""
    return tdstar.solve(bvp, {"kappa": KAPPA_FIRST}, guess=lower_right_path,
                        root_finder=COLD_ROOT_FINDER, integrator=INTEGRATOR)


def inverse_square(t, z):
    """dL/dkappa = 1 / (2 r^2), the integrand of the envelope theorem's dJ/dkappa."""
    return 0.5 / ((z[0] - CENTRE[0]) ** 2 + (z[1] - CENTRE[1]) ** 2)


def path_measures(bvp, sol):
    """Per point: the envelope integral int 1/(2 r^2) dt and the minimum distance to
    the obstacle centre.

    Each segment is re-integrated from its node: once with the solution's own
    integrator and steps, with the integrand riding along (so the quadrature is the
    one the cost uses), and once on a 16-times finer output grid (one GL3 step per
    output, h = 1/128) for the distance.
    """
    ham = bvp.hamiltonian

    def one(zs, ts, kappa):
        args = {"kappa": kappa}

        def segment(z, a, b):
            _, _, quad = sol.integrator.segment(ham, z, a, b, args, sol.steps,
                                                inverse_square)
            grid = a + (b - a) * jnp.arange(1, 17) / 16
            traj = tdstar.integrate(ham, z, a, grid, args, steps=1, throw=False)
            xy = jnp.concatenate([z[None, :2], traj.zs[:, :2]])
            distance = jnp.min(jnp.hypot(xy[:, 0] - CENTRE[0], xy[:, 1] - CENTRE[1]))
            return quad, distance

        quads, distances = jax.vmap(segment)(zs[:-1], ts[:-1], ts[1:])
        return jnp.sum(quads), jnp.min(distances)

    run = jax.jit(lambda zs, ts, k: jax.lax.map(lambda x: one(*x), (zs, ts, k)))
    envelope, distance = run(sol.zs, sol.ts, sol.args["kappa"])
    return np.asarray(envelope), np.asarray(distance)


def table(kappas, sol, derivative, envelope, distance, rows=11):
    print(f"{'kappa':>7} {'cost J':>11} {'dJ/dkappa':>11} {'envelope':>11} "
          f"{'rel. diff':>9} {'min dist':>8} {'iter':>4} {'conv':>5}")
    print("-" * 74)
    for i in np.unique(np.linspace(0, kappas.size - 1, rows).round().astype(int)):
        rel = abs(derivative[i] - envelope[i]) / abs(envelope[i])
        print(f"{kappas[i]:>7.4f} {float(sol.cost[i]):>11.6f} {derivative[i]:>11.6f} "
              f"{envelope[i]:>11.6f} {rel:>9.1e} {distance[i]:>8.4f} "
              f"{int(sol.iterations[i]):>4d} {str(bool(sol.converged[i])):>5}")


def write_figure(kappas, sol, derivative, envelope, distance, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    fig, axes = plt.subplots(3, 1, figsize=(6.5, 8), sharex=True)
    axes[0].plot(kappas, np.asarray(sol.cost), color="tab:blue", label="tdstar")
    axes[0].plot(list(PAPER_COSTS), list(PAPER_COSTS.values()), "rx", ms=7,
                 label="paper, section 3.3 (parameters not printed)")
    axes[0].set_ylabel("cost $J$")
    axes[0].legend(fontsize=8)
    axes[1].plot(kappas, derivative, color="tab:orange",
                 label="implicit differentiation")
    axes[1].plot(kappas[::25], envelope[::25], "k.", ms=3,
                 label=r"envelope: $\int_0^1 1/(2 r^2)\,dt$")
    axes[1].set_ylabel(r"$dJ/d\kappa$")
    axes[1].legend(fontsize=8)
    axes[2].plot(kappas, distance, color="tab:green")
    axes[2].set_ylabel("min. distance to the\nobstacle centre")
    axes[2].set_xlabel(r"$\kappa$")
    axes[0].set_title(r"Obstacle problem, lower-right branch, swept over $\kappa$")
    fig.tight_layout()
    path = os.path.join(out, "kappa_sweep.png")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=16, help="GL3 steps per segment")
    parser.add_argument("--out", default="output", help="folder for the figure")
    parser.add_argument("--no-figures", action="store_true")
    options = parser.parse_args(argv)

    bvp = obstacle_problem()
    start = start_solution(bvp)
    kappas = np.linspace(KAPPA_FIRST, KAPPA_LAST, options.points)
    args = {"kappa": jnp.asarray(kappas)}

    # The default mode, spelled out: quartic extrapolation along the path, failed
    # steps halved up to 8 times.
    mode = tdstar.Continuation(predictor="quartic", max_halvings=8)
    begin = time.perf_counter()
    sol = tdstar.sweep(bvp, args, guess=start, mode=mode, steps=options.steps,
                       integrator=INTEGRATOR)
    jax.block_until_ready(sol.cost)
    first = time.perf_counter() - begin
    begin = time.perf_counter()
    sol = tdstar.sweep(bvp, args, guess=start, mode=mode, steps=options.steps,
                       integrator=INTEGRATOR)
    jax.block_until_ready(sol.cost)
    again = time.perf_counter() - begin

    begin = time.perf_counter()
    derivative = np.asarray(tdstar.sensitivity(bvp, sol).cost["kappa"])
    t_sensitivity = time.perf_counter() - begin
    envelope, distance = path_measures(bvp, sol)

    converged = np.asarray(sol.converged)
    print(f"Obstacle problem, {options.points} values of kappa from {KAPPA_FIRST} to "
          f"{KAPPA_LAST}, continuation from kappa = {KAPPA_FIRST} (lower-right "
          f"branch), 8 segments x {options.steps} GL3 steps")
    print(f"converged: {int(converged.sum())}/{converged.size}; sweep {first:.1f} s "
          f"with compilation, {again:.2f} s again ({1e3 * again / converged.size:.2f} "
          f"ms per point); dJ/dkappa for all points {t_sensitivity:.1f} s\n")
    table(kappas, sol, derivative, envelope, distance)
    rel = np.abs(derivative - envelope) / np.abs(envelope)
    print(f"\nimplicit dJ/dkappa vs the envelope integral: max relative difference "
          f"{rel[converged].max():.1e}")
    if not options.no_figures:
        print("wrote", write_figure(kappas, sol, derivative, envelope, distance,
                                    options.out))
    return 0 if converged.all() else 1


if __name__ == "__main__":
    sys.exit(main())
