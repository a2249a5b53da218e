"""Receding horizon against neighbouring-extremal feedback on the sleigh, under a
persistent disturbance (issue 37, goal 3).

The paper's sleigh (section 3.2) goes from rest at (0, 0, 0) to rest at (1, 1, 0) in
unit time with the least effort, while a constant force and torque `d` it does not
know of push it (added to its controls). Four controllers:

- the open loop: the extremal's controls `u*(t)`;
- the feedback `tdstar.feedback(sol)`: `u*(t) + K(t) (x - x*(t))`, no solve online;
- `tdstar.receding_horizon` (a shrinking horizon, the end fixed): every `dt`, the
  problem re-solved on `[t_k, t1]` from the measured state (`RecedingHorizon.resolve`:
  warm from the previous plan, 4 segments of 8 DOP853 steps, chord Newton), its
  controls applied until the next measurement; no re-solve on a horizon under
  `MIN_HORIZON`: there the last plan's own feedback runs to `t1`. The whole loop,
  plant and re-solves, is one compiled program;
- the same loop with the last plan's open loop over the last stretch
  (`final="plan"`): what the re-solves alone achieve.

The plant is the problem's controlled system (adaptive Tsit5, 1e-10) with the
disturbed controls. The script prints each controller's final distance to the
target and its cost `int |u|^2 / 2 dt` (the controller's output, not the
disturbance) against the open-loop optimum, the warm re-solve times, and draws the
paths and the controls.

Run: `python examples/sleigh_receding_horizon.py [--out output]` (a few minutes on
two cores, nearly all of it compilation).
"""

import argparse
import os
import statistics
import time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

START = np.zeros(5)  # (x, y, theta, omega, v)
END = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
DISTURBANCE = np.array([0.3, -0.5])  # torque and force, against |u| up to ~8
DT = 0.05  # the re-solve period
# No re-solve on a horizon shorter than this: on a short horizon the sleigh's
# sideways error needs large manoeuvres, far from the previous plan (from this
# loop's states, warm from the plan of t = 0.9: 1 chord correction on the horizon
# 0.1, 8 on 0.05, 16 on 0.031, to round-off; an earlier loop of GL3 Newton solves
# from states further off did not converge on 0.05). The last plan's feedback
# runs instead.
MIN_HORIZON = 0.1
POINTS = 40  # output times per re-solve period


class Disturbed(eqx.Module):
    """A controller with the disturbance added to its output."""

    controller: Any
    d: jax.Array

    def __call__(self, t, q, y):
        return self.controller(t, q, y) + self.d


NAMES = ("open loop", "feedback", "receding horizon",
         "receding horizon, last plan open loop")


def _bvp(problem, t0, x0):
    return tdstar.BVP(problem, t0, 1.0, tdstar.Fixed(q=x0[:3], y=x0[3:]),
                      tdstar.Fixed(q=END[:3], y=END[3:]))


def _effort(ts, u):
    # The trapezoidal rule on the 801 output times of `tdstar.simulate` (the
    # receding-horizon loop integrates its cost with the plant instead).
    return float(np.sum(0.5 * (ts[1:] - ts[:-1])
                        * 0.5 * (np.sum(u[1:] ** 2, 1) + np.sum(u[:-1] ** 2, 1))))


def run_fixed(problem, controller, d, x0=START, points=801):
    """`(ts, x, u)` of one simulation over [0, 1] under `controller` plus `d`."""
    ts = np.linspace(0.0, 1.0, points)
    r = tdstar.simulate(problem, 0.0, 1.0, x0[:3], x0[3:],
                        Disturbed(controller, jnp.asarray(d)), ts=jnp.asarray(ts))
    x = np.concatenate([np.asarray(r.q), np.asarray(r.y)], axis=1)
    return ts, x, np.asarray(r.u) - d


def controller(problem, sol, final="feedback"):
    """The shrinking-horizon configuration of this example."""
    return tdstar.RecedingHorizon(_bvp(problem, 0.0, START), DT,
                                  min_horizon=MIN_HORIZON, final=final)


def warm_times(mpc, sol, run, repeats=3):
    """`(first, times, iterations)`: the first `mpc.resolve` on the plans' shape
    (its compilation) and the warm re-solves of the loop `run` after its first,
    replayed from its measured states, each from the previous plan, `repeats`
    times over."""
    ts = np.asarray(run.ts)
    at = [int(np.argmin(np.abs(ts - t))) for t in np.asarray(run.resolve_ts)]
    q, y = jnp.asarray(run.q), jnp.asarray(run.y)
    # The first re-solve from the solver's Solution (8 segments: compiled for that
    # shape), then the first from a 4-segment plan, the shape of every later one.
    plan0 = mpc.resolve(ts[at[0]], q[at[0]], y[at[0]], sol)
    tic = time.perf_counter()
    jax.block_until_ready(mpc.resolve(ts[at[1]], q[at[1]], y[at[1]], plan0).zs)
    first = time.perf_counter() - tic
    times, iterations = [], []
    for _ in range(repeats):
        plan = plan0
        for i in at[1:]:
            t = jnp.asarray(ts[i])
            tic = time.perf_counter()
            plan = mpc.resolve(t, q[i], y[i], plan)
            jax.block_until_ready(plan.zs)
            times.append(time.perf_counter() - tic)
            iterations.append(int(plan.iterations))
    return first, np.asarray(times), np.asarray(iterations)


def loop(mpc, sol, d, x0=START):
    """`(ts, x, u, cost, run)` of `tdstar.receding_horizon` under `d`."""
    run = tdstar.receding_horizon(mpc, sol, q0=x0[:3], y0=x0[3:],
                                  disturbance=jnp.asarray(d), points=POINTS)
    x = np.concatenate([np.asarray(run.q), np.asarray(run.y)], axis=1)
    return np.asarray(run.ts), x, np.asarray(run.u), float(run.cost), run


