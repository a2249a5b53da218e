"""Cost of the Hamiltonian built from mechanics against the hand-written one.

The obstacle problem of section 3.3 (m = J = 1, b = 0.1, centre (0.5, 0.5),
kappa = 0.25): `tdstar.chaplygin_obstacle` (the paper's H, typed in by hand) against
`tdstar.chaplygin_obstacle_problem().hamiltonian()`, built from the sleigh's metric
diag(m, m, b J), its frame X1 = (1/J) d/dtheta, X2 = (cos/m, sin/m, 0) and the cost
(u1^2 + u2^2)/2 + kappa/(2 r^2). Measured in one run, the variants interleaved so
that load from other processes affects them alike:

- one evaluation of the jitted vector field (a Python call: dispatch included);
- the same, amortised over 10^4 evaluations inside one compiled loop (the arithmetic
  alone, as inside an integrator);
- the vector field's Jacobian (what the implicit integrators and the shooting Jacobian
  use), amortised likewise;
- the end-to-end solve of the paper's obstacle problem (kappa = 0.25, from the bent
  lower-right path of examples/chaplygin_obstacle.py, Dogleg, the solver's defaults).

Medians after compilation; compile times (first call) separately. Prints a Markdown
table and writes it to benchmarks/RESULTS_nonholonomic.md.

Run: `python benchmarks/bench_nonholonomic.py`.
"""

import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import tdstar


HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
from _common import machine  # noqa: E402
from chaplygin_obstacle import B, CENTRE, J, lower_right_path, M  # noqa: E402


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

ARGS = {"kappa": jnp.asarray(0.25)}
LOOP = 10_000
OUT = os.path.join(HERE, "RESULTS_nonholonomic.md")


def hamiltonians():
    problem = tdstar.chaplygin_obstacle_problem(m=M, J=J, b=B, x_C=CENTRE[0],
                                                y_C=CENTRE[1])
    return {
        "hand-written": tdstar.chaplygin_obstacle(m=M, J=J, b=B, x_C=CENTRE[0],
                                                  y_C=CENTRE[1]),
        "built": problem.hamiltonian(),
    }


def kernels(H):
    """The jitted functions to time, each returning something to block on."""

    @jax.jit
    def vector_field(z, args):
        return H.vector_field(0.0, z, args)

    @jax.jit
    def vector_field_loop(z, args):
        def body(i, carry):
            return carry + 1e-12 * H.vector_field(0.0, carry, args)

        return jax.lax.fori_loop(0, LOOP, body, z)

    @jax.jit
    def jacobian_loop(z, args):
        def body(i, carry):
            jac = jax.jacfwd(H.vector_field, argnums=1)(0.0, carry, args)
            return carry + 1e-12 * jac[0]

        return jax.lax.fori_loop(0, LOOP, body, z)

    bvp = tdstar.BVP(H, 0.0, 1.0, tdstar.Fixed(q=[0.0, 0.0, 0.0], y=[0.0, 0.0]),
                     tdstar.Fixed(q=[1.0, 1.0, 0.0], y=[0.0, 0.0]))
    dogleg = optx.Dogleg(rtol=1e-10, atol=1e-10)

    def solve(z, args):
        sol = tdstar.solve(bvp, args, guess=lower_right_path, root_finder=dogleg)
        return sol.cost, sol.iterations

    return dict(vector_field=vector_field, vector_field_loop=vector_field_loop,
                jacobian_loop=jacobian_loop, solve=solve)


def timed(fn, *args):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - start


def main():
    Hs = hamiltonians()
    z = jnp.array([0.1, 0.2, 0.3, 0.4, 0.5, -0.6, 0.7, -0.8, 0.9, -1.0])
    for name, H in Hs.items():  # same function: check before timing
        err = float(jnp.max(jnp.abs(H.vector_field(0.0, z, ARGS)
                                    - Hs["hand-written"].vector_field(0.0, z, ARGS))))
        assert err < 1e-12, (name, err)
    ks = {name: kernels(H) for name, H in Hs.items()}
    compile_s = {name: {} for name in Hs}
    samples = {name: {k: [] for k in ks[name]} for name in Hs}
    repeats = dict(vector_field=2000, vector_field_loop=15, jacobian_loop=7, solve=7)
    costs = {}
    for kernel, n in repeats.items():
        for name in Hs:
            compile_s[name][kernel] = timed(ks[name][kernel], z, ARGS)
        for _ in range(n):
            for name in Hs:  # interleaved
                samples[name][kernel].append(timed(ks[name][kernel], z, ARGS))
    for name in Hs:
        cost, iterations = ks[name]["solve"](z, ARGS)
        costs[name] = (float(cost), int(iterations))
    med = {name: {k: statistics.median(v) for k, v in s.items()} for name, s in
           samples.items()}

    hand = med["hand-written"]
    rows = [
        ("vector field, one jitted call", "vector_field", 1e6, "µs", 1),
        ("vector field, in a compiled loop", "vector_field_loop", 1e9, "ns", LOOP),
        ("Jacobian of the vector field, in a compiled loop", "jacobian_loop", 1e9,
         "ns", LOOP),
        ("obstacle solve, kappa = 0.25 (Dogleg, bent path)", "solve", 1e3, "ms", 1),
    ]
    names = list(Hs)
    lines = [
        "## The Hamiltonian built from mechanics against the hand-written one",
        "",
        "Obstacle problem of section 3.3 (m = J = 1, b = 0.1, kappa = 0.25). Medians "
        "after compilation; ratios to the hand-written H measured in the same run, the "
        "variants interleaved.",
        "",
        "| measurement | " + " | ".join(names) + " | ratios (built / hand) |",
        "|---|" + "---|" * len(names) + "---|",
    ]
    for label, kernel, factor, unit, per in rows:
        values = [med[n][kernel] / per * factor for n in names]
        ratios = [med[n][kernel] / hand[kernel] for n in names[1:]]
        lines.append(
            f"| {label} | " + " | ".join(f"{v:.3g} {unit}" for v in values)
            + " | " + ", ".join(f"{r:.2f}x" for r in ratios) + " |"
        )
    lines.append(
        "| compile, vector field (first call) | "
        + " | ".join(f"{compile_s[n]['vector_field']:.2f} s" for n in names) + " | |"
    )
    lines.append(
        "| compile + first solve | "
        + " | ".join(f"{compile_s[n]['solve']:.1f} s" for n in names) + " | |"
    )
    lines.append(
        "| solve: cost J, iterations | "
        + " | ".join(f"{c:.10f}, {i}" for c, i in (costs[n] for n in names)) + " | |"
    )
    lines += [
        "",
        f"Machine: {machine()}. Reproduce: `python benchmarks/bench_nonholonomic.py`.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    with open(OUT, "w") as f:
        f.write(text)
    print(f"wrote {OUT}")
    return med


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
