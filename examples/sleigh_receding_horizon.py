"""Receding horizon against neighbouring-extremal feedback on the sleigh, under a
persistent disturbance (issue 37, goal 3).

The paper's sleigh (section 3.2) goes from rest at (0, 0, 0) to rest at (1, 1, 0) in
unit time with the least effort, while a constant force and torque `d` it does not
know of push it (added to its controls). Four controllers:

- the open loop: the extremal's controls `u*(t)`;
- the feedback `tdstar.feedback(sol)`: `u*(t) + K(t) (x - x*(t))`, no solve online;
- a shrinking-horizon loop (receding horizon with the end fixed): every `dt`, the
  problem re-solved from the measured state on `[t_k, t1]` (`tdstar.solve`
  warm-started from the previous Solution: the BVP's new start and times reuse its
  compiled program), its controls applied until the next measurement; no re-solve
  on a horizon under `MIN_HORIZON` (there the last plan runs open loop);
- the same loop with each plan applied through its own feedback
  (`tdstar.feedback(plan)`) between re-solves and over the last stretch.

The plant is `tdstar.simulate` (adaptive Tsit5, 1e-10) with the disturbed controls.
The script prints each controller's final distance to the target and its effort
`int |u|^2 / 2 dt` (the controller's output, not the disturbance) against the
open-loop optimum, the re-solves' warm times, and draws the paths and the controls.

Run: `python examples/sleigh_receding_horizon.py [--out output]` (a minute or two
on two cores, most of it compilation).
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
# No re-solve on a horizon shorter than this: from t = 0.95 (horizon 0.05) Newton
# warm from the previous plan did not converge (residual 8.7e-4 after 64
# iterations): on a short horizon the sleigh's sideways error needs large
# manoeuvres, far from the previous plan. The last plan is kept instead.
MIN_HORIZON = 0.1
POINTS = 41  # output times per re-solve period
HOLD = 1e-3  # the feedbacks' hold before t1


class Disturbed(eqx.Module):
    """A controller with the disturbance added to its output."""

    controller: Any
    d: jax.Array

    def __call__(self, t, q, y):
        return self.controller(t, q, y) + self.d


class Plan(eqx.Module):
    """A Solution's own controls, whatever the state (one re-solve's open loop)."""

    sol: tdstar.Solution

    def __call__(self, t, q, y):
        return self.sol.controls(t)


NAMES = ("open loop", "feedback", "receding horizon", "receding horizon + feedback")


def _bvp(problem, t0, x0):
    return tdstar.BVP(problem, t0, 1.0, tdstar.Fixed(q=x0[:3], y=x0[3:]),
                      tdstar.Fixed(q=END[:3], y=END[3:]))


def _effort(ts, u):
    # The trapezoidal rule on the output times (the controls are smooth between
    # re-solves; a jump at a re-solve falls on a shared output time).
    return float(np.sum(0.5 * (ts[1:] - ts[:-1])
                        * 0.5 * (np.sum(u[1:] ** 2, 1) + np.sum(u[:-1] ** 2, 1))))


def run_fixed(problem, controller, d, x0=START, points=801):
    """`(ts, x, u)` of one simulation over [0, 1] under `controller` plus `d`."""
    ts = np.linspace(0.0, 1.0, points)
    r = tdstar.simulate(problem, 0.0, 1.0, x0[:3], x0[3:],
                        Disturbed(controller, jnp.asarray(d)), ts=jnp.asarray(ts))
    x = np.concatenate([np.asarray(r.q), np.asarray(r.y)], axis=1)
    return ts, x, np.asarray(r.u) - d


def receding_horizon(problem, sol, d, x0=START, dt=DT, with_feedback=False):
    """The shrinking-horizon loop: `(ts, x, u, warm_times, iterations)`, the warm
    times those of the re-solves after the first (which compiles). With
    `with_feedback`, each plan is applied through its own neighbouring-extremal
    feedback (`tdstar.feedback(plan)`, built after each re-solve) rather than open
    loop."""
    steps = int(round(1.0 / dt))
    plan, x = sol, np.asarray(x0, float)
    controller = tdstar.feedback(sol, hold=HOLD) if with_feedback else Plan(sol)
    ts_all, xs_all, us_all, times, iterations = [], [], [], [], []
    for k in range(steps):
        t_k = k * dt
        if k > 0 and 1.0 - t_k >= MIN_HORIZON - 1e-12:
            # (The first plan is the extremal itself.)
            tic = time.perf_counter()
            plan = tdstar.solve(_bvp(problem, t_k, x), guess=plan)
            jax.block_until_ready(plan.zs)
            times.append(time.perf_counter() - tic)
            iterations.append(int(plan.iterations))
            # The gain held over the last 1e-3 as for the first plan (the default
            # hold is relative to the horizon, and the gain's growth is not).
            controller = (tdstar.feedback(plan, hold=HOLD) if with_feedback
                          else Plan(plan))
        ts = np.linspace(t_k, t_k + dt, POINTS)
        r = tdstar.simulate(problem, t_k, t_k + dt, x[:3], x[3:],
                            Disturbed(controller, jnp.asarray(d)),
                            ts=jnp.asarray(ts))
        xs = np.concatenate([np.asarray(r.q), np.asarray(r.y)], axis=1)
        ts_all.append(ts[:-1] if k < steps - 1 else ts)
        xs_all.append(xs[:-1] if k < steps - 1 else xs)
        us_all.append((np.asarray(r.u) - d)[:-1] if k < steps - 1
                      else np.asarray(r.u) - d)
        x = xs[-1]
    return (np.concatenate(ts_all), np.concatenate(xs_all), np.concatenate(us_all),
            np.asarray(times[1:]), np.asarray(iterations))


def compare(d=DISTURBANCE):
    """Solve, build the feedback, run the three controllers; returns a dict."""
    problem = tdstar.chaplygin_sleigh_problem()
    sol = tdstar.solve(_bvp(problem, 0.0, START))
    fb = tdstar.feedback(sol)
    out = {"optimum": float(sol.cost), "sol": sol}
    out["open loop"] = run_fixed(problem, fb.open_loop(), d)
    out["feedback"] = run_fixed(problem, fb, d)
    ts, x, u, warm, iterations = receding_horizon(problem, sol, d)
    out["receding horizon"] = (ts, x, u)
    out["warm"], out["iterations"] = warm, iterations
    ts, x, u, _, _ = receding_horizon(problem, sol, d, with_feedback=True)
    out["receding horizon + feedback"] = (ts, x, u)
    return out


def report(out) -> list[str]:
    lines = [f"open-loop optimum (no disturbance): effort {out['optimum']:.6f}", "",
             "| controller | final distance to the target | effort | effort / "
             "optimum |", "| --- | --- | --- | --- |"]
    for name in NAMES:
        ts, x, u = out[name]
        effort = _effort(ts, u)
        lines.append(f"| {name} | {np.linalg.norm(x[-1] - END):.2e} | "
                     f"{effort:.6f} | {effort / out['optimum']:.4f} |")
    warm = out["warm"]
    lines.append("")
    lines.append(
        f"receding horizon: {len(out['iterations'])} warm re-solves every {DT} "
        f"(the first compiles), median {1e3 * statistics.median(warm):.1f} ms, "
        f"max {1e3 * np.max(warm):.1f} ms, Newton iterations "
        f"{int(np.min(out['iterations']))}-{int(np.max(out['iterations']))}")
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

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    sol = out["sol"]
    ts = np.linspace(0.0, 1.0, 401)
    q, _, _, _ = sol.evaluate(jnp.asarray(ts))
    ax = axes[0]
    ax.plot(np.asarray(q)[:, 0], np.asarray(q)[:, 1], "k-", lw=2,
            label="extremal (no disturbance)")
    styles = dict(zip(NAMES, ("C3--", "C0-", "C2-.", "C1:")))
    for name, style in styles.items():
        _, x, _ = out[name]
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
            t_run, _, u = out[name]
            ax.plot(t_run, u[:, c], style[:2] + dash, lw=1,
                    label=name if c == 0 else None)
    ax.set_xlabel("t")
    ax.set_ylabel("u (the controller's, without d)")
    ax.set_title("controls: u1 solid, u2 dotted")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = os.path.join(out_dir, "sleigh_receding_horizon.png")
    fig.savefig(path, dpi=110)
    print(f"figure: {path}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="output")
    main(parser.parse_args().out)
