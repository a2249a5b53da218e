"""The paper's obstacle problem (section 3.3, kappa = 0.25) with a torque bound that
becomes active (issue 13).

The unbounded optimum steers with a torque u1 that peaks at |u1|max; the bounded
problem allows |u1| <= 0.6 |u1|max (the force u2 unbounded). The cost is the paper's
(u1^2 + u2^2)/2 + kappa/(2 r^2), quadratic and separable in u, so the maximum
condition on the box is solved exactly by clipping (`saturation="clip"`, the default
for `quadratic=True`): the Hamiltonian is C^1, with a kink in its second derivatives
where the bound becomes active. The switching function sigma (the box's multiplier)
shows where: sigma > 0 where u1 = u1_max, < 0 where u1 = -u1_max, zero elsewhere.

The unbounded problem is solved from a rough path of configurations by
`tdstar.direct` and shooting (the README's first example), on the lower-right branch;
the bounded one by shooting from the unbounded solution (a warm start on that
branch; `tdstar.direct` takes bounds too, by interior-point subproblems).

Run: `python examples/obstacle_torque_bound.py [--out output]`.
"""

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

KAPPA = 0.25
FRACTION = 0.6
STEPS = 64  # GL3 steps per segment: the kinks lower the order (docs/bounds.md)
INTEGRATOR = tdstar.GaussLegendre(3)  # named: the default is Tsit5
START = tdstar.Fixed([0.0, 0.0, 0.0], [0.0, 0.0])
END = tdstar.Fixed([1.0, 1.0, 0.0], [0.0, 0.0])


def rough(t):
    """Configurations only, below and to the right of the obstacle (the README's)."""
    return jnp.array([t + 0.2 * jnp.sin(jnp.pi * t), t - 0.2 * jnp.sin(jnp.pi * t),
                      0.0])


def main(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    args = {"kappa": KAPPA}
    free = tdstar.chaplygin_obstacle_problem()
    bvp_free = tdstar.BVP(free, 0.0, 1.0, START, END)
    seed = tdstar.direct(bvp_free, args, nodes=64, guess=rough)
    unbounded = tdstar.solve(bvp_free, args, guess=seed, steps=STEPS,
                             integrator=INTEGRATOR)
    ts = np.linspace(0.0, 1.0, 1001)
    u_free = np.asarray(unbounded.controls(ts))
    peak = float(np.max(np.abs(u_free[:, 0])))
    u1_max = FRACTION * peak
    bounded_problem = tdstar.OptimalControlProblem(
        free.system, free.cost, quadratic=True,
        bounds=(jnp.array([-u1_max, -jnp.inf]), jnp.array([u1_max, jnp.inf])),
    )
    bounded = tdstar.solve(tdstar.BVP(bounded_problem, 0.0, 1.0, START, END), args,
                           guess=unbounded, steps=STEPS, integrator=INTEGRATOR)
    u = np.asarray(bounded.controls(ts))
    sigma = np.asarray(bounded.switching(ts))
    active = np.abs(u[:, 0]) >= u1_max * (1 - 1e-12)
    print(f"kappa = {KAPPA}: unbounded cost {float(unbounded.cost):.8f}, "
          f"peak |u1| = {peak:.6f}")
    print(f"|u1| <= {u1_max:.6f}: cost {float(bounded.cost):.8f} "
          f"(+{float(bounded.cost - unbounded.cost):.6f}), residual "
          f"{float(bounded.residual):.1e}; the bound is active on "
          f"{100 * active.mean():.1f}% of [0, 1]")
    edges = ts[1:][np.diff(active.astype(int)) != 0]
    print("  the bound becomes active or inactive near t =",
          np.array2string(edges, precision=3))
    figures(out, ts, unbounded, bounded, u_free, u, sigma, u1_max)


def figures(out, ts, unbounded, bounded, u_free, u, sigma, u1_max):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    for sol, style, label in ((unbounded, "C0--", "unbounded"),
                              (bounded, "k-", f"|u1| <= {u1_max:.3f}")):
        q = np.asarray(sol.evaluate(ts)[0])
        ax.plot(q[:, 0], q[:, 1], style, label=label)
    ax.add_patch(plt.Circle((0.5, 0.5), 0.05, color="C3", alpha=0.4))
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.legend()
    ax.set_title("paths, kappa = 0.25")
    ax = axes[1]
    ax.plot(ts, u_free[:, 0], "C0--", label="u1 unbounded")
    ax.plot(ts, u[:, 0], "k-", label="u1 bounded")
    ax.axhline(u1_max, color="0.6", lw=0.8)
    ax.axhline(-u1_max, color="0.6", lw=0.8)
    ax.plot(ts, sigma[:, 0], "C3-", lw=0.8, label="switching function sigma1")
    ax.set_xlabel("t")
    ax.legend(fontsize=8)
    ax.set_title("torque: saturated where sigma1 != 0")
    ax = axes[2]
    ax.plot(ts, u_free[:, 1], "C0--", label="u2 unbounded")
    ax.plot(ts, u[:, 1], "k-", label="u2 (bounded problem)")
    ax.set_xlabel("t")
    ax.legend(fontsize=8)
    ax.set_title("force")
    fig.tight_layout()
    path = os.path.join(out, "obstacle_torque_bound.png")
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="output")
    main(parser.parse_args().out)
