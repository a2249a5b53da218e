"""Neighbouring-extremal feedback and receding horizon on the paper's sleigh
(issue 37).

The sleigh of section 3.2 (m = J = 1, b = 0.1), rest to rest in unit time, 8
segments x 8 GL3 steps (the solver's default). Measured in one run: the time of
`tdstar.feedback(sol)` (first call with compilation, then the median of warm calls:
the backward fields on the 65 step points and the host's conjugate-time check), of
one gain `K(t)` (jitted), and of `tdstar.simulate` of the closed loop; the final
distance to the target from a start 0.01-0.03 off rest under the open loop and the
feedback; and, under a persistent disturbance, the final distance and effort of the
open loop, the feedback, and a shrinking-horizon loop re-solving every 0.05 warm
(`examples/sleigh_receding_horizon.py`), with the warm re-solve times. Writes its
section of BENCHMARKS.md.

Run: `TDSTAR_CACHE=0 python benchmarks/bench_feedback.py` (without tdstar's
persistent cache, so that the first calls include their compilation).
"""

import os
import statistics
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import tdstar


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
from _common import machine, write_section  # noqa: E402
from sleigh_receding_horizon import (  # noqa: E402
    _bvp,
    compare,
    DISTURBANCE,
    DT,
    END,
    MIN_HORIZON,
    report,
    START,
)


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

PERTURBED = np.array([0.02, -0.01, 0.03, 0.01, -0.02])


def timed(fn, repeats):
    """`(first-call seconds, median of `repeats` later calls, output)`."""
    tic = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - tic
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - tic)
    return first, statistics.median(times), out


def main() -> None:
    problem = tdstar.chaplygin_sleigh_problem()
    sol = tdstar.solve(_bvp(problem, 0.0, START))
    fb_first, fb_median, fb = timed(lambda: tdstar.feedback(sol), 10)
    gain = eqx.filter_jit(lambda f, t: f.gain(t))
    K_first, K_median, _ = timed(lambda: gain(fb, jnp.asarray(0.4)), 50)

    def run(controller):
        return tdstar.simulate(problem, 0.0, 1.0, PERTURBED[:3], PERTURBED[3:],
                               controller)

    sim_first, sim_median, closed = timed(lambda: run(fb), 3)
    open_loop = run(fb.open_loop())
    err = lambda r: float(np.linalg.norm(  # noqa: E731
        np.concatenate([np.asarray(r.q[-1]), np.asarray(r.y[-1])]) - END))
    e_open, e_closed = err(open_loop), err(closed)

    out = compare()
    lines = [
        "## Neighbouring-extremal feedback and receding horizon "
        "(`benchmarks/bench_feedback.py`)",
        "",
        f"Machine: {machine()}. The sleigh rest to rest, 8 x 8 GL3 steps. Times "
        "in one run on a shared machine (first call with compilation, "
        f"TDSTAR_CACHE={os.environ.get('TDSTAR_CACHE', '1')}, then the median of "
        "warm calls).",
        "",
        "| what | first call | warm (median) |",
        "| --- | --- | --- |",
        f"| `tdstar.feedback(sol)` (fields on 65 step points) | {fb_first:.1f} s | "
        f"{1e3 * fb_median:.1f} ms |",
        f"| one gain `fb.gain(t)`, jitted | {K_first:.1f} s | "
        f"{1e6 * K_median:.0f} us |",
        f"| `tdstar.simulate`, closed loop, Tsit5 at 1e-10 "
        f"({int(closed.num_steps)} steps) | {sim_first:.1f} s | "
        f"{sim_median:.2f} s |",
        "",
        f"From the start {tuple(float(v) for v in PERTURBED)} off rest: final "
        f"distance to the target {e_open:.3e} open loop, {e_closed:.2e} with the "
        f"feedback ({100 * e_closed / e_open:.2f}% of the open loop's; the goal "
        "was at most 1%).",
        "",
        f"Under the persistent disturbance d = {tuple(float(v) for v in DISTURBANCE)}"
        " added to the controls, from rest; the receding horizon re-solves every "
        f"{DT} on the remaining horizon (none under {MIN_HORIZON}), warm from the "
        "previous Solution; effort is the controller's `int |u|^2 / 2` "
        "(trapezoidal rule on the output times):",
        "",
    ]
    lines += report(out)
    lines += [
        "",
        "The receding horizon's warm re-solves are GL3 Newton solves (3-4 "
        "iterations), far from issue 37's 1 ms goal on this machine; the faster "
        "configuration for warm starts (README: `tdstar.RungeKutta()` with "
        "`tdstar.ContinuationNewton()`) was not tried here. Applying each plan "
        "through its own feedback between re-solves and over the last stretch "
        "(where no re-solve converged) is what brings the loop to the target.",
    ]
    text = "\n".join(lines)
    print(text)
    write_section("bench_feedback", text)


if __name__ == "__main__":
    main()
