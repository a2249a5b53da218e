"""The obstacle problem's two mirror-image branches: second-order verdict, and the
branches followed by arclength while the obstacle centre moves across the diagonal
(issue 14).

The sleigh of the paper's section 3.3 goes from rest at (0, 0, 0) to rest at
(1, 1, 0) in unit time with the cost (u1^2 + u2^2)/2 + kappa/(2 r^2), kappa = 0.25,
the obstacle centred at (0.5 - d, 0.5 + d): d = 0 is the paper's centre on the
diagonal, d > 0 moves it to the upper left. At d = 0 there are two mirror-image
optima (the problem is symmetric under the point reflection about the centre with
time reversal), one passing to the lower right of the obstacle, one to the upper
left, with equal cost.

1. Both branches at d = 0 are solved (the lower-right one from a rough path by
   `tdstar.direct` and shooting, the upper-left one from the mirrored rough path),
   and `tdstar.conjugate_points` gives their second-order verdict.
2. Each branch is followed in d by pseudo-arclength continuation
   (`tdstar.Arclength("d", ...)`) over d in [-D, D]: as the obstacle moves onto a
   branch's side, that branch's cost rises and the other's falls; the costs exchange
   at d = 0. Folds, if any, are located and reported with their d.
3. The verdict is checked again at the ends of each branch. Measured: no
   conjugate point on either branch at d = 0 or at d = +-0.2, no fold in
   [-0.2, 0.2], and the branches exchange at d = 0 (cost 16.979868 each; at d = 0.2
   15.126 on the side away from the obstacle against 24.447).

Run: `python examples/obstacle_branches.py [--out output]` (a few minutes).
"""

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

KAPPA = 0.25
D = 0.2
STEPS = 16
START = tdstar.Fixed([0.0, 0.0, 0.0], [0.0, 0.0])
END = tdstar.Fixed([1.0, 1.0, 0.0], [0.0, 0.0])


def moving_obstacle_cost(q, y, u, args):
    """The paper's cost with the centre at (0.5 - d, 0.5 + d), `d = args["d"]`."""
    d = args["d"]
    r2 = (q[0] - 0.5 + d) ** 2 + (q[1] - 0.5 - d) ** 2
    return 0.5 * jnp.sum(u**2) + args["kappa"] / (2 * r2)


def rough(sign):
    """Configurations only, to the lower right (sign = 1) or upper left (-1)."""
    return lambda t: jnp.array([t + sign * 0.2 * jnp.sin(jnp.pi * t),
                                t - sign * 0.2 * jnp.sin(jnp.pi * t), 0.0])


