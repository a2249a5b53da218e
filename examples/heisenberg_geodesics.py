"""Sub-Riemannian geodesics of the Heisenberg group and their conjugate locus.

The Heisenberg (Brockett) integrator is the kinematic system
`qdot = u1 X1 + u2 X2` on R^3 with `X1 = (1, 0, -y/2)`, `X2 = (0, 1, x/2)`; with the
cost `|u|^2 / 2` its extremals are the sub-Riemannian geodesics. From the origin, with
initial costate `(cos a, sin a, omega)`, the geodesic projects to a circle of radius
`1 / |omega|` in the plane, run once in `2 pi / |omega|`, and climbs by the area it
encloses: `x + i y = e^{i a} (e^{i omega t} - 1) / (i omega)`,
`z = (omega t - sin omega t) / (2 omega^2)`. Its conjugate times are the zeros of
`sin(tau) (sin(tau) - tau cos(tau))`, `tau = omega t / 2`: the first at `2 pi / |omega|`
(the circle closed, on the z axis: the conjugate locus of the origin is the z axis),
the second at `2 tau_1 / |omega|`, `tan(tau_1) = tau_1`.

This script solves, for three `omega` and four angles `a`, the boundary-value
problem from the origin to the geodesic's point at `T = 1.6 x 2 pi / omega`, past
its first two conjugate times, from the closed form as the guess, then asks
`tdstar.conjugate_points` for its conjugate times, and compares them with the
closed forms. It also solves one of them from no guess (tdstar.direct's
seed): past the conjugate time the geodesic is no longer the shortest, and the
default seed finds a shorter one.

Run: `python examples/heisenberg_geodesics.py [--out output]`.
"""

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

OMEGAS = [1.5 * np.pi, 2 * np.pi, 3 * np.pi]
ANGLES = [0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi]
# Each geodesic is followed to 1.6 times its first conjugate time (past the second,
# at 1.43 times the first).
HORIZON = 1.6


def basis(q, args):
    x, y, _ = q
    return jnp.array([[1.0, 0.0], [0.0, 1.0], [-y / 2, x / 2]])


def geodesic(t, a, omega):
    """The closed form from the origin with costate (cos a, sin a, omega)."""
    t = np.asarray(t)
    c = np.exp(1j * a)
    xy = c * (np.exp(1j * omega * t) - 1) / (1j * omega)
    z = (omega * t - np.sin(omega * t)) / (2 * omega**2)
    return np.stack([xy.real, xy.imag, z], axis=-1)


def first_tan_root():
    """The first positive root of tan(t) = t (4.4934094579...), by Newton's method
    from 4.5 on t - tan(t) (the examples need numpy and matplotlib only)."""
    t = 4.5
    for _ in range(50):
        t -= (t - np.tan(t)) / (1.0 - 1.0 / np.cos(t) ** 2)
    return t


