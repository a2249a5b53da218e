"""Minimum time for the Chaplygin sleigh with bounded torque and force (issue 13).

The sleigh of the paper (section 3.2, m = J = 1, b = 0.1) goes from rest at
(x, y, theta) = (0, 0, 0) to rest at (1, 1, 0) as fast as it can with
|u_1| <= s U_1 (the torque) and |u_2| <= s U_2 (the pushing force), U = (0.5, 1):
the cost is int 1 dt, the final time free. The extremal is bang-bang; it is found in
three steps:

1. the barrier homotopy: the cost 1 + epsilon b(u) (b the box's log-barrier), whose
   extremal is smooth, solved at epsilon = 1 from the energy-optimal motion, then
   followed by `tdstar.sweep` down to epsilon = 1e-5 (one compilation);
2. the structure (which control is at which bound on which arc), read off the last
   point by `tdstar.structure_of`;
3. multi-arc shooting (`tdstar.multi_arc`): each arc with its controls at their
   bounds, the junction times as unknowns fixed by the switching conditions, when
   every arc is bang. Measured: the force u_2 is bang-bang with one switch, but the
   torque u_1 has a singular arc (its switching function vanishes on an interval
   near the middle of the manoeuvre), which multi-arc shooting does not handle; the
   script then reports the homotopy's limit, extrapolated from its O(epsilon) rate,
   and says so.

The time against the bound: the sleigh's equations are `q' = rho(q) y`,
`G^D y' = u` (its connection vanishes), so t -> t / lambda maps a motion with
controls u to one with lambda^2 u: the minimum time with bounds s U is
T(s) = T(1) / sqrt(s) exactly, for the barrier problem too (its cost is invariant).
A sweep over s checks this law.

Run: `python examples/sleigh_min_time.py [--out output]` (a few minutes on two cores:
the four compilations dominate).
"""

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

U = np.array([0.5, 1.0])  # torque and force bounds at s = 1
START = tdstar.Fixed([0.0, 0.0, 0.0], [0.0, 0.0])
END = tdstar.Fixed([1.0, 1.0, 0.0], [0.0, 0.0])
T_GUESS = 4.0
STEPS = 16  # GL3 steps per segment (8 segments)
INTEGRATOR = tdstar.GaussLegendre(3)  # named: the default is Tsit5
EPSILONS = np.geomspace(1.0, 1e-5, 11)
SCALES = np.linspace(1.0, 2.0, 6)


def problem():
    sleigh = tdstar.chaplygin_sleigh_problem()

    def bounds(args):
        return -args["scale"] * U, args["scale"] * U

    return tdstar.OptimalControlProblem(
        sleigh.system, lambda q, y, u, args: jnp.ones(()), quadratic=True,
        bounds=bounds, saturation="barrier",
    )


