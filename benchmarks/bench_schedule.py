"""The per-program XLA:CPU options tdstar chooses from the machine, with and without.

`tdstar._core.tracing.cpu_compiler_options`: on a machine of at most two usable cores
tdstar compiles `tdstar.direct`'s midpoint program with the sequential kernel order
and Eigen's threads off; elsewhere, and for every other program, XLA's defaults (the
Gauss-Legendre solves had the sequential order too until this benchmark showed it no
longer helps them; its solve rows now check that they are unchanged). `TDSTAR_CPU_SCHEDULE=sequential|default` forces either. This benchmark
runs both settings in fresh processes (the options are settled once per process),
interleaved over rounds, each measuring on the obstacle problem (kappa = 0.25,
m = J = 1, b = 0.1), medians after compilation:

- the warm solve (GaussLegendre(3), 8 x 8 steps, Newton from the converged
  solution at kappa = 0.24), and the same with `check_second_order=True`;
- the warm `tdstar.direct` (midpoint rule, N = 64) from its own solution.

Run: `python benchmarks/bench_schedule.py [--rounds 3] [--cores 0,1]` (`--cores`
pins every process with `taskset`, e.g. `0` for one core).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def measure(repeats: int) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import tdstar
    from tdstar._core.tracing import cpu_compiler_options

    problem = tdstar.chaplygin_obstacle_problem(m=1.0, J=1.0, b=0.1, x_C=0.5, y_C=0.5)
    bvp = tdstar.BVP(problem, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))

    def rough(t):
        return jnp.array([t + 0.2 * jnp.sin(jnp.pi * t),
                          t - 0.2 * jnp.sin(jnp.pi * t), 0.0])

    args, near = {"kappa": 0.25}, {"kappa": 0.24}
    seed = tdstar.direct(bvp, near, nodes=64, guess=rough)
    start = tdstar.solve(bvp, near, guess=seed)

    def median_ms(f):
        f()  # compile
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            f()
            times.append(time.perf_counter() - t)
        return 1e3 * statistics.median(times)

    def block(x):
        return jax.block_until_ready(x.cost)

    out = dict(
        options=sorted(cpu_compiler_options()),
        solve=median_ms(lambda: block(tdstar.solve(bvp, args, guess=start))),
        second_order=median_ms(lambda: block(tdstar.solve(
            bvp, args, guess=start, check_second_order=True))),
        direct=median_ms(lambda: block(tdstar.direct(bvp, args, nodes=64,
                                                     guess=seed))),
    )
    cost = tdstar.solve(bvp, args, guess=start).cost
    out["cost"] = float(cost)
    return out


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--cores", default=None)
    parser.add_argument("--child", action="store_true")
    options = parser.parse_args()
    if options.child:
        print(json.dumps(measure(options.repeats)))
        return
    settings = ("sequential", "default")
    runs = {s: [] for s in settings}
    for _ in range(options.rounds):
        for setting in settings:
            env = dict(os.environ, TDSTAR_CPU_SCHEDULE=setting)
            cmd = [sys.executable, __file__, "--child", "--repeats",
                   str(options.repeats)]
            if options.cores:
                cmd = ["taskset", "-c", options.cores] + cmd
            out = subprocess.run(cmd, env=env, capture_output=True, text=True,
                                 check=True).stdout
            runs[setting].append(json.loads(out.strip().splitlines()[-1]))
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _common import machine, write_section

    where = f"pinned to cores {options.cores}" if options.cores else (
        f"{len(os.sched_getaffinity(0))} usable cores")
    rows = []
    for key, name in (("solve", "warm GL3 solve"),
                      ("second_order", "warm GL3 solve, check_second_order"),
                      ("direct", "warm direct, midpoint, N = 64")):
        a = statistics.median(r[key] for r in runs["sequential"])
        b = statistics.median(r[key] for r in runs["default"])
        rows.append(f"| {name} | {a:.2f} | {b:.2f} | {a / b:.2f} |")
    costs = [r["cost"] for s in settings for r in runs[s]]
    table = "\n".join(rows)
    text = f"""## Per-program XLA options, with and without (`benchmarks/bench_schedule.py`)

Machine: {machine()}; {where}.
Command: `python benchmarks/bench_schedule.py --rounds {options.rounds}`.

Each setting in fresh processes (`TDSTAR_CPU_SCHEDULE=sequential` or `=default`),
{options.rounds} interleaved rounds; medians after compilation over the rounds (ms),
each process's own median of {options.repeats} calls; the ratio is sequential /
default. tdstar gives the options (the sequential kernel order; for the midpoint
program also Eigen's threads off) only to `direct`'s midpoint program, and only
where at most two cores are usable, so the two solve rows check that nothing else
changes.

| case | sequential (ms) | default (ms) | ratio |
|---|---|---|---|
{table}

The costs of all processes agree to {max(costs) - min(costs):.1e}.
"""
    print(text)
    write_section("bench_schedule", text)


if __name__ == "__main__":
    main()