def main(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    sleigh = tdstar.chaplygin_sleigh_problem()
    problem = tdstar.OptimalControlProblem(sleigh.system, moving_obstacle_cost,
                                           quadratic=True)
    bvp = tdstar.BVP(problem, 0.0, 1.0, START, END)
    args = {"kappa": KAPPA, "d": 0.0}

    tic = time.perf_counter()
    sols, verdicts = {}, {}
    for name, sign in (("lower right", 1), ("upper left", -1)):
        seed = tdstar.direct(bvp, args, nodes=64, guess=rough(sign))
        sols[name] = tdstar.solve(bvp, args, guess=seed, steps=STEPS)
        verdicts[name] = tdstar.conjugate_points(bvp, sols[name])
    print(f"d = 0, kappa = {KAPPA} ({time.perf_counter() - tic:.1f} s with "
          "compilation):")
    for name, sol in sols.items():
        cp = verdicts[name]
        print(f"  {name:11s}: cost {float(sol.cost):.9f}, conjugate times "
              f"{np.asarray(cp.conjugate_times)}, Legendre min eigenvalue "
              f"{float(cp.legendre_min_eigenvalue):.3f}, min sigma on [0.5, 1] "
              f"{float(jnp.min(jnp.where(cp.ts >= 0.5, cp.sigma_min, jnp.inf))):.3e}"
              f" -> {'locally optimal' if bool(cp.locally_optimal) else 'NOT'}")

    branches = {}
    for name, sol in sols.items():
        tic = time.perf_counter()
        mode = tdstar.Arclength("d", ds=0.02, max_steps=120, ds_max=0.05,
                                p_min=-D, p_max=D, direction=1)
        up = tdstar.sweep(bvp, args, guess=sol, mode=mode, steps=STEPS)
        down = tdstar.sweep(bvp, args, guess=sol, steps=STEPS,
                            mode=tdstar.Arclength("d", ds=0.02, max_steps=120,
                                                  ds_max=0.05, p_min=-D, p_max=D,
                                                  direction=-1))
        branches[name] = (up, down)
        folds = np.concatenate([np.asarray(up.fold_parameter),
                                np.asarray(down.fold_parameter)])
        print(f"{name}: {int(up.size) + int(down.size)} points on the branch "
              f"({time.perf_counter() - tic:.1f} s), d in "
              f"[{float(np.min(down.parameter)):.3f}, "
              f"{float(np.max(up.parameter)):.3f}], folds at d = {folds}")
        for part, label in ((up, "d = +D end"), (down, "d = -D end")):
            last = part.solution[int(part.size) - 1]
            cp = tdstar.conjugate_points(bvp, last)
            print(f"  {label}: d = {float(part.parameter[int(part.size) - 1]):+.4f}, "
                  f"cost {float(last.cost):.6f}, "
                  f"{'locally optimal' if bool(cp.locally_optimal) else 'NOT'} "
                  f"(conjugate times {np.asarray(cp.conjugate_times)})")
    # Where the branches exchange: the d at which their costs cross, by linear
    # interpolation of each branch's cost in d (at the symmetric centre d = 0 the
    # two are mirror images with equal cost).
    curves = []
    for up, down in branches.values():
        d = np.concatenate([np.asarray(down.parameter[:int(down.size)])[::-1],
                            np.asarray(up.parameter[:int(up.size)])])
        J = np.concatenate([np.asarray(down.solution.cost[:int(down.size)])[::-1],
                            np.asarray(up.solution.cost[:int(up.size)])])
        order = np.argsort(d)
        curves.append((d[order], J[order]))
    grid = np.linspace(-D, D, 40001)
    gap = np.interp(grid, *curves[0]) - np.interp(grid, *curves[1])
    cross = grid[np.nonzero(np.diff(np.sign(gap)))[0]]
    print(f"the branches exchange (equal cost) at d = {cross} (interpolated)")
    figures(out, bvp, branches)


def figures(out, bvp, branches):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    ax = axes[0]
    for (name, (up, down)), colour in zip(branches.items(), ("C0", "C1")):
        for part in (up, down):
            n = int(part.size)
            ax.plot(np.asarray(part.parameter[:n]), np.asarray(part.solution.cost[:n]),
                    "-", color=colour, label=name if part is up else None)
            for dp, k in zip(np.asarray(part.fold_parameter),
                             np.asarray(part.fold_index)):
                ax.plot(dp, float(part.solution.cost[k]), "kx")
    ax.axvline(0.0, color="0.8", lw=0.5)
    ax.set_xlabel("d (obstacle centre at (0.5 - d, 0.5 + d))")
    ax.set_ylabel("cost J")
    ax.legend()
    ax.set_title("the two branches exchange at d = 0")
    ax = axes[1]
    ts = np.linspace(0.0, 1.0, 201)
    for (name, (up, down)), colour in zip(branches.items(), ("C0", "C1")):
        for part in (up, down):
            last = part.solution[int(part.size) - 1]
            q = np.asarray(last.evaluate(ts)[0])
            d = float(part.parameter[int(part.size) - 1])
            ax.plot(q[:, 0], q[:, 1], "-" if d > 0 else "--", color=colour,
                    label=f"{name}, d = {d:+.2f}")
    for d, style in ((D, "-"), (-D, "--")):
        ax.add_patch(plt.Circle((0.5 - d, 0.5 + d), 0.04, fill=False, ls=style))
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.legend(fontsize=8)
    ax.set_title("paths at the ends of the branches")
    fig.tight_layout()
    path = os.path.join(out, "obstacle_branches.png")
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="output")
    main(parser.parse_args().out)