def main(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    prob = problem()
    bvp = tdstar.BVP(prob, 0.0, tdstar.FreeTime(T_GUESS), START, END)

    tic = time.perf_counter()
    # The energy optimum over T_GUESS (seeded by tdstar.direct): a path with
    # consistent velocities for the first barrier solve.
    energy = tdstar.solve(tdstar.BVP(tdstar.chaplygin_sleigh_problem(), 0.0, T_GUESS,
                                     START, END))
    first = tdstar.solve(bvp, {"epsilon": 1.0, "scale": 1.0}, guess=energy,
                         steps=STEPS, integrator=INTEGRATOR, max_steps=200,
                         root_finder=optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10))
    homotopy = tdstar.sweep(bvp, {"epsilon": EPSILONS, "scale": 1.0},
                            in_axes={"epsilon": 0, "scale": None}, guess=first,
                            steps=STEPS, integrator=INTEGRATOR)
    print(f"homotopy in epsilon ({time.perf_counter() - tic:.1f} s with compilation)")
    print("  epsilon      T(epsilon)     converged")
    for e, t1, ok in zip(EPSILONS, np.asarray(homotopy.t1),
                         np.asarray(homotopy.converged)):
        print(f"  {e:9.1e}  {t1:.10f}  {bool(ok)}")
    last_k = int(np.nonzero(np.asarray(homotopy.converged))[0][-1])
    last = homotopy[last_k]

    structure, junctions = tdstar.structure_of(prob, last)
    print(f"structure read at epsilon = {EPSILONS[last_k]:.0e}: {len(structure)} arcs "
          "(+1 at u_max, -1 at u_min, 0 singular)")
    edges = np.r_[0.0, np.asarray(junctions), float(last.t1)]
    for k, arc in enumerate(structure):
        print(f"  [{edges[k]:.4f}, {edges[k + 1]:.4f}]: {arc}")
    # The homotopy converges at rate O(epsilon): Richardson's extrapolation from the
    # last two values (a factor sqrt(10) apart) estimates the limit.
    T_last, T_prev = float(homotopy.t1[last_k]), float(homotopy.t1[last_k - 1])
    ratio = np.sqrt(10.0)
    print(f"  T(epsilon) - T(epsilon / sqrt(10)) = {T_prev - T_last:.3e}: "
          f"T* ~ {T_last - (T_prev - T_last) / (ratio - 1):.8f} (extrapolated)")

    arcs = None
    if any(0 in arc for arc in structure):
        # A singular arc (the torque's switching function vanishes on an interval):
        # multi-arc shooting handles bang and bound/interior arcs, not singular ones.
        print("  a singular arc: multi-arc shooting does not apply; the homotopy's "
              "extremal at the smallest epsilon is the answer, an approximation of "
              "the bounded optimum to O(epsilon)")
    else:
        tic = time.perf_counter()
        arcs = tdstar.multi_arc(
            bvp, last, throw=False, steps=STEPS,
            root_finder=optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10))
        print(f"multi-arc shooting ({time.perf_counter() - tic:.1f} s with "
              f"compilation): "
              f"{'converged' if bool(arcs.converged) else tdstar.RESULTS[arcs.result]}")
        if bool(arcs.converged):
            print(f"  T* = {float(arcs.t1):.12f}; switching times:",
                  np.array2string(np.asarray(arcs.switching_times), precision=10))
        else:
            arcs = None

    tic = time.perf_counter()
    scaled = tdstar.sweep(bvp, {"epsilon": EPSILONS[last_k], "scale": SCALES},
                          in_axes={"epsilon": None, "scale": 0}, guess=last,
                          steps=STEPS, integrator=INTEGRATOR)
    T_s = np.asarray(scaled.t1)
    law = T_s[0] / np.sqrt(SCALES)
    print(f"time against the bound ({time.perf_counter() - tic:.1f} s): "
          f"max |T(s) - T(1)/sqrt(s)| = {np.max(np.abs(T_s - law)):.2e}")

    figures(out, last, arcs, structure, junctions, scaled, T_s, law)


def figures(out, last, arcs, structure, junctions, scaled, T_s, law):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exact = arcs is not None
    T = float(arcs.t1) if exact else float(last.t1)
    ts = np.linspace(0.0, T, 1001)
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    q = np.asarray((arcs if exact else last).evaluate(ts)[0])
    ax.plot(q[:, 0], q[:, 1], "k-")
    ax.plot([0, 1], [0, 1], "ko")
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"minimum-time path, T = {T:.6f}"
                 + ("" if exact else " (barrier, epsilon = 1e-5)"))
    for c, name in enumerate(("u1 (torque)", "u2 (force)")):
        ax = axes[0, 1] if c == 0 else axes[1, 0]
        ts_h = np.linspace(0.0, float(last.t1), 1001)
        ax.plot(ts_h, np.asarray(last.controls(ts_h))[:, c], "C0-", lw=1,
                label="barrier, epsilon = 1e-5")
        if exact:
            ax.plot(ts, np.asarray(arcs.controls(ts))[:, c], "k--", lw=1,
                    label="multi-arc (exact)")
            for tau in np.asarray(arcs.switching_times):
                ax.axvline(tau, color="0.8", lw=0.5)
        edges = np.r_[0.0, np.asarray(junctions), float(last.t1)]
        labelled = False
        for k, arc in enumerate(structure):
            if arc[c] == 0:
                ax.axvspan(edges[k], edges[k + 1], color="C2", alpha=0.15,
                           label=None if labelled else "singular arc")
                labelled = True
        sigma = np.asarray(last.switching(ts_h))[:, c]
        ax2 = ax.twinx()
        ax2.plot(ts_h, sigma, "C3-", lw=0.8)
        ax2.axhline(0, color="C3", lw=0.3)
        ax2.set_ylabel("switching function", color="C3")
        ax.set_xlabel("t")
        ax.set_ylabel(name)
        ax.legend(loc="lower left", fontsize=8)
    ax = axes[1, 1]
    ax.plot(np.asarray(scaled.args["scale"]), T_s, "o", label="tdstar (barrier)")
    ax.plot(np.asarray(scaled.args["scale"]), law, "k-", label="T(1) / sqrt(s)")
    ax.set_xlabel("bound scale s (|u| <= s U)")
    ax.set_ylabel("minimum time T")
    ax.legend()
    fig.tight_layout()
    path = os.path.join(out, "sleigh_min_time.png")
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="output")
    main(parser.parse_args().out)
