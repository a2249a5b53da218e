"""The continuously variable transmission (paper, sections 3.1 and 4.5), solved.

q = (theta1, theta2, x): the shafts' angles and the belt slider's position, with the
no-slip constraint x dtheta1 = (1 - x) dtheta2 (gear ratio x / (1 - x)); adapted
velocities y1 (the slider, xdot = y1 / m) and y2 (theta1dot = (1 - x) y2,
theta2dot = x y2). Cost (1/2) int (u1^2 + u2^2) dt, with u1 = ydot2 B - y1 y2 A / m the
torque and u2 = ydot1 / m the slider force (section 3.1).

The paper stops at Hamilton's equations ("difficult to solve explicitly"). Here: from
rest at (0, 0, 0.3) to rest at (1, 0.5, 0.6) in unit time (keeping 0 < x < 1), with
J1 = J2 = m = 1. Turning the driving shaft by 1 while the driven one turns by only 0.5
needs gear ratios below 1 (x < 1/2) for a while, although x starts at 0.3 and must end
at 0.6: the optimum first moves the slider *down*, then up.

Run: `python examples/cvt.py [--out output]`.
"""

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

START = dict(q=[0.0, 0.0, 0.3], y=[0.0, 0.0])
END = dict(q=[1.0, 0.5, 0.6], y=[0.0, 0.0])


def guess(t):
    """Straight in q, with non-zero velocities (a guess at rest is singular)."""
    return jnp.array([t, 0.5 * t, 0.3 + 0.3 * t]), jnp.array([0.3, 1.0])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="output")
    options = parser.parse_args(argv)

    H = tdstar.cvt(J1=1.0, J2=1.0, m=1.0)
    bvp = tdstar.BVP(H, 0.0, 1.0, tdstar.Fixed(**START), tdstar.Fixed(**END))
    sol = tdstar.solve(bvp, guess=guess)
    ts = jnp.linspace(0.0, 1.0, 401)
    q, y, pq, py = (np.asarray(a) for a in sol.evaluate(ts))
    z = jnp.concatenate([jnp.asarray(a) for a in (q, y, pq, py)], axis=1)
    u = np.asarray(jax.vmap(lambda z: H.optimal_controls(z))(z))

    print("CVT (J1 = J2 = m = 1): rest at (0, 0, 0.3) -> rest at (1, 0.5, 0.6), T = 1")
    print(f"converged {bool(sol.converged)} in {int(sol.iterations)} Newton "
          f"iterations, residual {float(sol.residual):.1e}")
    print(f"cost J = {float(sol.cost):.10f}")
    print(f"x ranges over [{q[:, 2].min():.4f}, {q[:, 2].max():.4f}]; "
          f"p_theta1, p_theta2 = {float(sol.zs[0, 5]):.6f}, {float(sol.zs[0, 6]):.6f} "
          "(constant along the extremal)")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    axes[0].plot(ts, q[:, 0], label=r"$\theta_1$")
    axes[0].plot(ts, q[:, 1], label=r"$\theta_2$")
    axes[0].plot(ts, q[:, 2], label="$x$ (slider)")
    axes[0].set_title("configuration")
    axes[1].plot(ts, y[:, 0], label="$y_1$")
    axes[1].plot(ts, y[:, 1], label="$y_2$")
    axes[1].set_title("adapted velocities")
    axes[2].plot(ts, u[:, 0], label="$u_1$ (torque)")
    axes[2].plot(ts, u[:, 1], label="$u_2$ (slider force)")
    axes[2].set_title("controls")
    for ax in axes:
        ax.set_xlabel("$t$")
        ax.legend(fontsize=8)
    fig.suptitle("Continuously variable transmission: optimal transfer")
    fig.tight_layout()
    os.makedirs(options.out, exist_ok=True)
    path = os.path.join(options.out, "cvt.png")
    fig.savefig(path, dpi=120)
    print("wrote", path)


if __name__ == "__main__":
    main()
