"""From an extremal to a controller: the sleigh's neighbouring-extremal feedback
(issue 37).

The paper's sleigh (section 3.2, m = J = 1, b = 0.1) goes from rest at
(x, y, theta) = (0, 0, 0) to rest at (1, 1, 0) in unit time with the least effort
`int (u1^2 + u2^2) / 2 dt`. Its extremal is an open-loop plan: started a little off
its rest state, the sleigh driven by the planned controls misses the target by about
as much as it started off. `tdstar.feedback(sol)` turns the extremal into the
controller `u = u*(t) + K(t) ((q, y) - (q*(t), y*(t)))`, `K(t)` the derivative of
the optimal control with respect to the state, for the problem re-solved from that
state, computed from the Jacobi fields of the extremal (no re-solving);
`tdstar.simulate` integrates the sleigh's controlled equations under either.

Four starts, each component 0.01-0.03 off rest with random signs. The script prints
the final distance to the target (in (q, y)) of the open loop and the feedback, and
how far each strays from the optimum re-solved from its start (`tdstar.solve`, an
independent reference), which the feedback follows to second order in the
perturbation; it draws the paths, that distance over time and the controls.

Run: `python examples/sleigh_feedback.py [--out output]` (about a minute on two
cores, most of it compilation).
"""

import argparse
import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

START = np.zeros(5)  # (x, y, theta, omega, v): at rest at the origin
END = np.array([1.0, 1.0, 0.0, 0.0, 0.0])


def perturbed_starts(k, seed=0):
    rng = np.random.default_rng(seed)
    size = rng.uniform(0.01, 0.03, (k, 5))
    return START + size * rng.choice([-1.0, 1.0], (k, 5))


def main(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    problem = tdstar.chaplygin_sleigh_problem()
    bvp = tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=START[:3], y=START[3:]),
                     tdstar.Fixed(q=END[:3], y=END[3:]))
    tic = time.perf_counter()
    sol = tdstar.solve(bvp)
    print(f"extremal: cost {float(sol.cost):.8f} ({time.perf_counter() - tic:.1f} s)")
    tic = time.perf_counter()
    fb = tdstar.feedback(sol)
    print(f"feedback: {time.perf_counter() - tic:.1f} s with compilation")
    K = eqx.filter_jit(lambda f, t: jax.vmap(f.gain)(t))
    print("K(t0) =")
    print(np.array2string(np.asarray(K(fb, jnp.zeros(1)))[0], precision=4))

    ts = np.linspace(0.0, 1.0, 401)
    states = eqx.filter_jit(lambda f, t: jax.vmap(f.state)(t))
    q_nom, y_nom = (np.asarray(a) for a in states(fb, jnp.asarray(ts)))
    x_nom = np.concatenate([q_nom, y_nom], axis=1)
    starts = perturbed_starts(4)
    runs, optima = [], []
    print("final distance to the target, open loop and feedback, and the largest "
          "distance\nof each from the extremal re-solved from the perturbed start:")
    print("   start (x, y, theta, omega, v)             open loop  feedback  ratio"
          "     open    feedback")
    for x0 in starts:
        # The optimum from this start (an independent reference: the solver, warm
        # from the nominal extremal), which the feedback should follow to second
        # order in the perturbation.
        resolved = tdstar.solve(
            tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=x0[:3], y=x0[3:]),
                       bvp.end), guess=sol)
        q_opt, y_opt, _, _ = resolved.evaluate(jnp.asarray(ts))
        x_opt = np.concatenate([np.asarray(q_opt), np.asarray(y_opt)], axis=1)
        optima.append(x_opt)
        pair = []
        for controller in (fb.open_loop(), fb):
            tic = time.perf_counter()
            r = tdstar.simulate(problem, 0.0, 1.0, x0[:3], x0[3:], controller,
                                ts=jnp.asarray(ts))
            pair.append((np.concatenate([np.asarray(r.q), np.asarray(r.y)], axis=1),
                         np.asarray(r.u), time.perf_counter() - tic,
                         int(r.num_steps)))
        errors = [np.linalg.norm(x[-1] - END) for x, *_ in pair]
        apart = [np.max(np.linalg.norm(x - x_opt, axis=1)) for x, *_ in pair]
        print(f"  {np.array2string(x0, precision=3, sign=' '):40s}  "
              f"{errors[0]:.3e}  {errors[1]:.2e}  {errors[1] / errors[0]:.1e}"
              f"   {apart[0]:.2e}  {apart[1]:.2e}"
              f"   (feedback: {pair[1][3]} steps, {pair[1][2]:.2f} s)")
        runs.append(pair)
    controls = eqx.filter_jit(lambda f, t: jax.vmap(f.control)(t))
    figures(out, ts, x_nom, np.asarray(controls(fb, jnp.asarray(ts))),
            starts, runs, optima)


def figures(out, ts, x_nom, u_nom, starts, runs, optima):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 5))
    ax = axes[0]
    ax.plot(x_nom[:, 0], x_nom[:, 1], "k-", lw=2, label="extremal (nominal)")
    inset = ax.inset_axes([0.52, 0.06, 0.45, 0.45])
    inset.plot(x_nom[:, 0], x_nom[:, 1], "k-", lw=2)
    for k, (open_run, closed_run) in enumerate(runs):
        for a in (ax, inset):
            a.plot(open_run[0][:, 0], open_run[0][:, 1], f"C{k}--", lw=1,
                   label="open loop" if k == 0 and a is ax else None)
            a.plot(closed_run[0][:, 0], closed_run[0][:, 1], f"C{k}-", lw=1,
                   label="feedback" if k == 0 and a is ax else None)
    ax.plot([0, 1], [0, 1], "ko")
    inset.plot([1], [1], "k*", ms=10)
    inset.set_xlim(0.93, 1.05)
    inset.set_ylim(0.93, 1.05)
    inset.set_title("near the target", fontsize=8)
    inset.tick_params(labelsize=7)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_aspect("equal")
    ax.set_title("paths from four perturbed starts")
    ax.legend(loc="upper left", fontsize=8)

    ax = axes[1]
    for k, ((open_run, closed_run), x_opt) in enumerate(zip(runs, optima)):
        ax.semilogy(ts, np.linalg.norm(open_run[0] - x_opt, axis=1), f"C{k}--",
                    lw=1, label="open loop" if k == 0 else None)
        ax.semilogy(ts, np.linalg.norm(closed_run[0] - x_opt, axis=1), f"C{k}-",
                    lw=1, label="feedback" if k == 0 else None)
    ax.set_xlabel("t")
    ax.set_ylabel("distance in (q, y)")
    ax.set_title("distance from the optimum re-solved from each start")
    ax.legend(fontsize=8)

    ax = axes[2]
    for c, name in enumerate(("u1 (torque)", "u2 (force)")):
        ax.plot(ts, u_nom[:, c], "k-" if c == 0 else "k:", lw=2,
                label=f"nominal {name}")
        for k, (_, closed_run) in enumerate(runs):
            ax.plot(ts, closed_run[1][:, c], f"C{k}-" if c == 0 else f"C{k}:",
                    lw=1)
    ax.set_xlabel("t")
    ax.set_ylabel("u")
    ax.set_title("controls: nominal (black) and feedback (colours)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = os.path.join(out, "sleigh_feedback.png")
    fig.savefig(path, dpi=110)
    print(f"figure: {path}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="output")
    main(parser.parse_args().out)
