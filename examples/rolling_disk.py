"""A vertical rolling disk on an inclined plane, from its mechanics to an optimal path.

The system is not in the paper: nothing below is derived by hand. We state the
mechanics (metric, frame of the constraint distribution, potential) and the cost;
`tdstar.OptimalControlProblem` builds the Hamiltonian on T*D (paper, sections 2-4);
`tdstar.solve` finds the extremal by multiple shooting.

The disk (mass `m`, radius `R`, inertia `I` about its axle, `K` about a vertical
diameter) rolls without slipping on a plane tilted by `alpha`, uphill along `x`.
Configuration `q = (x, y, theta, phi)`: contact point, rolling angle, heading. Rolling
without slipping, `xdot = R cos(phi) thetadot`, `ydot = R sin(phi) thetadot`, makes D
the span of

    e_1 = R cos(phi) d/dx + R sin(phi) d/dy + d/dtheta      (roll),
    e_2 = d/dphi                                             (turn),

so `y1 = thetadot` and `y2 = phidot`. The controls are the torque about the axle and
the steering torque (`controls="force"`), the cost `(u1^2 + u2^2) / 2`. The disk
starts at rest at the origin facing uphill and must come to rest at `(2, 1)` facing
uphill again, its rolling angle free (transversality: `p_theta = 0` at the end), in
`T = 3`. Gravity pulls it back downhill the whole time.

Run: `python examples/rolling_disk.py` (writes `examples/rolling_disk.png`).
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

PARAMS = dict(m=1.0, R=0.5, I=0.125, K=0.0625, g=9.81, alpha=0.1)


def metric(q, args):
    # Kinetic energy m (xdot^2 + ydot^2) / 2 + I thetadot^2 / 2 + K phidot^2 / 2.
    m, I, K = args["m"], args["I"], args["K"]
    return jnp.diag(jnp.stack([m, m, I, K]))


def basis(q, args):
    phi, R = q[3], args["R"]
    roll = jnp.stack([R * jnp.cos(phi), R * jnp.sin(phi), jnp.ones_like(phi),
                      jnp.zeros_like(phi)])
    turn = jnp.array([0.0, 0.0, 0.0, 1.0])
    return jnp.stack([roll, turn], axis=1)


def potential(q, args):
    # Height of the centre above a reference: x sin(alpha) (uphill along x).
    return args["m"] * args["g"] * jnp.sin(args["alpha"]) * q[0]


def cost(q, y, u, args):
    return 0.5 * jnp.sum(u**2)


def rolling_disk_problem() -> tdstar.OptimalControlProblem:
    """The disk's optimal control problem; parameters come through `args`."""
    system = tdstar.NonholonomicSystem(metric, basis, potential, nq=4, ny=2)
    return tdstar.OptimalControlProblem(system, cost, controls="force",
                                        quadratic=True)


def main(path=pathlib.Path(__file__).with_suffix(".png")):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    args = {k: jnp.asarray(v) for k, v in PARAMS.items()}
    problem = rolling_disk_problem()
    q0, y0 = jnp.zeros(4), jnp.zeros(2)
    problem.check_regularity(q0 + 0.1, y0 + 0.1, y0, args)  # valid at a sample point
    H = problem.hamiltonian()
    T = 3.0
    bvp = tdstar.BVP(
        H, 0.0, T,
        tdstar.Fixed(q=q0, y=y0),
        tdstar.Fixed(q=[2.0, 1.0, 0.0, 0.0], y=[0.0, 0.0], free_q=[2]),
    )
    # Levenberg-Marquardt: from the default guess (a straight line at rest, zero
    # costates) plain Newton overshoots into the stiff part of the flow.
    sol = tdstar.solve(bvp, args, segments=6, steps=10, max_steps=200,
                       root_finder=optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10))
    print(f"converged in {int(sol.iterations)} Levenberg-Marquardt iterations, "
          f"residual {float(sol.residual):.1e}, cost {float(sol.cost):.6f}")

    ts = jnp.linspace(0.0, T, 301)
    q, y, pq, py = sol.evaluate(ts)
    u = np.asarray(jax.vmap(lambda z: H.optimal_controls(z, args))(sol.states(ts)))
    q, y = np.asarray(q), np.asarray(y)
    print("end state (x, y, phi; y1, y2):", np.round(q[-1, [0, 1, 3]], 12),
          np.round(y[-1], 12), f"rolling angle theta(T) = {q[-1, 2]:.4f} (free)")

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    ax = axes[0]
    ax.plot(q[:, 0], q[:, 1], "k-")
    for k in range(0, len(ts), 30):
        ax.arrow(q[k, 0], q[k, 1], 0.12 * np.cos(q[k, 3]), 0.12 * np.sin(q[k, 3]),
                 head_width=0.04, color="tab:blue")
    ax.plot([0, 2], [0, 1], "o", color="tab:red")
    ax.set(xlabel="x (uphill)", ylabel="y", title="contact point and heading",
           aspect="equal")
    axes[1].plot(ts, y[:, 0], label=r"$y_1 = \dot\theta$ (roll)")
    axes[1].plot(ts, y[:, 1], label=r"$y_2 = \dot\varphi$ (turn)")
    axes[1].set(xlabel="t", title="adapted velocities")
    axes[1].legend()
    axes[2].plot(ts, u[:, 0], label=r"$u_1$ (axle torque)")
    axes[2].plot(ts, u[:, 1], label=r"$u_2$ (steering torque)")
    axes[2].set(xlabel="t", title="optimal controls")
    axes[2].legend()
    fig.suptitle("Vertical rolling disk on an incline, built from its mechanics "
                 "by tdstar")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")
    return sol


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent),
                        help="folder for the figure (default examples/)")
    main(pathlib.Path(parser.parse_args().out) / "rolling_disk.png")
