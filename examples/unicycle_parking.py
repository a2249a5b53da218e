"""Parallel parking of a unicycle, with a hard end and with a terminal cost.

The unicycle `x' = u1 cos th, y' = u1 sin th, th' = u2` is a kinematic system
(`tdstar.KinematicSystem`): the controls are the forward speed and the turning rate.
It parks one car width to its left, from `(0, 0, 0)` to `(0, 1, 0)` in unit time,
minimising `int (u1^2 + u2^2) / 2 dt`: a sideways motion that no control gives
directly, so the optimal manoeuvre swings forward and back. The straight line from
start to goal is no place to start from: along it the frame cannot follow the
chord at all (`u = 0`), and the linearised constraints are rank-deficient there
(the linearisation of a nonholonomic system at rest is not controllable), so
`tdstar.solve`'s default seed fails on it, as it would for a mechanical system. A
configuration path `t -> q` that swings forward first is enough: `tdstar.direct`
fits the controls to it and seeds the shooting.

Then the same manoeuvre with the end left free and a terminal cost
`phi = k (|(x, y) - (0, 1)|^2 + (th - 0)^2) / 2` instead (`tdstar.BVP(...,
terminal_cost=phi)`): the transversality condition `p(1) = -d phi / dq` takes the
place of the end conditions, and as `k` grows the soft manoeuvre tends to the hard
one (the miss distance falls like `1 / k`), each solved from the previous one as the
guess (`tdstar.sweep` in continuation over `args["k"]`, from large `k`, next to the
hard end, down to `k = 10`).

Run: `python examples/unicycle_parking.py [--out output]`.
"""

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

GOAL = np.array([0.0, 1.0, 0.0])
# From stiff to soft: continuation starts next to the hard-end solution. (Below
# about k = 5 it lands on staying at rest, an extremal too: there the costate
# (0, k, 0) = -dphi/dq is orthogonal to the frame, so u = 0.)
KS = np.array([1000.0, 300.0, 100.0, 30.0, 10.0])


def basis(q, args):
    return jnp.array([[jnp.cos(q[2]), 0.0], [jnp.sin(q[2]), 0.0], [0.0, 1.0]])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="output")
    out = parser.parse_args().out
    os.makedirs(out, exist_ok=True)

    system = tdstar.KinematicSystem(basis, nq=3, nu=2)
    problem = tdstar.OptimalControlProblem(system, lambda q, u, args: 0.5 * u @ u,
                                           quadratic=True)
    start = tdstar.Fixed(q=jnp.zeros(3))
    hard_bvp = tdstar.BVP(problem, 0.0, 1.0, start, tdstar.Fixed(q=jnp.asarray(GOAL)))

    def swing(t):  # forward and back while sliding across: a guess of the shape
        return jnp.array([0.3 * jnp.sin(2 * jnp.pi * t), t, 0.0])

    seed = tdstar.direct(hard_bvp, guess=swing)
    hard = tdstar.solve(hard_bvp, guess=seed, check_second_order=True)
    print(f"hard end: cost {float(hard.cost):.8f}, costate at t0 "
          f"{np.array2string(np.asarray(hard.zs[0, 3:]), precision=6)}, locally "
          f"optimal: {bool(hard.locally_optimal)}")

    def phi(q, y, args):
        return 0.5 * args["k"] * jnp.sum((q - GOAL) ** 2)

    soft = tdstar.BVP(problem, 0.0, 1.0, start, tdstar.Fixed(q=None),
                      terminal_cost=phi)
    sweep = tdstar.sweep(soft, {"k": jnp.asarray(KS)}, guess=hard, throw=True)
    miss = np.linalg.norm(np.asarray(sweep.zs[:, -1, :3]) - GOAL, axis=1)
    print(f"\n{'k':>8} {'cost':>12} {'miss':>12} {'k * miss':>10}")
    for k, c, m in zip(KS, np.asarray(sweep.cost), miss):
        print(f"{k:8.0f} {c:12.8f} {m:12.3e} {k * m:10.5f}")
    # Each point of the sweep again as a Solution of its own (its nodes as the
    # guess: converged at once), for dense output.
    softs = [tdstar.solve(soft, {"k": float(k)}, guess=sweep.zs[i])
             for i, k in enumerate(KS) if i % 2 == 0]
    figure(hard, softs, os.path.join(out, "unicycle_parking.png"))


def _arrows(ax, q, colour, every=20):
    for x, y, th in q[::every]:
        ax.arrow(x, y, 0.06 * np.cos(th), 0.06 * np.sin(th), head_width=0.03,
                 color=colour, length_includes_head=True)


def figure(hard, softs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, axu) = plt.subplots(1, 2, figsize=(12, 5))
    ts = jnp.linspace(0.0, 1.0, 201)
    ham = hard.hamiltonian
    for i, (k, one) in enumerate(zip(KS[::2], softs)):
        q = np.asarray(one.states(ts))[:, :3]
        ax.plot(q[:, 0], q[:, 1], color=f"C{i + 1}", lw=1, label=f"terminal cost, "
                f"k = {k:.0f}")
    z = hard.states(ts)
    q = np.asarray(z)[:, :3]
    ax.plot(q[:, 0], q[:, 1], color="k", lw=2, label="hard end (0, 1, 0)")
    _arrows(ax, q, "k")
    ax.plot(*GOAL[:2], "kx", ms=10)
    ax.set(xlabel="x", ylabel="y", aspect="equal", title="parallel parking")
    ax.legend(fontsize=8, loc="center right")
    u = np.asarray(jax.vmap(ham.optimal_controls)(z))
    axu.plot(ts, u[:, 0], label="u1, forward speed")
    axu.plot(ts, u[:, 1], label="u2, turning rate")
    axu.set(xlabel="t", title="controls of the hard-end manoeuvre")
    axu.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
