"""The paper's obstacle experiment (section 3.3, figures 4-7), reproduced with tdstar.

The Chaplygin sleigh (m = J = 1, b = 0.1) goes from rest at (x, y, theta) = (0, 0, 0)
to rest at (1, 1, 0) in unit time, minimising (1/2) int (u1^2 + u2^2 + V) dt with the
navigation function V = kappa / r^2 of an obstacle at (0.5, 0.5), for
kappa in {0, 0.01, 0.1, 0.25, 0.5}.

The paper does not print its m, J, b; with b = 0.1 (and m = J = 1) its two printed
costs, J = 17.0242 at kappa = 0.25 and J = 18.4634 at kappa = 0.5, are reproduced to
about 0.3% (the table below prints the relative difference).

Branches. By symmetry the kappa = 0 optimum passes through the obstacle centre, and for
kappa > 0 there are two mirror-image optima, one on each side of it. This script breaks
the symmetry on purpose: it starts kappa = 0.5 from a path bent to the lower right of
the obstacle (the sleigh drives along x first, then turns up), then follows that branch
by continuation down to kappa = 0.01, each solve warm-started from the previous one.
kappa = 0 has no obstacle and is solved from the same bent path. Halving steps
(0.5, 0.25, 0.1, 0.05, 0.025, 0.01) keep the warm starts on the branch.

Run: `python examples/chaplygin_obstacle.py [--out output] [--json]`.
"""

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

KAPPAS = [0.0, 0.01, 0.1, 0.25, 0.5]
# The symplectic GL3, named: the table in the README was computed with it (8 x 16
# GL3 steps), and stays digit for digit.
# 8 GL3 steps per segment leave the cost at kappa = 0.01, where the path passes
# 0.037 from the obstacle centre, 1e-5 off (14.831821 against 14.831830 on 8 x 48
# steps): 16 make every printed digit right (8 x 16 and 8 x 48 steps differ by
# < 1e-8 at every kappa here).
INTEGRATOR = tdstar.GaussLegendre(3)
STEPS = 16
PAPER_COSTS = {0.25: 17.0242, 0.5: 18.4634}  # section 3.3
M, J, B = 1.0, 1.0, 0.1
CENTRE = (0.5, 0.5)


def obstacle_problem():
    hamiltonian = tdstar.chaplygin_obstacle(m=M, J=J, b=B, x_C=CENTRE[0], y_C=CENTRE[1])
    start = tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0])
    end = tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0])
    return tdstar.BVP(hamiltonian, 0.0, 1.0, start, end)


def lower_right_path(t, offset=0.3):
    """A guess below and to the right of the obstacle, with consistent kinematics.

    Position (t + d, t - d), d = offset sin(pi t); heading along the velocity;
    y1 = J theta', y2 = m |velocity| (a guess at rest, y = 0, makes the linearised
    nonholonomic system uncontrollable and the shooting Jacobian singular).
    """

    def position(t):
        d = offset * jnp.sin(jnp.pi * t)
        return jnp.array([t + d, t - d])

    def heading(t):
        v = jax.jacfwd(position)(t)
        return jnp.arctan2(v[1], v[0])

    p, v = position(t), jax.jacfwd(position)(t)
    q = jnp.array([p[0], p[1], heading(t)])
    y = jnp.array([J * jax.grad(heading)(t), M * jnp.linalg.norm(v)])
    return q, y


# A trust-region root finder for the cold start: plain Newton from the bent path
# overshoots into the obstacle's singularity; Dogleg converges from it (measured: 21
# iterations). Warm starts along the branch use plain Newton, which stays local.
COLD_ROOT_FINDER = optx.Dogleg(rtol=1e-10, atol=1e-10)
# The continuation path from kappa = 0.5 down: halving steps keep each warm start on
# the branch (a direct step 0.1 -> 0.01 was seen to jump to the mirror branch).
CONTINUATION = [0.5, 0.25, 0.1, 0.05, 0.025, 0.01]


def solve_all(bvp):
    """Solve for every kappa; returns {kappa: Solution} and the compile+solve times."""
    solutions, seconds = {}, {}
    previous = None
    for kappa in CONTINUATION + [0.0]:
        start = time.perf_counter()
        if kappa == 0.0 or previous is None:
            sol = tdstar.solve(bvp, {"kappa": kappa}, guess=lower_right_path,
                               root_finder=COLD_ROOT_FINDER, integrator=INTEGRATOR,
                               steps=STEPS, throw=False)
        else:
            sol = tdstar.solve(bvp, {"kappa": kappa}, guess=previous,
                               integrator=INTEGRATOR, steps=STEPS, throw=False)
        jax.block_until_ready(sol.cost)
        seconds[kappa] = time.perf_counter() - start
        solutions[kappa] = sol
        if kappa > 0 and bool(sol.converged):
            previous = sol
    return solutions, seconds


