"""The direct solver's order of convergence on the paper's obstacle problem.

`tdstar.direct` solves the midpoint transcription of the paper's section 6 (the
discrete variational problem on D_d^(2)) from a configuration path only; shooting
seeded by it (plain Newton, 8 segments x 16 GL3 steps) gives the extremal. As the
number of intervals doubles, the direct cost and the direct initial costates approach
the shooting ones at order 2 in h. The reference is the shooting solution seeded by
the direct one on 256 intervals. The kappa > 0 optima come in mirror pairs of equal
cost; a direct solution that lands on the other one (its p_theta(0) differs from the
reference's) is drawn as an open marker in the cost panel and left out of the costate
panel. (Seeding shooting from the coarsest grids can fail at kappa = 0.01, where the
path passes 0.037 from the singular centre: the O(h^2) costates then drive a GL3
segment into the singularity.)

Run: `python examples/direct_convergence.py` (writes
docs/figures/direct_convergence.png).
"""

import pathlib
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

NODES = (16, 32, 64, 128)
KAPPAS = (0.01, 0.1, 0.25, 0.5)
OUT = pathlib.Path(__file__).resolve().parents[1] / "docs" / "figures" / (
    "direct_convergence.png")


class SleighBasis(eqx.Module):
    """Paper, section 3.2: X1 = (1/J) d/dtheta, X2 = (cos/m) d/dx + (sin/m) d/dy."""

    m: jax.Array
    J: jax.Array

    def __call__(self, q, args):
        th, zero = q[2], jnp.zeros_like(q[2])
        return jnp.stack([jnp.stack([zero, zero, 1 / self.J + zero]),
                          jnp.stack([jnp.cos(th) / self.m, jnp.sin(th) / self.m,
                                     zero])], axis=1)


def obstacle_cost(q, y, u, args):
    r2 = (q[0] - 0.5) ** 2 + (q[1] - 0.5) ** 2
    return 0.5 * jnp.sum(u**2) + args["kappa"] / (2 * r2)


def obstacle_problem(m=1.0, J=1.0, b=0.1):
    metric = lambda q, args: jnp.diag(jnp.array([m, m, b * J]))  # noqa: E731
    system = tdstar.NonholonomicSystem(metric, SleighBasis(jnp.asarray(m),
                                                           jnp.asarray(J)),
                                       nq=3, ny=2)
    return tdstar.OptimalControlProblem(system, obstacle_cost, quadratic=True)


def bent_path(t):
    d = 0.2 * jnp.sin(jnp.pi * t)
    return jnp.stack([t + d, t - d, 0.0 * t])


def main():
    bvp = tdstar.BVP(obstacle_problem(), 0.0, 1.0,
                     tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
    newton = optx.Newton(rtol=1e-8, atol=1e-8)
    cost_err = np.zeros((len(KAPPAS), len(NODES)))
    p_err = np.zeros_like(cost_err)
    same = np.ones_like(cost_err, bool)
    for i, kappa in enumerate(KAPPAS):
        args = {"kappa": kappa}
        fine = tdstar.direct(bvp, args, nodes=256, guess=bent_path)
        # GL3, named (the default is Tsit5): the text above is GL3's.
        shot = tdstar.solve(bvp, args, guess=fine, steps=16, root_finder=newton,
                            integrator=tdstar.GaussLegendre(3))
        for j, N in enumerate(NODES):
            sol = tdstar.direct(bvp, args, nodes=N, guess=bent_path)
            cost_err[i, j] = abs(float(sol.cost) - float(shot.cost))
            p_err[i, j] = float(jnp.max(jnp.abs(sol.zs[0, 5:] - shot.zs[0, 5:])))
            same[i, j] = abs(float(sol.zs[0, 7] - shot.zs[0, 7])) < 0.5
            print(f"kappa {kappa:4}  N {N:4}  direct {float(sol.cost):.8f}  shooting "
                  f"{float(shot.cost):.8f}  |dJ| {cost_err[i, j]:.2e}  "
                  f"|dp(0)| {p_err[i, j]:.2e}  p_theta(0) {float(sol.zs[0, 7]):.3f}"
                  f" (shooting {float(shot.zs[0, 7]):.3f})", flush=True)
    hs = 1.0 / np.array(NODES)
    for name, err in (("cost", cost_err), ("costates", p_err)):
        slopes = [np.polyfit(np.log(hs[s]), np.log(e[s]), 1)[0]
                  for e, s in zip(err, same)]
        print(name, "slopes (same branch):", np.round(slopes, 3))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, err, title in ((axes[0], cost_err, "|J_direct - J_shooting|"),
                           (axes[1], p_err, "max |p_direct(0) - p_shooting(0)|")):
        for i, kappa in enumerate(KAPPAS):
            keep = same[i] if ax is axes[1] else np.ones_like(same[i])
            line, = ax.loglog(hs[keep], err[i][keep], "o-", label=f"κ = {kappa}")
            if ax is axes[0] and not same[i].all():
                ax.loglog(hs[~same[i]], err[i][~same[i]], "o", mfc="white",
                          color=line.get_color())
        ref = err[same[:, -1], -1].max() * (hs / hs[-1]) ** 2
        ax.loglog(hs, ref, "k--", label="h²")
        ax.set(xlabel="h = 1/N", title=title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("tdstar.direct (midpoint on D_d^(2)) against shooting: "
                 "obstacle problem, b = 0.1, m = J = 1")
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
