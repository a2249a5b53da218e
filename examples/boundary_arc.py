"""Boundary arcs: a state constraint active on an interval (issue 35).

The double integrator x' = v, v' = u minimising (1/2) int u^2 dt on [0, 1], with two
classical state constraints whose optima are known in closed form
(tests/test_boundary_arcs.py derives them):

- x <= l from x = 0, v = 1 to x = 0, v = -1 (Bryson, Denham and Dreyfus 1963; Bryson
  and Ho 1975, section 3.11), a constraint of order two (u appears in x''): for
  l <= 1/6 the optimum stays on the wall on [3l, 1 - 3l], cost 4 / (9 l); for
  1/6 <= l <= 1/4 it touches it once, at t = 1/2;
- v <= w from rest at 0 to rest at 1, of order one: on [t1, 1 - t1] at the limit,
  t1 = 3 (w - 1) / (2 w), cost 4 w^2 / (3 t1).

`tdstar.solve_constrained` needs no guess: the interior-penalty `tdstar.direct` seed
shows where the constraint is active, and multi-point shooting solves the extremal
with its boundary arcs (the arc's Hamiltonian `min_s H(x, p - s dg^(k-1)/dx)`, the
entry and exit times and the entry's costate jumps as unknowns) or touch points.

Run: `python examples/boundary_arc.py [--out output]`.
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


def double_integrator():
    return tdstar.NonholonomicSystem(lambda q, args: jnp.eye(1),
                                     lambda q, args: jnp.eye(1), nq=1, ny=1)


def effort(q, y, u, args):
    return 0.5 * jnp.sum(u**2)


def wall(q, y, args):
    return args["l"] - q[0]  # x <= l, l through args: one compilation for all l


def speed_limit(q, y, args):
    return args["w"] - y[0]


def bvps():
    on_wall = tdstar.OptimalControlProblem(double_integrator(), effort,
                                           quadratic=True, constraints=wall)
    on_speed = tdstar.OptimalControlProblem(double_integrator(), effort,
                                            quadratic=True, constraints=speed_limit)
    return (tdstar.BVP(on_wall, 0.0, 1.0, tdstar.Fixed([0.0], [1.0]),
                       tdstar.Fixed([0.0], [-1.0])),
            tdstar.BVP(on_speed, 0.0, 1.0, tdstar.Fixed([0.0], [0.0]),
                       tdstar.Fixed([1.0], [0.0])))


def report(name, sol, exact):
    rel = abs(float(sol.cost) - exact) / exact
    print(f"{name}: cost {float(sol.cost):.12f} (closed form {exact:.12f}, "
          f"relative {rel:.1e}), violation {float(sol.violation):.1e}")
    if sol.orders:
        print(f"   boundary arc of order {sol.orders[0]} on "
              f"[{float(sol.entry_times[0]):.10f}, {float(sol.exit_times[0]):.10f}], "
              f"entry jumps pi = {np.asarray(sol.entry_multipliers[0])}")
    for t, nu in zip(np.asarray(sol.touch_times), np.asarray(sol.multipliers)):
        print(f"   touch point at {t:.10f}, jump nu = {nu:.6f}")
    return rel


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="output", help="folder for the figure")
    parser.add_argument("--no-figures", action="store_true")
    options = parser.parse_args(argv)

    on_wall, on_speed = bvps()
    start = time.perf_counter()
    sols, worst = {}, 0.0
    for l in (0.1, 0.2):
        sols[l] = tdstar.solve_constrained(on_wall, {"l": l})
        u0, u1 = 24 * l - 8, 4 - 24 * l  # the touch point's cubic (l >= 1/6)
        exact = 4 / (9 * l) if l <= 1 / 6 else (u0**2 + u0 * u1 + u1**2) / 6
        worst = max(worst, report(f"x <= {l}", sols[l], exact))
    w = 1.2
    t1 = 3 * (w - 1) / (2 * w)
    sols["w"] = tdstar.solve_constrained(on_speed, {"w": w})
    worst = max(worst, report(f"v <= {w}", sols["w"], 4 * w**2 / (3 * t1)))
    print(f"closed-form entry and exit of v <= {w}: [{t1:.10f}, {1 - t1:.10f}]; "
          f"{time.perf_counter() - start:.1f} s in all")
    if not options.no_figures:
        print("wrote", figure(sols, w, options.out))
    ok = all(bool(s.converged) for s in sols.values()) and worst < 1e-10
    return 0 if ok else 1


def figure(sols, w, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    ts = np.linspace(0.0, 1.0, 801)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.4))
    ax, au, av = axes
    for l, colour in ((0.1, "tab:blue"), (0.2, "tab:green")):
        sol = sols[l]
        x = np.asarray(sol.states(jnp.asarray(ts)))[:, 0]
        u = np.asarray(sol.controls(jnp.asarray(ts)))[:, 0]
        kind = "boundary arc" if sol.orders else "touch point"
        ax.plot(ts, x, color=colour, label=f"$x \\leq {l}$: {kind}")
        ax.axhline(l, color=colour, ls=":", lw=1)
        au.plot(ts, u, color=colour, label=f"$x \\leq {l}$")
        for t in np.r_[np.asarray(sol.entry_times), np.asarray(sol.exit_times),
                       np.asarray(sol.touch_times)]:
            ax.plot(t, l, "k|", ms=12)
    ax.plot(ts, ts - ts**2, "--", color="0.5", label="unconstrained")
    ax.set_xlabel("$t$")
    ax.set_ylabel("$x$")
    ax.set_title("Order two: $x \\leq l$ (Bryson, Denham, Dreyfus)")
    ax.legend(fontsize=8, loc="lower center")
    au.set_xlabel("$t$")
    au.set_ylabel("$u$")
    au.set_title("Controls ($u = 0$ on the boundary arc)")
    au.legend(fontsize=8)
    sol = sols["w"]
    v = np.asarray(sol.states(jnp.asarray(ts)))[:, 1]
    av.plot(ts, v, color="tab:blue", label="$v$")
    av.plot(ts, 6 * ts * (1 - ts), "--", color="0.5", label="unconstrained $v$")
    av.axhline(w, color="tab:red", ls=":", lw=1, label=f"$v = {w}$")
    eta = sol.boundary_multiplier(ts)
    av.plot(ts, eta / np.max(eta), color="tab:purple", lw=1,
            label=r"multiplier $\eta$ (scaled)")
    av.set_xlabel("$t$")
    av.set_title(f"Order one: $v \\leq {w}$")
    av.legend(fontsize=8, loc="lower center")
    path = os.path.join(out, "boundary_arc.png")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    sys.exit(main())
