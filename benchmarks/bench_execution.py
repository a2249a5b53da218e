"""The execution configuration: XLA/JAX settings against compile time and speed.

Every setting is a fresh process (XLA reads its flags once, when the backend starts),
run in interleaved rounds, and each process measures the same things on the obstacle
problem (kappa = 0.25, m = J = 1, b = 0.1), medians after compilation:

- compile + first call of a cold solve (Dogleg from the bent path, 8 x 8 GL3) and of a
  warm solve (Newton, kappa 0.24 -> 0.25), i.e. tracing + XLA compilation;
- the warm solve's median time, with the default GaussLegendre(3) and with
  RungeKutta (DOP853), 8 x 8 steps;
- the flow over unit time with its Jacobian (`jax.jacfwd`), 64 steps of
  RungeKutta (DOP853) and of GaussLegendre(4) (both ~1e-10);
- in the same process, the CasADi-generated C of `bench_casadi.py` (built once by
  the parent, loaded by every worker): its DOP853 flow + Jacobian and its
  multiple-shooting Newton, so that each setting's ratio to compiled code is from
  one process.

Settings: XLA's default; `--xla_cpu_use_fusion_emitters=false` (XLA's older
LLVM-IR emitters instead of the MLIR fusion emitters); the small-while-loop threshold
(`xla_cpu_small_while_loop_byte_threshold`, loops run inline rather than through the
thunk executor); both; both on one core (`taskset -c 0`); and the persistent
compilation cache (`JAX_COMPILATION_CACHE_DIR`): a first process that fills an empty
cache, then a second that reads it.

Needs `pip install casadi` and gcc. Run:
`python benchmarks/bench_execution.py [--rounds 2]` (writes the `execution` section of
BENCHMARKS.md).
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))

FUSION = "--xla_cpu_use_fusion_emitters=false"
SMALL_LOOPS = ("--xla_backend_extra_options="
               "xla_cpu_small_while_loop_byte_threshold=1000000000")
SETTINGS = {
    "XLA default": dict(flags=""),
    "fusion emitters off": dict(flags=FUSION),
    "small while loops inline": dict(flags=SMALL_LOOPS),
    "both": dict(flags=f"{FUSION} {SMALL_LOOPS}"),
    "both, one core (taskset -c 0)": dict(flags=f"{FUSION} {SMALL_LOOPS}",
                                          taskset=True),
    "both, compilation cache, first process (writes it)": dict(
        flags=f"{FUSION} {SMALL_LOOPS}", cache="first"),
    "both, compilation cache, second process (reads it)": dict(
        flags=f"{FUSION} {SMALL_LOOPS}", cache="second"),
}


def worker(workdir):
    """One process's measurements, printed as JSON on the last line."""
    import ctypes

    import casadi as ca
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optimistix as optx
    from bench_casadi import median_seconds
    from chaplygin_obstacle import lower_right_path, obstacle_problem

    import tdstar

    jax.config.update("jax_enable_x64", True)  # tdstar computes in float64
    out = {}
    bvp = obstacle_problem()
    dogleg = optx.Dogleg(rtol=1e-10, atol=1e-10)

    t = time.perf_counter()
    cold = tdstar.solve(bvp, {"kappa": 0.24}, guess=lower_right_path,
                        root_finder=dogleg)
    jax.block_until_ready(cold.cost)
    out["compile cold"] = time.perf_counter() - t
    warm = {}
    for name, kw in (("GL3", {}), ("RK", dict(integrator=tdstar.RungeKutta()))):
        t = time.perf_counter()
        sol = tdstar.solve(bvp, {"kappa": 0.25}, guess=cold, **kw)
        jax.block_until_ready(sol.cost)
        out[f"compile warm {name}"] = time.perf_counter() - t
        warm[name] = kw
        out[f"cost {name}"] = float(sol.cost)

    args = {"kappa": jnp.asarray(0.25)}
    z0 = cold.zs[0]
    flows = {}
    for name, integrator in (("RK", tdstar.RungeKutta()),
                             ("GL4", tdstar.GaussLegendre(4))):
        f = jax.jit(jax.jacfwd(lambda z, integrator=integrator: tdstar.flow(
            bvp.hamiltonian, z, 0.0, 1.0, args, integrator=integrator, steps=64)))
        t = time.perf_counter()
        jax.block_until_ready(f(z0))
        out[f"compile flow jac {name}"] = time.perf_counter() - t
        flows[name] = f

    c_flow_jac = ca.external("flow_jac", os.path.join(workdir, "flow_jac.so"))
    lib = ctypes.CDLL(os.path.join(workdir, "segment.so"))
    lib.newton.restype = ctypes.c_int
    lib.newton.argtypes = [ctypes.POINTER(ctypes.c_double), ctypes.c_double,
                           ctypes.c_double, ctypes.c_int]
    u24 = np.concatenate([np.asarray(cold.zs[0, 5:]), np.asarray(cold.zs[1:-1]).ravel()])
    lib.newton(u24.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 0.24, 1e-12, 20)

    def c_newton():
        u = u24.copy()
        lib.newton(u.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 0.25, 1e-12, 20)

    z0_np = np.asarray(z0)
    samples = {k: [] for k in ("warm GL3", "warm RK", "flow jac RK", "flow jac GL4",
                               "C flow jac", "C newton")}
    for _ in range(5):  # interleaved
        for name, kw in warm.items():
            samples[f"warm {name}"].append(median_seconds(
                lambda kw=kw: jax.block_until_ready(tdstar.solve(
                    bvp, {"kappa": 0.25}, guess=cold, **kw).cost), 6))
        for name, f in flows.items():
            samples[f"flow jac {name}"].append(median_seconds(
                lambda f=f: jax.block_until_ready(f(z0)), 20))
        samples["C flow jac"].append(median_seconds(lambda: c_flow_jac(z0_np, 0.25),
                                                    40))
        samples["C newton"].append(median_seconds(c_newton, 20))
    out.update({k: statistics.median(v) for k, v in samples.items()})
    print(json.dumps(out))


