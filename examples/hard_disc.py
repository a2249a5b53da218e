"""The Chaplygin sleigh around a hard disc: a state constraint g(q) >= 0 (issue 35).

The sleigh of the paper (m = J = 1, b = 0.1; `tdstar.chaplygin_sleigh_problem`) goes
from rest at (x, y, theta) = (0, 0, 0) to rest at (1, 1, 0) in unit time, minimising
(1/2) int (u1^2 + u2^2) dt, and may not enter the disc of radius 0.1 about
(0.56, 0.44): g(q) = (x - 0.56)^2 + (y - 0.44)^2 - 0.1^2 >= 0. The unconstrained
optimum passes 0.068 from the centre, through the disc.

`tdstar.solve_constrained` needs no guess: a direct interior-penalty seed from the
straight line (which crosses the disc too), then the exact extremal with its touch
point by multi-point shooting. The figure shows the unconstrained optimum, the seed
and the constrained optimum, which grazes the disc at one touch point, tangent to it
there (the costate jumps by nu dg/dq).

Run: `python examples/hard_disc.py [--out output]`.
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

CENTRE, RADIUS = (0.56, 0.44), 0.1
# The independent reference (tests/constraint_reference.py): CasADi + IPOPT,
# Legendre collocation of degree 3 on 800 intervals with g >= 0 at every point.
REFERENCE_COST = 14.572428690808957


def disc(q, y, args):
    return (q[0] - CENTRE[0]) ** 2 + (q[1] - CENTRE[1]) ** 2 - RADIUS**2


def bvps():
    sleigh = tdstar.chaplygin_sleigh_problem(m=1.0, J=1.0, b=0.1)
    constrained = tdstar.OptimalControlProblem(sleigh.system, sleigh.cost,
                                               quadratic=True, constraints=disc)
    start = tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0])
    end = tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0])
    return (tdstar.BVP(sleigh, 0.0, 1.0, start, end),
            tdstar.BVP(constrained, 0.0, 1.0, start, end))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="output", help="folder for the figure")
    parser.add_argument("--no-figures", action="store_true")
    options = parser.parse_args(argv)

    free, hard = bvps()
    start = time.perf_counter()
    sol = tdstar.solve_constrained(hard)
    seconds = time.perf_counter() - start
    unconstrained = tdstar.solve(free)
    ts = np.linspace(0.0, 1.0, 4001)
    q = np.asarray(sol.evaluate(jnp.asarray(ts))[0])
    g = np.asarray([disc(x, None, None) for x in q])
    rel = abs(float(sol.cost) - REFERENCE_COST) / REFERENCE_COST
    print("Chaplygin sleigh around a hard disc (centre (0.56, 0.44), radius 0.1)")
    print(f"unconstrained cost      {float(unconstrained.cost):.10f}")
    mu = float(sol.seed.args["mu"])
    print(f"seed (direct, mu={mu:g}) {float(sol.seed.cost):.10f} (with its barrier)")
    print(f"constrained cost        {float(sol.cost):.10f}  (reference "
          f"{REFERENCE_COST:.10f}, relative difference {rel:.1e})")
    print(f"touch time {np.asarray(sol.touch_times)}, multiplier nu "
          f"{np.asarray(sol.multipliers)} (seed's estimate "
          f"{np.asarray(sol.seed_multipliers)})")
    print(f"min g on 4001 times {g.min():.2e}; violation {float(sol.violation):.1e}; "
          f"residual {float(sol.residual):.1e}; {seconds:.1f} s")
    if not options.no_figures:
        print("wrote", figure(free, sol, unconstrained, options.out))
    return 0 if bool(sol.converged) and rel < 1e-6 else 1


def figure(free, sol, unconstrained, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    ts = jnp.linspace(0.0, 1.0, 801)
    q = np.asarray(sol.evaluate(ts)[0])
    q_free = np.asarray(unconstrained.evaluate(ts)[0])
    q_seed = np.asarray(sol.seed.zs[:, :3])
    tau = np.asarray(sol.touch_times)
    q_touch = np.asarray(jnp.stack([sol.evaluate(t)[0] for t in tau])) if tau.size \
        else np.zeros((0, 3))

    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(11, 5.2))
    for a in (ax, zoom):
        a.add_patch(plt.Circle(CENTRE, RADIUS, color="tab:red", alpha=0.25, lw=0))
        a.add_patch(plt.Circle(CENTRE, RADIUS, fill=False, color="tab:red", lw=1))
        a.plot(q_free[:, 0], q_free[:, 1], "--", color="0.5",
               label="unconstrained optimum")
        a.plot(q_seed[:, 0], q_seed[:, 1], ".", color="tab:orange", ms=5,
               label=r"direct seed, 64 intervals (barrier, $\mu = 10^{-4}$)")
        a.plot(q[:, 0], q[:, 1], color="tab:blue", label="constrained optimum")
        a.plot(q_touch[:, 0], q_touch[:, 1], "k*", ms=10, label="touch point")
        a.set_aspect("equal")
        a.set_xlabel("$x$")
        a.set_ylabel("$y$")
    ax.plot([0, 1], [0, 1], "ko", ms=4)
    ax.set_title("Sleigh around a hard disc")
    ax.legend(fontsize=8, loc="lower right")
    if q_touch.shape[0]:
        cx, cy = q_touch[0, 0], q_touch[0, 1]
        zoom.set_xlim(cx - 0.04, cx + 0.04)
        zoom.set_ylim(cy - 0.04, cy + 0.04)
    zoom.set_title("Near the touch point: tangent to the disc")
    path = os.path.join(out, "hard_disc.png")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    sys.exit(main())