def profiles(sol, ts):
    q, y, pq, py = sol.evaluate(ts)
    z = jnp.concatenate([q, y, pq, py], axis=1)
    u = jax.vmap(lambda z: sol.hamiltonian.optimal_controls(z, sol.args))(z)
    return np.asarray(q), np.asarray(y), np.asarray(u)


def table_rows(solutions, ts):
    rows = []
    for kappa in KAPPAS:
        sol = solutions[kappa]
        q, _, _ = profiles(sol, ts)
        distance = np.hypot(q[:, 0] - CENTRE[0], q[:, 1] - CENTRE[1])
        row = {
            "kappa": kappa,
            "cost": float(sol.cost),
            "min_distance": float(distance.min()),
            "converged": bool(sol.converged),
            "iterations": int(sol.iterations),
            "residual": float(sol.residual),
        }
        if kappa in PAPER_COSTS:
            row["paper_cost"] = PAPER_COSTS[kappa]
            row["relative_difference"] = (row["cost"] - PAPER_COSTS[kappa]) / (
                PAPER_COSTS[kappa]
            )
        rows.append(row)
    return rows


def print_table(rows):
    print("Chaplygin sleigh with obstacle "
          "(m = J = 1, b = 0.1, T = 1, centre (0.5, 0.5))")
    print("branch: passes below/right of the obstacle for kappa > 0\n")
    header = (f"{'kappa':>6} {'cost J':>12} {'min dist':>9} {'conv':>5} {'iter':>5} "
              f"{'residual':>9}   paper J (rel. diff)")
    print(header)
    print("-" * len(header))
    for r in rows:
        paper = ""
        if "paper_cost" in r:
            paper = f"{r['paper_cost']:.4f} ({100 * r['relative_difference']:+.2f}%)"
        print(f"{r['kappa']:>6.2f} {r['cost']:>12.6f} {r['min_distance']:>9.4f} "
              f"{str(r['converged']):>5} {r['iterations']:>5d} {r['residual']:>9.1e}   "
              f"{paper}")


def write_figures(solutions, ts, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    data = {k: profiles(solutions[k], ts) for k in KAPPAS}
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(KAPPAS)))
    label = lambda k: f"$\\kappa = {k:g}$"  # noqa: E731
    paths = []

    # Figure 4: the extremals in the plane, with the obstacle.
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    for k, c in zip(KAPPAS, colours):
        q = data[k][0]
        ax.plot(q[:, 0], q[:, 1], color=c, label=label(k))
    for radius in (0.05, 0.1, 0.2):
        ax.add_patch(plt.Circle(CENTRE, radius, color="tab:red", alpha=0.12, lw=0))
    ax.plot(*CENTRE, "x", color="tab:red", label="obstacle centre")
    ax.plot([0, 1], [0, 1], "ko", ms=4)
    ax.set_xlabel("$x$")
    ax.set_ylabel("$y$")
    ax.set_aspect("equal")
    ax.set_title("Fig. 4: extremals of the boundary-value problem")
    ax.legend(fontsize=8, loc="lower right")
    paths.append(_save(fig, out, "fig4_paths.png"))

    # Figure 5: theta(t).
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, c in zip(KAPPAS, colours):
        ax.plot(ts, data[k][0][:, 2], color=c, label=label(k))
    ax.set_xlabel("$t$")
    ax.set_ylabel(r"$\theta$")
    ax.set_title(r"Fig. 5: $\theta(t)$")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out, "fig5_theta.png"))

    # Figure 6: y1 and y2; figure 7: u1 and u2.
    for name, index, symbols, title in (
        ("fig6_velocities.png", 1, ("y_1", "y_2"), "Fig. 6: velocities"),
        ("fig7_controls.png", 2, ("u_1", "u_2"), "Fig. 7: controls"),
    ):
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for a, (ax, sym) in enumerate(zip(axes, symbols)):
            for k, c in zip(KAPPAS, colours):
                ax.plot(ts, data[k][index][:, a], color=c, label=label(k))
            ax.set_xlabel("$t$")
            ax.set_ylabel(f"${sym}$")
        axes[0].legend(fontsize=8)
        fig.suptitle(title)
        paths.append(_save(fig, out, name))
    return paths


def _save(fig, out, name):
    path = os.path.join(out, name)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="output", help="folder for the figures")
    parser.add_argument("--json", action="store_true", help="print JSON, not a table")
    parser.add_argument("--no-figures", action="store_true")
    options = parser.parse_args(argv)

    bvp = obstacle_problem()
    solutions, seconds = solve_all(bvp)
    ts = jnp.linspace(0.0, 1.0, 401)
    rows = table_rows(solutions, ts)
    figures = [] if options.no_figures else write_figures(solutions, ts, options.out)
    if options.json:
        json.dump({"rows": rows, "figures": figures}, sys.stdout, indent=2)
        print()
    else:
        print_table(rows)
        print("\nseconds per solve (the first two compile: Dogleg, then Newton): "
              + ", ".join(f"{k:g}: {v:.3f}" for k, v in seconds.items()))
        for f in figures:
            print("wrote", f)
    return 0 if all(r["converged"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