def guess_path(a, omega):
    def path(t):
        c = jnp.exp(1j * a)
        xy = c * (jnp.exp(1j * omega * t) - 1) / (1j * omega)
        z = (omega * t - jnp.sin(omega * t)) / (2 * omega**2)
        return (jnp.stack([xy.real, xy.imag, z]), jnp.zeros(0),
                jnp.array([jnp.cos(a), jnp.sin(a), omega]), jnp.zeros(0))
    return path


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="output")
    out = parser.parse_args().out
    os.makedirs(out, exist_ok=True)

    system = tdstar.KinematicSystem(basis, nq=3, nu=2)
    problem = tdstar.OptimalControlProblem(system, lambda q, u, args: 0.5 * u @ u,
                                           quadratic=True)
    tau1 = first_tan_root()
    print(f"{'omega':>8} {'a':>6} {'t_c1':>12} {'2pi/omega':>12} {'t_c2':>12} "
          f"{'2tau1/omega':>12}")
    runs = []
    for omega in OMEGAS:
        T = HORIZON * 2 * np.pi / omega
        for a in ANGLES:
            end = geodesic(T, a, omega)
            bvp = tdstar.BVP(problem, 0.0, T, tdstar.Fixed(q=jnp.zeros(3)),
                             tdstar.Fixed(q=jnp.asarray(end)))
            sol = tdstar.solve(bvp, guess=guess_path(a, omega))
            cp = tdstar.conjugate_points(bvp, sol)
            tc = np.asarray(cp.conjugate_times)
            print(f"{omega:8.4f} {a:6.3f} {tc[0]:12.9f} {2 * np.pi / omega:12.9f} "
                  f"{tc[1]:12.9f} {2 * tau1 / omega:12.9f}")
            assert abs(tc[0] - 2 * np.pi / omega) < 1e-6
            assert abs(tc[1] - 2 * tau1 / omega) < 1e-6
            runs.append((omega, a, T, sol, cp))

    # Past its conjugate time a geodesic is no longer minimising: from no guess
    # (direct's seed) the solve finds a shorter extremal to the same end point.
    omega, a, T, long_sol, _ = runs[4]
    end = geodesic(T, a, omega)
    bvp = tdstar.BVP(problem, 0.0, T, tdstar.Fixed(q=jnp.zeros(3)),
                     tdstar.Fixed(q=jnp.asarray(end)))
    short = tdstar.solve(bvp)
    print(f"\nto {np.array2string(end, precision=4)} in T = {T:.4f}: the geodesic "
          f"past its conjugate point costs {float(long_sol.cost):.6f}, the one found "
          f"from no guess {float(short.cost):.6f} (costate "
          f"{np.array2string(np.asarray(short.zs[0, 3:]), precision=4)})")

    figure(runs, short, tau1, os.path.join(out, "heisenberg_geodesics.png"))


def figure(runs, short, tau1, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(15, 5))
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    ax2 = fig.add_subplot(1, 3, 2)
    axs = fig.add_subplot(1, 3, 3)
    colours = {w: c for w, c in zip(OMEGAS, ["C0", "C1", "C2"])}
    for omega, a, T, sol, cp in runs:
        ts = jnp.linspace(0.0, T, 241)
        q = np.asarray(sol.states(ts))[:, :3]
        tc = float(cp.conjugate_times[0])
        before = np.asarray(ts) <= tc
        ax3.plot(*q[before].T, color=colours[omega], lw=1.5)
        ax3.plot(*q[~before].T, color=colours[omega], lw=0.8, ls=":")
        qc = np.asarray(sol.states(jnp.array([tc])))[0, :3]
        ax3.scatter(*qc, color="k", s=18, zorder=5)
        ax2.plot(q[:, 0], q[:, 1], color=colours[omega], lw=1)
    zs = [np.pi / w**2 for w in OMEGAS]
    ax3.plot([0, 0], [0, 0], [0, 1.1 * max(zs)], color="k", lw=0.8)
    ax3.set(xlabel="x", ylabel="y", zlabel="z")
    # (Dotted past the first conjugate point; the conjugate locus is the z axis.)
    ax3.set_title("geodesics, first conjugate points (black)", fontsize=10)
    ts = jnp.linspace(0.0, runs[4][2], 241)
    q = np.asarray(short.states(ts))[:, :3]
    ax2.plot(q[:, 0], q[:, 1], color="k", lw=2, ls="--",
             label="shorter extremal, from no guess")
    ax2.set(xlabel="x", ylabel="y", aspect="equal",
            title="projection to the plane: circles")
    ax2.legend(fontsize=8)
    for omega, a, T, sol, cp in runs:
        if a == 0.0:
            axs.plot(np.asarray(cp.ts) * omega / (2 * np.pi), cp.sigma_min,
                     color=colours[omega], label=f"omega = {omega / np.pi:.1f} pi")
    for x in (1.0, tau1 / np.pi):
        axs.axvline(x, color="k", lw=0.8, ls="--")
    axs.set(xlabel="t omega / (2 pi)", ylabel="sigma_min of the Jacobi fields",
            title="conjugate times: 2 pi / omega and 2 tau_1 / omega")
    axs.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