def run_worker(setting, workdir, cache_dir):
    env = dict(os.environ)
    env["XLA_FLAGS"] = setting["flags"]
    command = [sys.executable, os.path.abspath(__file__), "--worker", workdir]
    if setting.get("taskset"):
        command = ["taskset", "-c", "0", *command]
    if setting.get("cache"):
        env["JAX_COMPILATION_CACHE_DIR"] = cache_dir
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        if setting["cache"] == "first":  # an empty cache, filled by this process
            shutil.rmtree(cache_dir, ignore_errors=True)
    proc = subprocess.run(command, env=env, check=True, capture_output=True,
                          text=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--worker")
    parser.add_argument("--rounds", type=int, default=2)
    opts = parser.parse_args()
    if opts.worker:
        worker(opts.worker)
        return

    from _common import machine, write_section
    from bench_casadi import casadi_programs

    results = {name: [] for name in SETTINGS}
    with tempfile.TemporaryDirectory() as workdir:
        casadi_programs(workdir)
        cache_dir = os.path.join(workdir, "jax-cache")
        for r in range(opts.rounds):
            for name, setting in SETTINGS.items():
                print(f"round {r + 1}: {name}", flush=True)
                results[name].append(run_worker(setting, workdir, cache_dir))

    def med(name, key):
        return statistics.median(run[key] for run in results[name])

    lines = [
        "## Execution configuration: XLA settings, one core, the compilation cache",
        "",
        f"Machine: {machine()}. Command: `python benchmarks/bench_execution.py "
        f"--rounds {opts.rounds}`. Each setting is a fresh process, the settings",
        f"interleaved over {opts.rounds} rounds (medians of the rounds, each a median "
        "of 5 interleaved medians after compilation); the CasADi-generated C",
        "(`bench_casadi.py`'s programs) is timed in the same process, so every ratio",
        "is within one process. Obstacle, kappa = 0.25; warm solve kappa 0.24 -> 0.25,",
        "8 x 8 steps, Newton; flow + Jacobian over unit time, 64 steps. Compile =",
        "first call (tracing + XLA), the cold solve with Dogleg.",
        "",
        "| setting | compile cold / warm GL3 / warm RK | warm GL3 | warm RK | vs C Newton "
        "(RK) | flow+jac RK | flow+jac GL4 | vs C flow+jac (RK) | compile flow+jac RK "
        "/ GL4 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, setting in SETTINGS.items():
        m = lambda key, name=name: med(name, key)  # noqa: E731
        lines.append(
            f"| {name} | {m('compile cold'):.1f} / {m('compile warm GL3'):.1f} / "
            f"{m('compile warm RK'):.1f} s | {m('warm GL3') * 1e3:.2f} ms | "
            f"{m('warm RK') * 1e3:.2f} ms | "
            f"{m('warm RK') / m('C newton'):.1f}x ({m('C newton') * 1e3:.2f} ms) | "
            f"{m('flow jac RK') * 1e3:.3f} ms | {m('flow jac GL4') * 1e3:.3f} ms | "
            f"{m('flow jac RK') / m('C flow jac'):.1f}x "
            f"({m('C flow jac') * 1e3:.3f} ms) | "
            f"{m('compile flow jac RK'):.1f} / {m('compile flow jac GL4'):.1f} s |")
    costs = {round(run["cost GL3"], 9) for runs in results.values() for run in runs}
    lines += ["", f"Warm-solve costs (GL3) over all processes: {sorted(costs)}.",
              "XLA flags: " + "; ".join(
                  f"{name}: `{s['flags'] or '(none)'}`" for name, s in SETTINGS.items())]
    text = "\n".join(lines)
    print(text)
    write_section("execution", text)


if __name__ == "__main__":
    main()