def compare(d=DISTURBANCE):
    """Solve, build the feedback, run the four controllers; returns a dict."""
    problem = tdstar.chaplygin_sleigh_problem()
    sol = tdstar.solve(_bvp(problem, 0.0, START))
    fb = tdstar.feedback(sol)
    out = {"optimum": float(sol.cost), "sol": sol}
    for name, c in (("open loop", fb.open_loop()), ("feedback", fb)):
        ts, x, u = run_fixed(problem, c, d)
        out[name] = (ts, x, u, _effort(ts, u))
    for name, final in (("receding horizon", "feedback"),
                        ("receding horizon, last plan open loop", "plan")):
        mpc = controller(problem, sol, final)
        tic = time.perf_counter()
        ts, x, u, cost, run = loop(mpc, sol, d)
        first = time.perf_counter() - tic
        tic = time.perf_counter()
        jax.block_until_ready(loop(mpc, sol, d)[-1])
        out[name] = (ts, x, u, cost)
        out[name + " loop"] = (first, time.perf_counter() - tic, run)
    mpc = controller(problem, sol)
    out["warm"] = warm_times(mpc, sol, out["receding horizon loop"][2])
    return out


def report(out) -> list[str]:
    lines = [f"open-loop optimum (no disturbance): cost {out['optimum']:.6f}", "",
             "| controller | final distance to the target | cost | cost / "
             "optimum |", "| --- | --- | --- | --- |"]
    for name in NAMES:
        ts, x, u, cost = out[name]
        lines.append(f"| {name} | {np.linalg.norm(x[-1] - END):.2e} | "
                     f"{cost:.6f} | {cost / out['optimum']:.4f} |")
    first, warm, iterations = out["warm"]
    loop_first, loop_warm, run = out["receding horizon loop"]
    lines += ["", (
        f"receding horizon: {len(run.resolve_ts)} re-solves every {DT} (none on a "
        f"horizon under {MIN_HORIZON}), all converged: "
        f"{bool(np.all(np.asarray(run.converged)))}; replayed one by one with "
        f"`RecedingHorizon.resolve`: first call {first:.1f} s (compilation), then "
        f"median {1e3 * statistics.median(warm):.2f} ms, max "
        f"{1e3 * np.max(warm):.2f} ms ({len(warm)} warm re-solves: 3 passes over "
        f"the {len(run.resolve_ts) - 1} after the first), "
        f"{int(np.min(iterations))}-{int(np.max(iterations))} chord-Newton "
        f"corrections; the whole closed loop in one program: first call "
        f"{loop_first:.1f} s, then {loop_warm:.2f} s")]
    return lines


def main(out_dir: str) -> None:
    os.makedirs(out_dir, exist_ok=True)
    out = compare()
    print("\n".join(report(out)))
    figures(out_dir, out)


def figures(out_dir, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 5))
    sol = out["sol"]
    ts = np.linspace(0.0, 1.0, 401)
    q, _, _, _ = sol.evaluate(jnp.asarray(ts))
    ax = axes[0]
    ax.plot(np.asarray(q)[:, 0], np.asarray(q)[:, 1], "k-", lw=2,
            label="extremal (no disturbance)")
    styles = dict(zip(NAMES, ("C3--", "C0-", "C2-.", "C1:")))
    for name, style in styles.items():
        _, x, _, _ = out[name]
        ax.plot(x[:, 0], x[:, 1], style, lw=1.2, label=name)
    ax.plot([0, 1], [0, 1], "ko")
    ax.set_xlim(-0.1, 1.2)
    ax.set_ylim(-0.1, 1.2)  # the open loop leaves the frame (it ends 3.4 off)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    d = ", ".join(f"{v:g}" for v in DISTURBANCE)
    ax.set_title(f"paths under the disturbance d = ({d})")
    ax.legend(fontsize=8, loc="upper left")
    ax = axes[1]
    u_nom = np.asarray(sol.controls(jnp.asarray(ts)))
    for c, dash in enumerate(("-", ":")):
        ax.plot(ts, u_nom[:, c], "k" + dash, lw=2,
                label=f"extremal u{c + 1}")
        for name, style in styles.items():
            t_run, _, u, _ = out[name]
            ax.plot(t_run, u[:, c], style[:2] + dash, lw=1,
                    label=name if c == 0 else None)
    ax.set_xlabel("t")
    ax.set_ylabel("u (the controller's, without d)")
    ax.set_title("controls: u1 solid, u2 dotted")
    ax.legend(fontsize=8)
    ax = axes[2]
    for name, style in styles.items():
        t_run, x, _, _ = out[name]
        nominal = np.asarray(sol.states(jnp.asarray(t_run)))[:, :5]
        miss = np.linalg.norm(x[-1] - END)
        ax.semilogy(t_run, np.linalg.norm(x - nominal, axis=1), style, lw=1.2,
                    label=f"{name} (ends {miss:.1e} from the target)")
    for t in np.asarray(out["receding horizon loop"][2].resolve_ts):
        ax.axvline(t, color="0.85", lw=0.5, zorder=0)
    ax.set_xlabel("t (grey: the re-solve times)")
    ax.set_ylabel("|x(t) - x*(t)|")
    ax.set_title("distance from the extremal (no disturbance)")
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    path = os.path.join(out_dir, "sleigh_receding_horizon.png")
    fig.savefig(path, dpi=110)
    print(f"figure: {path}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="output")
    main(parser.parse_args().out)
