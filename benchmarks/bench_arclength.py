"""Pseudo-arclength continuation (`tdstar.Arclength`) around the Gelfand-Bratu fold,
per point against natural-parameter continuation (`tdstar.Continuation`).

The problem is the one of tests/test_arclength.py: `q'' + lam e^q = 0, q(0) = q(1) =
0` as a tdstar BVP (`H = pq y - py lam e^q`, costates identically zero), 8 segments x
8 GL3 steps, the default `ContinuationNewton` tolerances (1e-12). Three sweeps, each
timed as the median of `--repeats` rounds after a first (compiling) call:

- arclength, 200 points at a constant step (`ds_max = ds`, `grow = 1`) chosen so that
  they run from lam = 1 on the lower branch around the fold (located on the way) and
  back to lam ~ 1 on the upper branch;
- natural-parameter continuation (the default `Continuation()`: quartic predictor)
  over 200 values of lam in [1, 3.5] on the lower branch (it cannot pass the fold);
- for scale, the adaptive arclength branch of the tests (ds = 0.1 growing to 0.4,
  ending on `p_min = 1`): the whole loop in a few points.

The three are interleaved in each round of timings, so that a load that comes and
goes on a shared machine weighs on their ratio as little as possible.

Run: `python benchmarks/bench_arclength.py [--points 200] [--repeats 5]
[--benchmarks-md]` (the last writes its section of BENCHMARKS.md).
"""

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import brentq

import tdstar


jax.config.update("jax_enable_x64", True)  # tdstar computes in float64

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _common import machine, write_section  # noqa: E402


def bratu_bvp():
    def H(q, y, pq, py, args):
        return pq[0] * y[0] - py[0] * args["lam"] * jnp.exp(q[0])

    ham = tdstar.Hamiltonian(H, 1, 1)
    return tdstar.BVP(ham, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0], free_y=[0]), None,
                      bc=lambda z0, z1, args: jnp.stack([z0[2], z1[0]]))


def rest(t):
    return jnp.zeros(1), jnp.zeros(1)


def lam_star():
    th = brentq(lambda t: t / 4 * np.tanh(t / 4) - 1, 1.0, 10.0, xtol=1e-15)
    return th**2 / (2 * np.cosh(th / 4) ** 2)


def first_call(fn):
    """`(seconds, output)` of the first (compiling) call, synchronised."""
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - start, out


def interleaved_medians(fns, repeats):
    """The median time of each function over `repeats` rounds, the functions
    interleaved within each round (a load that comes and goes on a shared machine
    then weighs on all of them alike)."""
    times = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            start = time.perf_counter()
            jax.block_until_ready(fn())
            times[i].append(time.perf_counter() - start)
    return [statistics.median(t) for t in times]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--benchmarks-md", action="store_true")
    opts = parser.parse_args(argv)
    n = opts.points
    load_before = os.getloadavg()[0]
    bvp = bratu_bvp()
    args = {"lam": 1.0}

    # The adaptive branch (also gives the loop's pseudo-arclength, for the constant
    # step of the 200-point run).
    adaptive_mode = tdstar.Arclength("lam", 0.1, 64, ds_max=0.4, p_min=1.0)

    def run_adaptive():
        return tdstar.sweep(bvp, args, guess=rest, mode=adaptive_mode)

    first_a, adaptive = first_call(run_adaptive)
    loop_length = float(adaptive.arclength[-1])
    ds = loop_length / (n - 1)
    mode = tdstar.Arclength("lam", ds, n, ds_max=ds, grow=1.0)

    def run_arclength():
        return tdstar.sweep(bvp, args, guess=rest, mode=mode)

    lams = np.linspace(1.0, 3.5, n)
    nat_args = {"lam": jnp.asarray(lams)}

    def run_natural():
        return tdstar.sweep(bvp, nat_args, guess=rest)

    first_arc, branch = first_call(run_arclength)
    first_nat, natural = first_call(run_natural)
    med_arc, med_nat, med_a = interleaved_medians(
        [run_arclength, run_natural, run_adaptive], opts.repeats)
    exact = lam_star()
    assert int(branch.size) == n and bool(np.all(branch.solution.converged))
    assert bool(np.all(natural.converged))
    lam = np.asarray(branch.parameter)
    rows = [
        ("arclength, constant step", f"{n} points, ds = {ds:.4f}: lam 1 -> "
         f"{lam.max():.4f} -> {lam[-1]:.4f} (upper branch)",
         med_arc, first_arc - med_arc, branch.solution.iterations, branch),
        ("natural (Continuation)", f"{n} values of lam in [1, 3.5]", med_nat,
         first_nat - med_nat, natural.iterations, None),
        ("arclength, adaptive", f"{int(adaptive.size)} points, ds 0.1 -> 0.4, ends "
         "on p_min = 1", med_a, first_a - med_a, adaptive.solution.iterations,
         adaptive),
    ]
    lines = [
        "## Arclength continuation around the Gelfand-Bratu fold "
        "(`benchmarks/bench_arclength.py`)",
        "",
        f"Machine: {machine()}. Command: `python benchmarks/bench_arclength.py "
        f"--points {n} --repeats {opts.repeats}`. Load average over the run: "
        f"{load_before:.1f} -> {os.getloadavg()[0]:.1f} (other processes on the "
        "machine: the ratio is the figure to read).",
        "",
        "q'' + lam e^q = 0, q(0) = q(1) = 0 as a tdstar BVP, 8 segments x 8 GL3 steps, "
        "`ContinuationNewton()` tolerances 1e-12. Medians of "
        f"{opts.repeats} rounds after the first calls, the three sweeps interleaved "
        "in each round; compile = first call - median. "
        "Iterations: corrector (chord) iterations per point, the events' location "
        "included.",
        "",
        "| sweep | points | total | per point | mean iterations | fold found "
        "(error vs closed form) | compile |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, what, med, compile_s, its, br in rows:
        count = int(np.asarray(its).shape[0])
        if br is None:
            fold = "- (stops before it)"
        else:
            fold = ", ".join(f"{float(f):.12f} ({abs(float(f) - exact):.1e})"
                             for f in br.fold_parameter) or "none"
        lines.append(
            f"| {name} | {what} | {med * 1e3:.1f} ms | {med / count * 1e3:.2f} ms | "
            f"{float(np.mean(its)):.1f} | {fold} | {compile_s:.1f} s |")
    ratio = (med_arc / n) / (med_nat / n)
    lines += [
        "",
        f"Per point, arclength / natural continuation: {ratio:.2f}x. Each arclength "
        "point pays a chord corrector from the Hermite predictor and the exact "
        "bordered Jacobian at its solution (for the next tangent and the "
        "determinant's sign); natural continuation extrapolates a quartic through "
        "the last five points and refreshes its Jacobian only when the chord "
        "iteration slows. The natural sweep cannot go past "
        f"lam* = {exact:.12f}; the arclength one goes around it, and the adaptive "
        "branch covers the whole loop in "
        f"{med_a * 1e3:.0f} ms.",
    ]
    text = "\n".join(lines)
    if opts.benchmarks_md:
        write_section("bench_arclength", text)
    print(text)


if __name__ == "__main__":
    main()
