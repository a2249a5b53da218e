"""What one implicit step costs on this machine, and the primitives it cannot avoid.

The performance goals of the flow and shooting issues (flow + Jacobian under 1 ms,
the obstacle BVP 50x faster than scipy, a warm solve under 2 ms) need a Gauss-Legendre
step with its exact derivative in ~15 us. This measures, in compiled loops of 1000
iterations (medians of 50 runs, per iteration):

- XLA:CPU primitives at the sizes of a GL3 step on the obstacle Hamiltonian (n = 10,
  s n = 30): a 30 x 30 matrix-vector product, a 10 x 10 matrix product, an LU
  factorisation of a 30 x 30 matrix, and a solve with 10 right-hand sides (what the
  implicit derivative of each step needs for `jax.jacfwd`), alone and batched over 8;
- one GL3 step of `tdstar.flow` (64 steps over unit time) and one step with its
  Jacobian (`jax.jacfwd`).

Run: `python benchmarks/bench_floor.py [--benchmarks-md]`.
"""

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

import tdstar


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _common import machine, write_section  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

LOOP = 1000


def per_iteration(fn, x0, repeats=50):
    """Median seconds per iteration of `x <- x + 1e-12 fn(x)` in a compiled scan."""
    run = jax.jit(lambda x: jax.lax.scan(
        lambda x, _: (x + 1e-12 * fn(x), None), x, None, length=LOOP
    )[0])
    return median_call(run, x0, repeats) / LOOP


def median_call(fn, x0, repeats=50):
    """Median seconds of `fn(x0)` after a first (compiling) call."""
    jax.block_until_ready(fn(x0))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(x0))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--benchmarks-md", action="store_true")
    options = parser.parse_args(argv)

    def matrix(x):  # a well-conditioned 30 x 30 matrix that depends on the carry
        return jnp.eye(30) + 1e-2 * jnp.outer(x, x) / (1 + jnp.dot(x, x))

    x30 = jnp.linspace(0.1, 1.0, 30)
    x8 = jnp.tile(x30, (8, 1))
    rhs = jnp.ones((30, 10))
    rows = [
        ("building the 30 x 30 matrix from the carry (in every row below)",
         per_iteration(lambda x: matrix(x)[:, 0], x30)),
        ("30 x 30 matrix-vector product", per_iteration(lambda x: matrix(x) @ x, x30)),
        ("10 x 10 matrix product", per_iteration(
            lambda x: (matrix(x)[:10, :10] @ matrix(x)[:10, :10]).sum(0).repeat(3), x30
        )),
        ("LU factorisation, 30 x 30", per_iteration(
            lambda x: jsl.lu_factor(matrix(x))[0][:, 0], x30
        )),
        ("solve, 30 x 30 with 10 right-hand sides", per_iteration(
            lambda x: jnp.linalg.solve(matrix(x), rhs)[:, 0], x30
        )),
        ("solve, 40 x 40 with 10 right-hand sides (GaussLegendre(4))", per_iteration(
            lambda x: jnp.linalg.solve(
                jnp.eye(40) + 1e-2 * jnp.outer(x, x) / (1 + jnp.dot(x, x)),
                jnp.ones((40, 10)),
            )[:, 0], jnp.linspace(0.1, 1.0, 40)
        )),
        ("the same 30 x 30 solve, batched over 8 matrices", per_iteration(
            lambda x: jnp.linalg.solve(jax.vmap(matrix)(x), jnp.tile(rhs, (8, 1, 1)))[
                :, :, 0
            ], x8
        )),
    ]

    H = tdstar.chaplygin_obstacle(m=1.0, J=1.0, b=0.1, x_C=0.5, y_C=0.5)
    z0 = H.join(q=jnp.zeros(3), y=jnp.zeros(2), pq=jnp.array([15.3, 11.5, 1.9]),
                py=jnp.array([0.29, 9.0]))
    args = {"kappa": 0.25}

    def flow(z):
        return tdstar.flow(H, z, 0.0, 1.0, args, integrator=tdstar.GaussLegendre(3),
                           steps=64)

    step = median_call(jax.jit(flow), z0) / 64
    step_jac = median_call(jax.jit(jax.jacfwd(flow)), z0) / 64
    rows += [
        ("one GL3 step of tdstar.flow (64 steps, obstacle Hamiltonian)", step),
        ("one GL3 step with its Jacobian (jax.jacfwd of the flow)", step_jac),
    ]

    lines = [
        "## What a step costs here (`benchmarks/bench_floor.py`)",
        "",
        f"Machine: {machine()}. Command: `python benchmarks/bench_floor.py "
        "--benchmarks-md`. Per iteration of a compiled loop of 1000 (medians of 50 "
        "runs); the primitives at the sizes of a GL3 step on the obstacle "
        "Hamiltonian (n = 10, s n = 30).",
        "",
        "| operation | time |",
        "| --- | --- |",
    ]
    lines += [f"| {name} | {1e6 * seconds:.2f} µs |" for name, seconds in rows]
    solve, solve40, batched = rows[4][1], rows[5][1], rows[6][1]
    lines += [
        "",
        "Every step's exact derivative needs one such solve (the implicit function "
        "theorem on the stage equations). The flow with its Jacobian at 1e-10 takes "
        "GaussLegendre(4) 64 steps (bench_flow): 64 x "
        f"{1e6 * solve40:.0f} µs = {64e3 * solve40:.1f} ms for the solves alone, "
        "against the 1 ms goal (GaussLegendre(3) needs 128 steps: "
        f"{128e3 * solve:.1f} ms). Batched over 8 matrices the solve costs "
        f"{batched / solve:.1f} times one, so vmap over segments does not amortise "
        "it. The step without "
        "derivative compiles to ~60 XLA kernels (fusions, small products, loop "
        "bookkeeping; counted in the optimised HLO).",
    ]
    text = "\n".join(lines)
    if options.benchmarks_md:
        write_section("bench_floor", text)
    print(text)


if __name__ == "__main__":
    main()
