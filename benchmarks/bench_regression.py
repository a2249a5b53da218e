"""Before and after: the same timings for two commits of tdstar, in one run.

The redesign of issue 10 (private modules, the integrator interface, shooting and
sweeps in parts) must not make anything slower. This script checks out a reference
commit into a temporary git worktree and times the same operations with both source
trees, alternating between them in fresh processes (so that the load of the machine
affects both alike), and reports the medians and their ratio:

- the obstacle flow over unit time from its extremal (GL3 and GL4, 64 steps; Adaptive
  Dopri8 at 1e-10), alone and with `jax.jacfwd`;
- the obstacle BVP (kappa = 0.25): the cold solve from the bent path (Dogleg), the
  warm solve from kappa = 0.24 (Newton), and the compile + first solve;
- a 100-point continuation sweep over kappa in [0.5, 0.25] after compilation.

Only API that both commits share is used. Run:
`python benchmarks/bench_regression.py [REFERENCE_COMMIT] [--rounds N]` (default:
59329c9, the last commit before issue 10; 3 rounds); writes the `regression` section
of BENCHMARKS.md. The processes are bimodal on this machine: pin them
(`taskset -c 1 python ...`) and take 4 rounds or more to compare a few percent.
"""

import json
import os
import statistics
import subprocess
import sys
import tempfile


HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

ROUNDS = 3

WORKER = r"""
import json, statistics, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import diffrax as dfx
import jax.numpy as jnp
import optimistix as optx
import tdstar

def lower_right_path(t, offset=0.3):
    def position(t):
        d = offset * jnp.sin(jnp.pi * t)
        return jnp.array([t + d, t - d])
    def heading(t):
        v = jax.jacfwd(position)(t)
        return jnp.arctan2(v[1], v[0])
    p, v = position(t), jax.jacfwd(position)(t)
    return (jnp.array([p[0], p[1], heading(t)]),
            jnp.array([jax.grad(heading)(t), jnp.linalg.norm(v)]))

def median(fn, repeats):
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times)

H = tdstar.chaplygin_obstacle(m=1.0, J=1.0, b=0.1, x_C=0.5, y_C=0.5)
bvp = tdstar.BVP(H, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                 tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
dogleg = optx.Dogleg(rtol=1e-10, atol=1e-10)
out = {}
t = time.perf_counter()
cold = tdstar.solve(bvp, {"kappa": 0.25}, guess=lower_right_path, root_finder=dogleg)
jax.block_until_ready(cold.cost)
out["compile + first cold solve"] = time.perf_counter() - t
out["cold solve (Dogleg, bent path)"] = median(
    lambda: tdstar.solve(bvp, {"kappa": 0.25}, guess=lower_right_path,
                         root_finder=dogleg).cost, 10)
s24 = tdstar.solve(bvp, {"kappa": 0.24}, guess=cold)
out["warm solve 0.24 -> 0.25 (Newton)"] = median(
    lambda: tdstar.solve(bvp, {"kappa": 0.25}, guess=s24).cost, 20)
z0 = cold.zs[0]
args = {"kappa": jnp.asarray(0.25)}
for name, integrator, steps in [
        ("GL3", tdstar.GaussLegendre(3), 64), ("GL4", tdstar.GaussLegendre(4), 64),
        ("Adaptive Dopri8 1e-10",
         tdstar.Adaptive(dfx.Dopri8(), rtol=1e-10, atol=1e-10), None)]:
    f = jax.jit(lambda z, i=integrator, s=steps: tdstar.flow(
        H, z, 0.0, 1.0, args, integrator=i, steps=s))
    out[f"flow {name}"] = median(lambda: f(z0), 100)
    j = jax.jit(jax.jacfwd(f))
    out[f"flow + jacfwd {name}"] = median(lambda: j(z0), 50)
kappas = {"kappa": jnp.linspace(0.5, 0.25, 100)}
s50 = tdstar.solve(bvp, {"kappa": 0.5}, guess=cold)
jax.block_until_ready(tdstar.sweep(bvp, kappas, guess=s50).cost)
out["100-point continuation sweep"] = median(
    lambda: tdstar.sweep(bvp, kappas, guess=s50).cost, 3)
print("RESULT " + json.dumps(out))
"""


def run(tree):
    env = dict(os.environ, PYTHONPATH=os.path.join(tree, "src"))
    done = subprocess.run([sys.executable, "-c", WORKER], env=env, capture_output=True,
                          text=True, check=True)
    line = [x for x in done.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


def main():
    from _common import machine, write_section

    argv = sys.argv[1:]
    rounds = ROUNDS
    if "--rounds" in argv:
        i = argv.index("--rounds")
        rounds = int(argv[i + 1])
        del argv[i : i + 2]
    reference = argv[0] if argv else "59329c9"
    with tempfile.TemporaryDirectory() as tmp:
        old = os.path.join(tmp, "reference")
        subprocess.run(["git", "worktree", "add", "--detach", old, reference],
                       cwd=ROOT, check=True, capture_output=True)
        try:
            results = {"reference": [], "this": []}
            for _ in range(rounds):
                results["reference"].append(run(old))
                results["this"].append(run(ROOT))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", old], cwd=ROOT,
                           check=True)
    names = list(results["this"][0])
    lines = [
        f"## Before and after issue 10 (reference commit {reference})",
        "",
        f"Machine: {machine()}. Each column is the median over {rounds} fresh "
        "processes per commit, alternating (each process itself reports medians "
        "after compilation).",
        "",
        "| operation | reference | this commit | ratio |",
        "| --- | --- | --- | --- |",
    ]
    for name in names:
        a = statistics.median(r[name] for r in results["reference"])
        b = statistics.median(r[name] for r in results["this"])
        unit, scale = ("s", 1.0) if a > 0.5 else ("ms", 1e3)
        lines.append(f"| {name} | {a * scale:.3g} {unit} | {b * scale:.3g} {unit} | "
                     f"{b / a:.2f} |")
    lines += ["", "Reproduce: `python benchmarks/bench_regression.py`."]
    text = "\n".join(lines)
    print(text)
    write_section("regression", text)


if __name__ == "__main__":
    main()
